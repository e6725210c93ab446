"""`run_ros` with the mapper node in its own process.

A 30-frame noisy synthetic sequence (160x120) is replayed through the tracker node in
this process and a mapper node child process (conftest's loopback DDS environment
inherited). Checked: the mapper ran under another PID and has exited, the PLY it saved
over ~/save_map exists and was loaded for the renders, the mapper reached its budget of
iterations_per_keyframe x keyframes, and ATE / PSNR are finite and beat trivial bounds.
"""
import dataclasses
import math
import os
from pathlib import Path

import pytest

pytest.importorskip('rclpy')

from mmdslam_ros.datasets.bag import write_bag  # noqa: E402
from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy  # noqa
from mmdslam_ros.mapping.config import MapperConfig  # noqa: E402
from mmdslam_ros.pipeline.ros import MAPPER_TRAINING_NICE, run_ros  # noqa: E402
from mmdslam_ros.tracking.config import TrackerConfig  # noqa: E402

N_FRAMES = 30
PER_KF = 5


@pytest.fixture(scope='module')
def result(tmp_path_factory):
    tmp = tmp_path_factory.mktemp('pipeline_process')
    seq = SyntheticSequence(noisy(SyntheticConfig(width=160, height=120, n_frames=N_FRAMES,
                                                  fps=10.0)))
    bag = tmp / 'bag'
    write_bag(seq, bag, progress=False)
    # An iteration budget (keyframe_budget_s=0), so the count below is exact.
    mapper_cfg = dataclasses.replace(MapperConfig(), iterations_per_keyframe=PER_KF,
                                     keyframe_budget_s=0.0)
    res = run_ros(bag, TrackerConfig(), mapper_cfg, tmp / 'out', sequence=seq, rate=0.0,
                  timeout_s=300.0, progress=False)
    return res, tmp / 'out'


def test_mapper_runs_in_its_own_process_and_exits(result):
    res, out = result
    assert res['mode'] == 'ros-nodes-mapper-process'
    assert isinstance(res['mapper_pid'], int) and res['mapper_pid'] != os.getpid()
    assert res['mapper_exit_code'] == 0, (out / 'mapper.log').read_text()[-2000:]
    with pytest.raises(ProcessLookupError):
        os.kill(res['mapper_pid'], 0)       # no mapper left running


def test_the_mappers_training_yields_the_cpu_to_the_tracker(result):
    """Training at a lower priority; under autogroup scheduling its session's group too."""
    res, _ = result
    got = res['mapper_training_priority']
    assert got['thread_nice'] == min(19, os.nice(0) + MAPPER_TRAINING_NICE) > os.nice(0)
    if Path('/proc/self/autogroup').exists():     # a kernel that groups sessions
        assert got['autogroup_nice'] == MAPPER_TRAINING_NICE


def test_mapper_saved_ply_and_reached_budget(result):
    res, _ = result
    ply = Path(res['map_ply'])
    assert ply.is_file() and ply.read_bytes()[:3] == b'ply'
    assert res['keyframes_sent'] >= 2
    assert res['bundles_received'] == res['keyframes_sent']
    assert res['mapper_iterations'] >= PER_KF * res['keyframes_sent']
    assert res['mapper']['n_gaussians'] > 0
    # Once tracking is done the tail trains every keyframe alike (refine_all_keyframes).
    assert res['mapper']['refine_all_keyframes'] is True


def test_accuracy_and_timings_are_finite(result):
    res, _ = result
    assert res['frames_tracked'] == N_FRAMES
    # The hand-held path spreads ~0.15 m over 3 s; a lost tracker is far off that.
    assert math.isfinite(res['ate_rmse_m']) and res['ate_rmse_m'] < 0.05
    # A blank or misplaced render of this room scores well under 15 dB.
    assert math.isfinite(res['psnr_db']) and res['psnr_db'] > 15.0
    assert res['eval_frames'] >= 3
    assert 0 < res['tracking_wall_s'] <= res['wall_s']
    # The whole command, split: every phase counted once, none negative.
    t = res['timings_s']
    assert set(t) == {'mapper_start', 'live', 'final_global_ba', 'mapping_tail', 'save_map',
                      'evaluation'}
    assert min(t.values()) >= 0 and t['live'] == res['tracking_wall_s'] and t['evaluation'] > 0
    assert t['live'] + t['mapping_tail'] + t['save_map'] <= res['wall_s'] + 1e-6


def test_a_mapper_process_that_fails_is_reported_with_its_log(tmp_path):
    import rclpy

    from mmdslam_ros.nodes.mapper_process import MapperProcess
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('failing_mapper_probe', context=context)
    mp = MapperProcess(node, MapperConfig(), {'train_chunk': 0,   # out of its range
                                              'output_dir': str(tmp_path)}, tmp_path)
    try:
        mp.start()
        with pytest.raises(RuntimeError, match='train_chunk'):
            mp.wait_ready(120.0)
    finally:
        code = mp.stop(timeout_s=10.0)
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    assert code == 2

"""Mapper node: a keyframe/path correction moves the map and is trained before it is done.

`mmdslam run` ends its mapping tail when the mapper's ~/stats say the latest path is taken
and no training is owed; a correction that re-owes training must show in those stats
before the path stops counting as pending.
"""
import contextlib
import time

import numpy as np
import pytest
import torch

pytest.importorskip('rclpy')

from mmdslam_ros.ros_env import apply_loopback_env  # noqa: E402

apply_loopback_env()

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence  # noqa: E402
from mmdslam_ros.keyframe import Keyframe  # noqa: E402
from mmdslam_ros.mapping.config import MapperConfig  # noqa: E402


@contextlib.contextmanager
def mapper_node(name, cfg):
    """Yield a MapperNode of `cfg` that trains only what is owed (no renders, no saves)."""
    import rclpy

    from mmdslam_ros.nodes.mapper_node import MapperNode
    from mmdslam_ros.pipeline.in_process import node_parameters
    torch.set_num_threads(1)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    n = MapperNode(name, context=ctx, parameter_overrides=node_parameters(
        cfg, output_dir='', train_when_idle=False, save_on_shutdown=False,
        render_rate_hz=0.0))
    try:
        yield n
    finally:
        n.destroy_node()
        rclpy.try_shutdown(context=ctx)


@pytest.fixture()
def node():
    with mapper_node('mapper_corrections',
                     MapperConfig(keyframe_budget_s=0.3, max_lag_keyframes=4.0)) as n:
        yield n


def test_a_path_correction_is_trained_before_the_path_counts_as_taken(node):
    from mmdslam_ros.nodes import messages
    seq = SyntheticSequence(SyntheticConfig(width=160, height=120, n_frames=8, fps=10.0))
    ids = (0, 6)
    for i in ids:
        f = seq[i]
        with node._lock:
            node._new_kfs.append(Keyframe(id=i, stamp=float(f.stamp), color=f.color,
                                          depth=f.depth, camera=f.camera, T_wc=f.gt_pose))
            node._lock.notify()
    assert node.wait_idle(120.0)
    assert node.mapper.budget.done() and node.stats()['budget_left'] == 0
    means = node.mapper.model.means.detach().clone()
    moves, real_move = [], node.mapper._move_keyframes

    def move(poses):
        before = node.mapper.model.means.detach().clone()
        real_move(poses)
        moves.append((before, node.mapper.model.means.detach().clone()))
    node.mapper._move_keyframes = move
    shift = np.eye(4)
    shift[:3, 3] = [0.03, 0.0, -0.02]              # a loop closure moved both keyframes
    node._on_path(messages.keyframe_path_msg({i: (seq[i].stamp, shift @ seq[i].gt_pose)
                                              for i in ids}))
    done_while_owed = []
    end = time.monotonic() + 60.0
    while time.monotonic() < end:
        s = node.stats()
        done = not s['path_pending'] and s['budget_left'] <= 0
        if done and s['mapper']['refit_keyframes'] < 2:
            done_while_owed.append(s)
        if done and s['mapper']['refit_keyframes'] == 2:
            break
        time.sleep(0.002)
    assert not done_while_owed, 'the path counted as taken before its retraining was owed'
    assert s['mapper']['refit_keyframes'] == 2 and node.mapper.budget.done()
    assert s['mapper']['budget_spent_s'] >= 2 * 0.3 + 2 * 0.3 - 0.05   # seeded + re-owed
    # Every Gaussian belongs to one of the two keyframes: all moved by the correction.
    before, after = moves[0]
    assert torch.allclose(before, means) and len(moves) == 1
    assert torch.allclose(after - before, torch.tensor([0.03, 0.0, -0.02]), atol=1e-5)


def test_a_correction_moves_exactly_the_keyframe_its_id_names():
    # The node half of test_pipeline_corrections (keyframe ids 3, 7, 12, not positions).
    from test_pipeline_corrections import (
        CFG,
        IDS,
        MOVED,
        _assert_only_moved,
        _keyframe,
        _shifted,
        sequence,
    )

    from mmdslam_ros.nodes import messages
    seq = sequence()
    with mapper_node('mapper_protocol', CFG) as node:
        for kf_id in IDS:                      # the bundles as the tracker node sends them
            for part, msg in messages.keyframe_to_messages(_keyframe(seq, kf_id)).items():
                node._on_part(part, msg)
        assert node.wait_idle(120.0) and node.counts['keyframes_added'] == 3
        node.mapper.apply_pending()
        means = node.mapper.model.means.detach().clone()
        poses = {k: (float(seq[i].stamp), seq[i].gt_pose) for k, i in IDS.items()}

        def send(path):
            node._on_path(path)
            assert node.wait_idle(60.0)
            node.mapper.apply_pending()

        # Keyframe 7's id with keyframe 3's stamp: a keyframe 7 of another tracker session
        # (before a ~/reset), so neither 7 nor 3 moves.
        send(messages.keyframe_path_msg({MOVED: (poses[3][0], _shifted(poses[MOVED][1]))}))
        _assert_only_moved(node.mapper.model, means, None)
        # A Path that names no keyframes is refused by name and moves nothing.
        send(messages.path_msg([poses[MOVED][0]], [_shifted(poses[MOVED][1])]))
        _assert_only_moved(node.mapper.model, means, None)
        assert node.warnings.snapshot().get('bad_path') == 1
        assert node.counts['pose_updates'] == 0
        # The tracker node's whole path after a BA that moved keyframe 7 only.
        moved = {**poses, MOVED: (poses[MOVED][0], _shifted(poses[MOVED][1]))}
        send(messages.keyframe_path_msg(moved))
        _assert_only_moved(node.mapper.model, means, MOVED)
        assert node.counts['pose_updates'] == 1

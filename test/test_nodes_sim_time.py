"""Replay with /clock, nodes on use_sim_time, /diagnostics, ~/optimize, REP 105 poses.

A 20-frame synthetic bag (stamps 1.0 ... 2.9 s) is replayed at its recorded pace with
`/clock` through the real tracker and mapper nodes (one executor, loopback DDS), both
with use_sim_time. Checked: /clock carries the bag's time, a node on sim time reads it,
both nodes publish /diagnostics stamped in sim time with their counters, the tracker's
poses are in the REP 105 map frame, `~/optimize` answers, and TF says it is off when
tf2_ros is missing.
"""
import json
import threading
import time

import numpy as np
import pytest

pytest.importorskip('rclpy')

from mmdslam_ros.datasets.bag import write_bag  # noqa: E402
from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence  # noqa: E402
from mmdslam_ros.mapping.config import MapperConfig  # noqa: E402
from mmdslam_ros.nodes import messages  # noqa: E402
from mmdslam_ros.pipeline.in_process import InProcessSlam, wait_for_pipeline, wait_until  # noqa
from mmdslam_ros.tracking.config import TrackerConfig  # noqa: E402

N_FRAMES = 20


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    import rclpy
    import torch
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from std_srvs.srv import Trigger

    from mmdslam_ros.nodes.common import reliable_qos
    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp('sim_time')
    seq = SyntheticSequence(SyntheticConfig(width=160, height=120, n_frames=N_FRAMES,
                                            fps=10.0))
    bag = tmp / 'bag'
    write_bag(seq, bag, progress=False)
    seen = {'clock': [], 'diag': [], 'pose': []}
    lock = threading.Lock()

    def keep(key):
        def cb(msg):
            with lock:
                seen[key].append(msg)
        return cb

    sim = {'use_sim_time': True, 'diagnostics_period_s': 0.5}
    mcfg = MapperConfig(iterations_per_keyframe=5, keyframe_budget_s=0.0)
    with InProcessSlam(TrackerConfig(), mcfg,
                       {'sensor_qos': False, 'max_pending_frames': 1000, 'queue_size': 100,
                        'output_dir': str(tmp / 'tracker'), **sim},
                       {'output_dir': str(tmp / 'mapper'), 'train_when_idle': False,
                        'render_rate_hz': 0.0, 'save_on_shutdown': False, **sim}) as slam:
        probe = slam.create_node('probe')
        probe.create_subscription(Clock, '/clock', keep('clock'),
                                  QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        probe.create_subscription(DiagnosticArray, '/diagnostics', keep('diag'),
                                  reliable_qos(100))
        probe.create_subscription(PoseStamped, '/tracker/pose', keep('pose'), reliable_qos(100))
        on_sim = slam.add_node(rclpy.create_node(
            'on_sim_time', context=slam.context,
            parameter_overrides=[Parameter('use_sim_time', value=True)]))
        time.sleep(1.0)      # discovery of the probe before anything is published
        replayer = slam.replay(bag, rate=1.0, clock=True)
        wait_for_pipeline(slam.tracker_node, slam.mapper_node, replayer, N_FRAMES,
                          timeout_s=300.0)
        # Diagnostics timers run on the (now stopped) bag clock: wait for the last ones.
        wait_until(lambda: len(seen['diag']) >= 4, 5.0)
        client = probe.create_client(Trigger, '/tracker/optimize')
        assert client.wait_for_service(timeout_sec=10.0)
        paths_before = slam.tracker_node.counts['kf_paths_sent']
        future = client.call_async(Trigger.Request())
        assert wait_until(future.done, 120.0), '~/optimize gave no answer'
        time.sleep(0.5)
        with lock:
            out = {k: list(v) for k, v in seen.items()}
        out.update(
            optimize=future.result(), paths_before=paths_before,
            paths_after=slam.tracker_node.counts['kf_paths_sent'],
            clock_ns=replayer.clock_ns, sim_now=on_sim.get_clock().now().nanoseconds,
            mapper_now=slam.mapper_node._now(), tf=slam.tracker_node.tf,
            frames=slam.tracker_node.frames, stamps=np.asarray(seq.stamps),
            frames_tracked=slam.tracker_node.counts['frames_tracked'])
    return out


def test_replay_publishes_the_bag_time_on_clock(run):
    t0, t1 = run['stamps'][0] * 1e9, run['stamps'][-1] * 1e9
    assert run['clock_ns'] == pytest.approx(t1, abs=1e3)        # the last message's time
    ns = [messages.stamp_to_ns(c.clock) for c in run['clock']]
    assert len(ns) >= N_FRAMES, len(ns)
    assert ns == sorted(ns) and t0 - 1e3 <= ns[0] and ns[-1] <= t1 + 1e3
    # Between messages the clock is interpolated (rate > 0): more values than frames.
    assert len(set(ns)) > N_FRAMES


def test_nodes_on_use_sim_time_read_the_bag_clock(run):
    t0, t1 = run['stamps'][0] * 1e9, run['stamps'][-1] * 1e9
    assert t0 <= run['sim_now'] <= t1 + 1e3
    assert t0 * 1e-9 <= run['mapper_now'] <= t1 * 1e-9 + 1e-6
    assert run['sim_now'] < 1e3 * 1e9       # not the wall clock (2020s: > 1.6e18 ns)


def test_both_nodes_publish_diagnostics_in_sim_time(run):
    by_name = {}
    for arr in run['diag']:
        t = messages.stamp_to_float(arr.header.stamp)
        for st in arr.status:
            by_name.setdefault(st.name, []).append((t, st))
    assert set(by_name) == {'tracker: tracking', 'mapper: mapping'}, set(by_name)
    lo, hi = run['stamps'][0], run['stamps'][-1] + 1e-6
    for name, items in by_name.items():
        assert all(lo <= t <= hi for t, _ in items), (name, [t for t, _ in items])
    # A clean replay: never an error (a WARN is fine, e.g. while waiting for the first frame).
    levels = {(messages.diagnostic_level_name(st.level), st.message)
              for _, st in by_name['tracker: tracking']}
    assert {lv for lv, _ in levels} <= {'OK', 'WARN'}, levels
    values = [{kv.key: kv.value for kv in st.values} for _, st in by_name['tracker: tracking']]
    assert max(float(v['fps']) for v in values) > 0
    assert {'latency_ms', 'memory_mb', 'frames_tracked', 'sync_dropped_color'} <= set(values[-1])
    mvalues = {kv.key: kv.value for kv in by_name['mapper: mapping'][-1][1].values}
    assert int(mvalues['gaussians']) > 0 and float(mvalues['memory_mb']) > 0


def test_poses_are_in_the_rep105_map_frame(run):
    assert run['frames_tracked'] == N_FRAMES
    first = messages.pose_to_matrix(run['pose'][0].pose)
    # The first camera looks along the map's x axis (map = the first base pose, z up).
    np.testing.assert_allclose(first[:3, :3] @ [0, 0, 1], [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(first[:3, :3] @ [0, 1, 0], [0, 0, -1], atol=1e-6)
    assert run['pose'][0].header.frame_id == 'map'


def test_optimize_service_runs_global_ba_and_resends_the_path(run):
    res = run['optimize']
    assert res is not None and res.success, res and res.message
    report = json.loads(res.message)
    assert report['keyframes'] >= 2
    assert run['paths_after'] > run['paths_before']


def test_tf_is_off_without_tf2(run):
    from mmdslam_ros.nodes.tf_broadcast import tf2_available
    if tf2_available():
        assert run['tf'].enabled
    else:
        assert not run['tf'].enabled and 'tf2_ros' in run['tf'].reason

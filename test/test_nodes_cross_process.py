"""Tracker and mapper as two processes, a bag replayed from a third, over loopback DDS.

The nodes run as `python -m mmdslam_ros.nodes.<node>` (what the console scripts call)
with `--ros-args`, inheriting conftest's loopback DDS environment. The mapper must
receive every keyframe the tracker sent (seen on ~/state and ~/stats), and both must
stop cleanly on SIGINT, the mapper saving its PLY on the way out.
"""
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip('rclpy')

from mmdslam_ros.datasets.bag import write_bag  # noqa: E402
from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy  # noqa

ROOT = Path(__file__).resolve().parents[1]
N_FRAMES = 20


def _start(module, args, log):
    return subprocess.Popen([sys.executable, '-m', module, '--ros-args', *args], cwd=ROOT,
                            env=dict(os.environ), stdout=log, stderr=subprocess.STDOUT)


def _stop(proc, timeout=30.0):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)
        return None


def test_tracker_and_mapper_processes_exchange_every_keyframe(tmp_path):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import String

    from mmdslam_ros.nodes.common import reliable_qos
    from mmdslam_ros.nodes.replay_node import BagReplayer

    seq = SyntheticSequence(noisy(SyntheticConfig(width=320, height=240, n_frames=N_FRAMES,
                                                  fps=10.0)))
    bag = tmp_path / 'bag'
    write_bag(seq, bag, progress=False)
    logs = {name: open(tmp_path / f'{name}.log', 'w') for name in ('tracker', 'mapper')}
    procs = {
        'tracker': _start('mmdslam_ros.nodes.tracker_node', [
            '--params-file', str(ROOT / 'config' / 'tracker.yaml'),
            '-p', 'sensor_qos:=false', '-p', 'queue_size:=100',
            '-p', 'max_pending_frames:=1000'], logs['tracker']),
        'mapper': _start('mmdslam_ros.nodes.mapper_node', [
            '--params-file', str(ROOT / 'config' / 'mapper.yaml'),
            '-p', f'output_dir:={tmp_path / "mapper"}', '-p', 'iterations_per_keyframe:=5',
            '-p', 'keyframe_budget_s:=0.0',
            '-p', 'train_when_idle:=false', '-p', 'render_rate_hz:=0.5'], logs['mapper']),
    }
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('cross_process_probe', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    latest = {}
    lock = threading.Lock()

    def keep(key):
        def cb(msg):
            with lock:
                latest[key] = json.loads(msg.data)
        return cb
    node.create_subscription(String, '/tracker/state', keep('tracker'), reliable_qos(10))
    node.create_subscription(String, '/mapper/stats', keep('mapper'), reliable_qos(10))
    codes = {}
    try:
        replayer = BagReplayer(node, str(bag), rate=2.0)
        end = time.monotonic() + 90.0      # two interpreters importing torch/cv2 on 2 cores
        # The keyframe topics too: a part published before discovery has matched the
        # mapper's reader can arrive after the bundle timeout under load (the suite on 2
        # cores once lost the first keyframe's pose, points and lines that way).
        kf_topics = [f'/keyframe/{part}' for part in
                     ('color', 'depth', 'camera_info', 'pose', 'points', 'lines', 'path')]
        while time.monotonic() < end and (
                sum(p.get_subscription_count() > 0 for p in replayer.publishers.values()) < 3
                or 'mapper' not in latest
                or not all(node.count_publishers(t) and node.count_subscribers(t)
                           for t in kf_topics)):
            executor.spin_once(timeout_sec=0.1)
            for name, p in procs.items():
                assert p.poll() is None, f'{name} exited early: ' + \
                    (tmp_path / f'{name}.log').read_text()[-2000:]
        assert 'mapper' in latest, 'the mapper never published ~/stats'
        replayer.start()

        def finished():
            with lock:
                t, m = latest.get('tracker'), latest.get('mapper')
            return (t is not None and m is not None and replayer.done
                    and t['counts'].get('frames_tracked', 0) == N_FRAMES
                    and t['counts'].get('keyframes_sent', 0) >= 1
                    and m['counts'].get('bundles_received', 0)
                    == t['counts']['keyframes_sent'])
        end = time.monotonic() + 150.0
        while time.monotonic() < end and not finished():
            executor.spin_once(timeout_sec=0.1)
        with lock:
            t, m = latest.get('tracker'), latest.get('mapper')
        if not finished():
            print('CROSS-PROCESS STATE', json.dumps({'tracker': t, 'mapper': m}))
        assert finished(), (t and t['counts'], m and m['counts'], m and m['bundles'],
                            (tmp_path / 'mapper.log').read_text()[-3000:])
        assert m['bundles']['timed_out'] == 0 and m['bundles']['malformed'] == 0
        replayer.close()
    finally:
        for name, p in procs.items():
            codes[name] = _stop(p)
        from mmdslam_ros.nodes.common import shutdown_executor
        shutdown_executor(executor, 30.0)      # callbacks end before the nodes go
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        for f in logs.values():
            f.close()
    mapper_log = (tmp_path / 'mapper.log').read_text()
    assert codes == {'tracker': 0, 'mapper': 0}, (codes, mapper_log[-2000:])
    ply = tmp_path / 'mapper' / 'map.ply'
    assert ply.is_file(), mapper_log[-2000:]
    assert ply.read_bytes()[:3] == b'ply'

"""Bad input published straight to the tracker node: counted, warned, survived.

One tracker node and a probe node share an executor. The probe publishes good frames
of a synthetic sequence interleaved with each kind of bad input; for each, the matching
warning counter on ~/state increments, the node keeps tracking, and every keyframe the
tracker made arrives as a whole bundle.
"""
import json
import threading
import time

import numpy as np
import pytest

pytest.importorskip('rclpy')

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy  # noqa
from mmdslam_ros.nodes import keyframe_topics  # noqa: E402
from mmdslam_ros.nodes.messages import camera_to_camera_info, image_to_msg  # noqa: E402

N_GOOD = 24


@pytest.fixture(scope='module')
def system():
    """A tracker node (reliable inputs, exact sync) and a probe, spinning."""
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2
    from std_msgs.msg import String

    from mmdslam_ros.nodes.common import reliable_qos
    from mmdslam_ros.nodes.tracker_node import TrackerNode
    seq = SyntheticSequence(noisy(SyntheticConfig(width=320, height=240, n_frames=N_GOOD,
                                                  fps=10.0)))
    context = rclpy.Context()
    rclpy.init(context=context)
    executor = MultiThreadedExecutor(num_threads=3, context=context)
    nodes = []
    try:
        tracker = TrackerNode(context=context, parameter_overrides=[
            Parameter('sensor_qos', value=False), Parameter('queue_size', value=50),
            Parameter('max_pending_frames', value=1000), Parameter('warn_period_s', value=0.0),
            Parameter('approx_sync', value=False)])
        probe = rclpy.create_node('bad_input_probe', context=context)
        nodes = [tracker, probe]
        for n in nodes:
            executor.add_node(n)
        q = reliable_qos(100)
        pubs = {'color': probe.create_publisher(Image, '/camera/color/image_raw', q),
                'depth': probe.create_publisher(
                    Image, '/camera/aligned_depth_to_color/image_raw', q),
                'info': probe.create_publisher(CameraInfo, '/camera/color/camera_info', q)}
        lock = threading.Lock()
        got = {'state': [], 'bundles': []}
        asm = keyframe_topics.BundleAssembler(timeout_s=60.0)

        def on_state(msg):
            with lock:
                got['state'].append(json.loads(msg.data))

        def part(name):
            def cb(msg):
                with lock:
                    kf = asm.add(name, msg, time.monotonic())
                    if kf is not None:
                        got['bundles'].append(kf.id)
            return cb
        probe.create_subscription(String, '/tracker/state', on_state, q)
        for name, cls in (('color', Image), ('depth', Image), ('camera_info', CameraInfo),
                          ('pose', PoseStamped), ('points', PointCloud2),
                          ('lines', PointCloud2)):
            probe.create_subscription(cls, f'/keyframe/{name}', part(name), q)
        spin = threading.Thread(target=executor.spin, daemon=True)
        spin.start()
        end = time.monotonic() + 10
        while time.monotonic() < end and not all(
                p.get_subscription_count() > 0 for p in pubs.values()):
            time.sleep(0.05)
        yield {'seq': seq, 'tracker': tracker, 'pubs': pubs, 'got': got, 'lock': lock}
    finally:
        from mmdslam_ros.nodes.common import shutdown_executor
        shutdown_executor(executor, 30.0)      # callbacks end before the nodes go
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=context)


def _send(s, frame, stamp=None, color=None, depth=None, color_enc='rgb8', depth_enc='32FC1',
          info=True):
    t = frame.stamp if stamp is None else stamp
    s['sent'] = s.get('sent', 0) + 1
    if info:
        s['pubs']['info'].publish(camera_to_camera_info(frame.camera, t, 'camera'))
    c = image_to_msg(frame.color if color is None else color, 'rgb8', t, 'camera')
    c.encoding = color_enc
    s['pubs']['color'].publish(c)
    s['pubs']['depth'].publish(image_to_msg(frame.depth if depth is None else depth,
                                            depth_enc, t, 'camera'))


def _settle(s, timeout=60.0):
    tracker = s['tracker']
    end = time.monotonic() + timeout
    while time.monotonic() < end and min(tracker.counts['color_in'],
                                         tracker.counts['depth_in']) < s['sent']:
        time.sleep(0.02)        # DDS still delivering
    assert min(tracker.counts['color_in'], tracker.counts['depth_in']) == s['sent']
    assert tracker.wait_idle(timeout)


def _warn(s, kind):
    return s['tracker'].state()['warnings'].get(kind, 0)


def test_bad_inputs_are_counted_and_survived(system):
    s, seq, tracker = system, system['seq'], system['tracker']
    frames = list(seq)

    # 1. Images before any camera_info: held (not lost) and warned about.
    _send(s, frames[0], info=False)
    end = time.monotonic() + 30.0
    while time.monotonic() < end and _warn(s, 'missing_camera_info') == 0:
        time.sleep(0.02)
    assert _warn(s, 'missing_camera_info') >= 1
    assert tracker.counts['frames_tracked'] == 0
    for f in frames[1:6]:
        _send(s, f)
    _settle(s)
    assert tracker.counts['frames_tracked'] == 6, tracker.state()   # frame 0 was held
    assert tracker.last_state in ('ok', 'initialised')

    # 2. Wrong colour encoding.
    before = tracker.counts['frames_tracked']
    _send(s, frames[6], stamp=frames[5].stamp + 0.01, color_enc='yuv422')
    _settle(s)
    assert _warn(s, 'bad_encoding') == 1
    assert tracker.counts['frames_tracked'] == before

    # 3. Colour and depth of different sizes.
    small = np.ascontiguousarray(frames[6].depth[::2, ::2])
    _send(s, frames[6], stamp=frames[5].stamp + 0.02, depth=small)
    _settle(s)
    assert _warn(s, 'size_mismatch') == 1
    assert tracker.counts['frames_tracked'] == before

    # 4. NaN and negative depth: treated as invalid, counted, the frame is still tracked.
    bad = frames[6].depth.copy()
    bad[:20, :] = np.nan
    bad[-20:, :] = -1.0
    _send(s, frames[6], depth=bad)
    _settle(s)
    assert _warn(s, 'invalid_depth') == 1
    assert tracker.counts['frames_tracked'] == before + 1
    assert tracker.last_state == 'ok', tracker.state()

    # 5. A stamp going backwards.
    _send(s, frames[3])
    _settle(s)
    assert _warn(s, 'stamp_backwards') == 1
    assert tracker.counts['frames_tracked'] == before + 1

    # 6. A burst faster than the tracker with a 2-frame queue: latest frames win.
    from rclpy.parameter import Parameter
    assert tracker.set_parameters([Parameter('max_pending_frames', value=2)])[0].successful
    assert tracker.node_cfg.max_pending_frames == 2
    assert not tracker.set_parameters([Parameter('max_pending_frames', value=0)])[0].successful
    for f in frames[7:N_GOOD]:
        _send(s, f)
    _settle(s)
    dropped = _warn(s, 'frames_dropped_behind')
    assert dropped >= 1
    tracked = tracker.counts['frames_tracked'] - (before + 1)
    assert tracked + dropped == N_GOOD - 7
    assert tracker.last_state in ('ok', 'relocalised'), tracker.state()

    # Every keyframe made arrived whole; the warnings are on the ~/state topic too.
    tracker._poll_corrections()
    time.sleep(1.0)
    with s['lock']:
        bundles = list(s['got']['bundles'])
        states = list(s['got']['state'])
    made = tracker.tracker.stats['keyframes']
    assert made >= 2
    assert tracker.counts['keyframes_sent'] == made
    assert sorted(bundles) == sorted(set(bundles)) and len(bundles) == made
    last = states[-1]
    for kind in ('missing_camera_info', 'bad_encoding', 'size_mismatch', 'invalid_depth',
                 'stamp_backwards', 'frames_dropped_behind'):
        assert last['warnings'].get(kind, 0) >= 1, (kind, last['warnings'])


def test_bad_parameters_are_refused_with_the_parameter_named():
    import rclpy
    from rclpy.parameter import Parameter

    from mmdslam_ros.nodes.tracker_node import TrackerNode
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        with pytest.raises(ValueError, match='max_pending_frames'):
            TrackerNode(context=context,
                        parameter_overrides=[Parameter('max_pending_frames', value=0)])
        node = TrackerNode(context=context)
        result = node.set_parameters([Parameter('n_features', value=-5)])[0]
        assert not result.successful and 'n_features' in result.reason
        result = node.set_parameters([Parameter('approx_sync_max_interval', value=5.0)])[0]
        assert not result.successful and 'outside' in result.reason
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_a_registered_colour_camera_is_not_taken_for_a_camera_info_change():
    """With color_registration on, the tracker works in the colour camera (its own
    intrinsics); camera_info keeps the sensor's, and must not read as a changed camera."""
    import rclpy
    from rclpy.parameter import Parameter

    from mmdslam_ros.nodes.tracker_node import TrackerNode
    seq = SyntheticSequence(SyntheticConfig(width=320, height=240, n_frames=6, fps=10.0))
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = TrackerNode(context=context, parameter_overrides=[
            Parameter('color_registration', value='fixed'),
            Parameter('color_scale', value=0.95), Parameter('color_shift_x', value=4.0),
            Parameter('use_loop_closing', value=False),
            Parameter('local_mapping_thread', value=False)])
        for i in range(len(seq)):
            f = seq[i]
            t = f.stamp
            node._process(int(round(t * 1e9)), image_to_msg(f.color, 'rgb8', t, 'camera'),
                          image_to_msg(f.depth, '32FC1', t, 'camera'),
                          camera_to_camera_info(f.camera, t, 'camera'))
        assert node.tracker.camera != seq.camera            # tracking the colour camera
        assert node.tracker.camera.fx == pytest.approx(0.95 * seq.camera.fx)
        assert node.state()['warnings'].get('camera_changed', 0) == 0
        assert node.counts['frames_tracked'] == len(seq)
        assert node.last_state == 'ok'
        node.tracker.close()
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_camera_info_distortion_is_undistorted_or_named_when_unusable():
    """A CameraInfo with plumb-bob D: frames are undistorted into the pinhole image of K
    before tracking; a model the package does not undistort is warned about by name."""
    import rclpy

    from mmdslam_ros.nodes.tracker_node import TrackerNode
    from mmdslam_ros.undistortion import Undistorter
    seq = SyntheticSequence(SyntheticConfig(width=320, height=240, n_frames=2, fps=10.0))
    f = seq[1]
    d = [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = TrackerNode(context=context)
        color = image_to_msg(f.color, 'rgb8', f.stamp, 'camera')
        depth = image_to_msg(f.depth, '32FC1', f.stamp, 'camera')
        info = camera_to_camera_info(f.camera, f.stamp, 'camera')
        info.d = d
        frame = node._to_frame(1, color, depth, info)
        und = Undistorter(f.camera, d)
        np.testing.assert_array_equal(frame.color, und.color(f.color))
        np.testing.assert_array_equal(frame.depth, und.depth(f.depth))
        assert frame.camera == f.camera
        info.distortion_model = 'equidistant'
        info.d = [0.1, 0.0, 0.0, 0.0]
        frame = node._to_frame(2, color, depth, info)
        np.testing.assert_array_equal(frame.color, f.color)
        assert node.state()['warnings'].get('distortion_ignored', 0) == 1
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)

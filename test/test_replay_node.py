"""Bag replay through rclpy (in-process executor, loopback DDS) and the message conversions."""
import argparse
import time

import numpy as np
import pytest
import rclpy
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
from test_datasets_bag import CAMERA, make_sequence

from mmdslam_ros.datasets.bag import TopicNames, write_bag
from mmdslam_ros.datasets.errors import DatasetError
from mmdslam_ros.geometry import se3_exp
from mmdslam_ros.nodes import messages as rc
from mmdslam_ros.nodes import replay_node
from mmdslam_ros.nodes.replay_node import BagReplayer, parse_remaps

N_FRAMES = 6
TIMEOUT_S = 15.0


# --- message conversions ------------------------------------------------------------------

@pytest.mark.parametrize('encoding', ['rgb8', 'bgr8', 'mono8', '16UC1', '32FC1'])
def test_image_round_trip(encoding):
    rng = np.random.default_rng(0)
    if encoding in ('rgb8', 'bgr8'):
        image = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    elif encoding == 'mono8':
        image = rng.integers(0, 256, (5, 7), dtype=np.uint8)
    else:
        image = np.rint(rng.uniform(0.2, 9.0, (5, 7)) * 1000).astype(np.float32) / 1000
    msg = rc.image_to_msg(image, encoding, stamp=12.25, frame_id='cam')
    assert (msg.encoding, msg.width, msg.height, msg.header.frame_id) == (encoding, 7, 5, 'cam')
    assert rc.stamp_to_float(msg.header.stamp) == 12.25
    out = rc.msg_to_image(msg)
    if encoding == '16UC1':
        np.testing.assert_allclose(out, image, atol=1e-6)
        assert np.frombuffer(bytes(msg.data), '<u2')[0] == round(image[0, 0] * 1000)
    else:
        np.testing.assert_array_equal(out, image)
    if encoding == 'bgr8':
        assert bytes(msg.data)[:3] == image[0, 0, ::-1].tobytes()


def test_msg_to_image_step_endianness_and_errors():
    depth = np.array([[0.5, 1.0], [2.0, np.nan]], np.float32)
    msg = Image(height=2, width=2, encoding='32FC1', is_bigendian=1, step=12)
    rows = np.zeros((2, 12), np.uint8)
    rows[:, :8] = depth.astype('>f4').view(np.uint8)
    msg.data = rows.tobytes()
    np.testing.assert_array_equal(rc.msg_to_image(msg), [[0.5, 1.0], [2.0, 0.0]])
    msg.encoding = 'bayer_rggb8'
    with pytest.raises(ValueError, match="'bayer_rggb8'"):
        rc.msg_to_image(msg)
    msg.encoding, msg.height = '32FC1', 3
    with pytest.raises(ValueError, match='32FC1 image of 2x3'):
        rc.msg_to_image(msg)
    with pytest.raises(ValueError, match='rgb8 needs an array of'):
        rc.image_to_msg(np.zeros((4, 4), np.uint8), 'rgb8')


def test_camera_info_stamp_and_pose_conversions():
    info = rc.camera_to_camera_info(CAMERA, stamp=3.5, frame_id='cam')
    assert info.distortion_model == 'plumb_bob' and list(info.d) == [0.0] * 5
    assert info.p[0] == CAMERA.fx and info.p[3] == 0.0
    assert rc.camera_info_to_camera(info) == CAMERA
    with pytest.raises(ValueError, match='camera_info is empty'):
        rc.camera_info_to_camera(CameraInfo())
    stamp = rc.float_to_stamp(1305031102.175304)
    # float64 resolves ~0.24 us at 1.3e9 s: the stamp is exact to that, not to the ns.
    assert stamp.sec == 1305031102 and abs(stamp.nanosec - 175304000) < 300
    assert rc.stamp_to_ns(Time(sec=2, nanosec=5)) == 2_000_000_005
    T = se3_exp(np.array([0.3, -1.0, 2.0, 0.4, -0.2, 2.9]))
    np.testing.assert_allclose(rc.pose_to_matrix(rc.matrix_to_pose(T)), T, atol=1e-12)


# --- replay ---------------------------------------------------------------------------------

@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp('replay') / 'seq.bag'
    write_bag(make_sequence(N_FRAMES), path, progress=False)
    return path


@pytest.fixture
def ros_context():
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


class Recorder:
    """A subscriber node that keeps every message of the topics it listens to."""

    def __init__(self, context, topics: dict, depth: int = 200):
        self.node = rclpy.create_node('recorder', context=context)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                         reliability=ReliabilityPolicy.RELIABLE)
        self.received = {topic: [] for topic in topics}
        for topic, cls in topics.items():
            self.node.create_subscription(cls, topic, self.received[topic].append, qos)


def _spin_until(executor, condition, timeout=TIMEOUT_S):
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        executor.spin_once(timeout_sec=0.01)
    return True


def _play(context, bag, topics, rate, remap=None, loop=False, expected=N_FRAMES, depth=200,
          gated=False, **options):
    player = rclpy.create_node('replay', context=context)
    recorder = Recorder(context, topics, depth)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(player)
    executor.add_node(recorder.node)
    if gated:  # lockstep: publish only once the recorder has taken all sent so far
        options['gate'] = lambda: (sum(len(v) for v in recorder.received.values())
                                   >= sum(replayer.published.values()))
    replayer = BagReplayer(player, bag, rate=rate, remap=remap, loop=loop,
                           topics=list(topics) if gated else None, **options)
    try:
        # Volatile publishers: play only once every subscriber is matched.
        outputs = set(topics)
        assert _spin_until(executor, lambda: all(
            p.get_subscription_count() > 0 for p in replayer.publishers.values()
            if p.topic_name in outputs))
        replayer.start()
        done = _spin_until(executor, lambda: all(
            len(v) >= expected for v in recorder.received.values()))
        assert done, {t: len(v) for t, v in recorder.received.items()}
        return replayer, recorder.received, player
    finally:
        replayer.close()
        executor.shutdown()


def test_replay_delivers_every_message_in_order_with_stamps(ros_context, bag):
    names = TopicNames()
    seq = make_sequence(N_FRAMES)
    topics = {names.color: Image, names.depth: Image, names.camera_info: CameraInfo,
              names.groundtruth: PoseStamped}
    replayer, received, _ = _play(ros_context, bag, topics, rate=0.0)
    assert replayer.done and all(n == N_FRAMES for n in replayer.published.values())
    for topic, msgs in received.items():
        assert len(msgs) == N_FRAMES, topic
        stamps = [rc.stamp_to_float(m.header.stamp) for m in msgs]
        np.testing.assert_allclose(stamps, seq.stamps, atol=1e-9, rtol=0)
    for i, msg in enumerate(received[names.color]):
        np.testing.assert_array_equal(rc.msg_to_image(msg), seq[i].color)
    np.testing.assert_allclose(rc.msg_to_image(received[names.depth][3]), seq[3].depth,
                               atol=0.0005 + 1e-6)
    assert rc.camera_info_to_camera(received[names.camera_info][0]) == CAMERA
    np.testing.assert_allclose(rc.pose_to_matrix(received[names.groundtruth][2].pose),
                               seq[2].gt_pose, atol=1e-9)


def test_replay_remaps_topics_at_recorded_pace(ros_context, bag):
    remap = parse_remaps(['/camera/color/image_raw=/cam/rgb',
                          'camera/color/camera_info=/cam/info'])
    topics = {'/cam/rgb': Image, '/cam/info': CameraInfo}
    replayer, received, player = _play(ros_context, bag, topics, rate=4.0, remap=remap)
    assert replayer.publishers['/camera/color/image_raw'].topic_name == '/cam/rgb'
    assert player.count_publishers('/camera/color/image_raw') == 0
    seq = make_sequence(N_FRAMES)
    assert [rc.stamp_to_float(m.header.stamp) for m in received['/cam/rgb']] == pytest.approx(
        list(seq.stamps), abs=1e-9)
    np.testing.assert_array_equal(rc.msg_to_image(received['/cam/rgb'][-1]), seq[-1].color)


def test_a_paced_replay_sleeps_until_the_next_message_is_due(ros_context, bag, monkeypatch):
    """Polling every 2 ms costs a spinning executor about a quarter of a core."""
    from mmdslam_ros.nodes import replay_node
    calls = []
    real = replay_node.BagReplayer.step

    def counting(self):
        calls.append(time.monotonic())
        return real(self)
    monkeypatch.setattr(replay_node.BagReplayer, 'step', counting)
    replayer, received, _ = _play(ros_context, bag, {TopicNames().color: Image}, rate=1.0)
    stamps = make_sequence(N_FRAMES).stamps
    duration = float(stamps[-1] - stamps[0])
    assert replayer.done and len(received[TopicNames().color]) == N_FRAMES
    # at most a look per due time (messages share stamps) and per MAX_WAIT_S, plus slack;
    # polling would have looked about duration / TIMER_PERIOD_S times
    bound = 4 * N_FRAMES + duration / replay_node.MAX_WAIT_S + 10
    assert len(calls) <= bound < duration / replay_node.TIMER_PERIOD_S / 2, len(calls)


def test_replay_loops(ros_context, bag):
    names = TopicNames()
    replayer, received, _ = _play(ros_context, bag, {names.color: Image}, rate=0.0, loop=True,
                                  expected=N_FRAMES + 2)
    assert replayer.loops >= 1 and not replayer.done
    stamps = [rc.stamp_to_float(m.header.stamp) for m in received[names.color]]
    assert stamps[N_FRAMES] == stamps[0] and stamps[N_FRAMES + 1] == stamps[1]


def test_gate_holds_back_for_a_consumer_with_history_one(ros_context, bag):
    names = TopicNames()
    topics = {names.color: Image, names.depth: Image}
    replayer, received, _ = _play(ros_context, bag, topics, rate=0.0, depth=1, gated=True,
                                  burst=1)
    seq = make_sequence(N_FRAMES)
    for topic in topics:
        stamps = [rc.stamp_to_float(m.header.stamp) for m in received[topic]]
        np.testing.assert_allclose(stamps, seq.stamps, atol=1e-9, rtol=0)


def test_replayer_errors(ros_context, bag, tmp_path):
    node = rclpy.create_node('replay_errors', context=ros_context)
    try:
        with pytest.raises(DatasetError, match=r"topic\(s\) /nope not in the bag; it has: "
                           r".*/camera/color/image_raw \(sensor_msgs/msg/Image\)"):
            BagReplayer(node, bag, topics=['/nope'])
        with pytest.raises(DatasetError, match='bag does not exist'):
            BagReplayer(node, tmp_path / 'missing.bag')
        with pytest.raises(ValueError, match='bad remap'):
            parse_remaps(['/a'])
    finally:
        node.destroy_node()


def test_replay_command_exits_2_with_one_line(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    replay_node.add_arguments(parser)
    corrupt = tmp_path / 'bad.mcap'
    corrupt.write_bytes(b'not a bag at all' * 10)
    assert replay_node.run(parser.parse_args([str(corrupt)])) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith('replay: ') and 'bad.mcap' in err and len(err.splitlines()) == 1
    assert replay_node.run(parser.parse_args([str(tmp_path / 'x.bag'), '--remap', 'a'])) == 2
    assert 'bad remap' in capsys.readouterr().err


def test_bag_folder_names_without_and_with_a_bag_suffix(tmp_path, capsys):
    # rosbags' AnyReader decides ROS 1 vs ROS 2 by the suffix: `mmdslam convert` notes a
    # `.bag` name; our reader (rosbag2 Reader) takes either.
    from rosbags.highlevel import AnyReader

    from mmdslam_ros.datasets import convert
    from mmdslam_ros.datasets.bag import BagSequence
    parser = argparse.ArgumentParser()
    convert.add_arguments(parser)
    plain, suffixed = tmp_path / 'room', tmp_path / 'room.bag'
    for out in (plain, suffixed):
        args = parser.parse_args(['synthetic', 'atlanta_room', str(out), '--no-progress',
                                  '--max-frames', '2'])
        assert convert.run(args) == 0
        err = capsys.readouterr().err
        assert ('AnyReader' in err) == (out == suffixed), err
        with BagSequence(out) as seq:
            assert len(seq) == 2
    with AnyReader([plain]) as reader:
        assert reader.topics
    with pytest.raises(Exception):
        with AnyReader([suffixed]) as reader:
            pass

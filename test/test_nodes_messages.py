"""Message builders and parsers of the nodes: PointCloud2, LINE_LIST, Path, Odometry,
the keyframe bundle and its assembler."""
import numpy as np
import pytest
from sensor_msgs.msg import PointField
from visualization_msgs.msg import Marker

from mmdslam_ros.camera import Camera
from mmdslam_ros.geometry import se3_exp
from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.nodes import keyframe_topics as kt
from mmdslam_ros.nodes import messages as m
from mmdslam_ros.nodes.messages import image_to_msg, pose_to_matrix, stamp_to_ns


def _random_pose(rng):
    return se3_exp(rng.normal(size=6))


def test_point_cloud_layout_and_round_trip():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(57, 3)).astype(np.float32)
    cols = rng.integers(0, 256, size=(57, 3)).astype(np.uint8)
    ids = rng.integers(0, 2**31, size=57).astype(np.uint32)
    msg = m.point_cloud({'x': pts[:, 0], 'y': pts[:, 1], 'z': pts[:, 2],
                         'rgb': m.pack_rgb(cols), 'id': ids}, 1.5, 'map')
    assert [f.name for f in msg.fields] == ['x', 'y', 'z', 'rgb', 'id']
    assert [f.offset for f in msg.fields] == [0, 4, 8, 12, 16]
    assert msg.fields[4].datatype == PointField.UINT32
    assert msg.point_step == 20 and msg.row_step == 20 * 57
    assert msg.width == 57 and msg.height == 1 and len(msg.data) == 20 * 57
    assert msg.header.frame_id == 'map'
    assert stamp_to_ns(msg.header.stamp) == 1_500_000_000
    cols_back = m.parse_point_cloud(msg)
    np.testing.assert_array_equal(m.cloud_points(cols_back), pts.astype(np.float64))
    np.testing.assert_array_equal(m.unpack_rgb(cols_back['rgb']), cols)
    np.testing.assert_array_equal(cols_back['id'], ids)


def test_parse_point_cloud_with_padding_and_big_endian():
    # A cloud as a driver might send it: padded points, big-endian floats.
    pts = np.array([[1.0, 2.0, 3.0], [-4.0, 5.5, 6.25]], dtype='>f4')
    data = np.zeros((2, 16), dtype=np.uint8)
    data[:, :12] = pts.view(np.uint8).reshape(2, 12)
    msg = m.xyz_cloud(np.zeros((2, 3)), 0.0)
    msg.is_bigendian = True
    msg.point_step, msg.row_step, msg.data = 16, 32, data.tobytes()
    np.testing.assert_array_equal(m.cloud_points(m.parse_point_cloud(msg)), pts.astype(float))


def test_parse_point_cloud_rejects_inconsistent_layout():
    msg = m.xyz_cloud(np.ones((4, 3)), 0.0)
    msg.data = msg.data[:-4]
    with pytest.raises(ValueError, match='bytes'):
        m.parse_point_cloud(msg)
    msg = m.xyz_cloud(np.ones((4, 3)), 0.0)
    msg.point_step = 8
    with pytest.raises(ValueError, match='point_step|row_step'):
        m.parse_point_cloud(msg)
    with pytest.raises(ValueError, match='different lengths'):
        m.point_cloud({'x': np.zeros(3), 'y': np.zeros(2)}, 0.0)


def test_empty_cloud_round_trip():
    cols = m.parse_point_cloud(m.xyz_cloud(np.zeros((0, 3)), 0.0))
    assert m.cloud_points(cols).shape == (0, 3)


def test_line_list_has_two_points_per_segment_and_axis_colours():
    lines = np.array([[[0, 0, 0], [1, 0.05, 0]],      # ~x
                      [[0, 0, 0], [0, 0.02, 2]],      # ~z
                      [[1, 1, 1], [1, 3, 1.1]]])     # ~y
    msg = m.line_markers(lines, 2.0, 'map')
    assert len(msg.markers) == 1
    mk = msg.markers[0]
    assert mk.type == Marker.LINE_LIST and mk.header.frame_id == 'map'
    assert len(mk.points) == 2 * len(lines) == len(mk.colors)
    np.testing.assert_allclose(m.markers_to_lines(msg), lines)
    dominant = [int(np.argmax([c.r, c.g, c.b])) for c in mk.colors[::2]]
    assert dominant == [0, 2, 1]
    assert mk.colors[0] == mk.colors[1]     # both ends of a segment share its colour


def test_segment_colours_follow_given_dominant_directions():
    dirs = np.array([[0, 0, 1], [np.cos(0.5), np.sin(0.5), 0], [-np.sin(0.5), np.cos(0.5), 0]])
    lines = np.stack([np.zeros((3, 3)), dirs[[2, 0, 1]] * -2.0], axis=1)
    colors = m.segment_colors(lines, dirs)
    np.testing.assert_array_equal(colors, m._PALETTE[[2, 0, 1]])


def test_line_markers_skip_non_finite_segments():
    lines = np.array([[[0, 0, 0], [1, 0, 0]], [[np.nan, 0, 0], [1, 0, 0]]])
    assert len(m.line_markers(lines, 0.0).markers[0].points) == 2


def test_path_and_odometry_frames_and_poses():
    rng = np.random.default_rng(1)
    poses = [_random_pose(rng) for _ in range(5)]
    stamps = [0.1 * i + 3.0 for i in range(5)]
    path = m.path_msg(stamps, poses, 'map')
    assert path.header.frame_id == 'map' and len(path.poses) == 5
    assert all(p.header.frame_id == 'map' for p in path.poses)
    ns, back = m.path_to_arrays(path)
    np.testing.assert_array_equal(ns, [int(round(t * 1e9)) for t in stamps])
    np.testing.assert_allclose(back, np.array(poses), atol=1e-9)
    T0 = np.eye(4)
    T1 = se3_exp(np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.1]))
    odom = m.odometry_msg(T1, 1.0, 'map', 'camera', prev=(0.5, T0))
    assert odom.header.frame_id == 'map' and odom.child_frame_id == 'camera'
    np.testing.assert_allclose(pose_to_matrix(odom.pose.pose), T1, atol=1e-9)
    assert odom.twist.twist.angular.z == pytest.approx(0.2, rel=1e-6)
    assert odom.twist.twist.linear.x == pytest.approx(T1[0, 3] / 0.5, rel=1e-6)


def test_path_builder_equals_path_msg_and_rebuilds_only_changed_poses():
    rng = np.random.default_rng(3)

    def random_poses(n):
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, :3, 3] = rng.normal(size=(n, 3))
        return T
    builder = m.PathBuilder()
    stamps, poses = np.arange(5) * 0.1, random_poses(5)
    first = builder.build(stamps, poses, 'map')
    # three more frames; a BA moved frame 3
    stamps2, poses2 = np.arange(8) * 0.1, np.concatenate([poses, random_poses(3)])
    poses2[3, :3, 3] += 0.01
    second = builder.build(stamps2, poses2, 'map')
    expected = m.path_msg(stamps2, poses2, 'map')
    got_s, got_T = m.path_to_arrays(second)
    want_s, want_T = m.path_to_arrays(expected)
    np.testing.assert_array_equal(got_s, want_s)
    np.testing.assert_allclose(got_T, want_T)
    assert second.header == expected.header
    reused = [a is b for a, b in zip(first.poses, second.poses)]
    assert reused == [True, True, True, False, True]
    # another frame id: nothing reused
    third = builder.build(stamps2, poses2, 'odom')
    assert third.poses[0].header.frame_id == 'odom'
    assert not any(a is b for a, b in zip(second.poses, third.poses))


def test_pose_to_matrix_rejects_zero_quaternion():
    msg = m.pose_stamped(np.eye(4), 0.0)
    msg.pose.orientation.w = 0.0
    with pytest.raises(ValueError, match='quaternion'):
        pose_to_matrix(msg.pose)


def _keyframe(rng, kf_id=7, stamp=12.345678901, h=24, w=32):
    return Keyframe(
        id=kf_id, stamp=stamp,
        color=rng.integers(0, 256, size=(h, w, 3)).astype(np.uint8),
        depth=rng.uniform(0.5, 4.0, size=(h, w)).astype(np.float32),
        camera=Camera(30.0, 31.0, 15.5, 11.5, w, h), T_wc=_random_pose(rng),
        point_ids=np.arange(10, 30, dtype=np.int64),
        points_w=rng.normal(size=(20, 3)),
        point_colors=rng.integers(0, 256, size=(20, 3)).astype(np.uint8),
        line_ids=np.array([3, 9, 11], dtype=np.int64),
        lines_w=rng.normal(size=(3, 2, 3)))


def test_keyframe_bundle_round_trip():
    rng = np.random.default_rng(2)
    kf = _keyframe(rng)
    parts = m.keyframe_to_messages(kf)
    assert set(parts) == set(m.PARTS)
    assert len({stamp_to_ns(p.header.stamp) for p in parts.values()}) == 1
    assert parts['color'].header.frame_id == 'keyframe_7'
    assert parts['pose'].header.frame_id == 'map'
    assert parts['color'].encoding == 'rgb8' and parts['depth'].encoding == '32FC1'
    back = m.messages_to_keyframe(parts)
    assert back.id == 7 and back.stamp == pytest.approx(kf.stamp, abs=1e-9)
    np.testing.assert_array_equal(back.color, kf.color)
    np.testing.assert_array_equal(back.depth, kf.depth)
    assert back.camera == kf.camera
    np.testing.assert_allclose(back.T_wc, kf.T_wc, atol=1e-9)
    np.testing.assert_array_equal(back.point_ids, kf.point_ids)
    np.testing.assert_allclose(back.points_w, kf.points_w, atol=1e-6)
    np.testing.assert_array_equal(back.point_colors, kf.point_colors)
    np.testing.assert_array_equal(back.line_ids, kf.line_ids)
    np.testing.assert_allclose(back.lines_w, kf.lines_w, atol=1e-6)


def test_bundle_with_mismatched_image_sizes_is_rejected():
    rng = np.random.default_rng(3)
    parts = m.keyframe_to_messages(_keyframe(rng))
    parts['depth'] = image_to_msg(np.ones((10, 10), np.float32), '32FC1', 12.345678901,
                                  'keyframe_7')
    with pytest.raises(ValueError, match='disagree'):
        m.messages_to_keyframe(parts)


def test_assembler_completes_in_any_order_and_drops_incomplete_after_timeout():
    rng = np.random.default_rng(4)
    warnings = []
    asm = kt.BundleAssembler(timeout_s=1.0, warn=warnings.append)
    a = m.keyframe_to_messages(_keyframe(rng, 1, 1.0))
    b = m.keyframe_to_messages(_keyframe(rng, 2, 2.0))
    c = m.keyframe_to_messages(_keyframe(rng, 3, 3.0))
    order = list(m.PARTS)
    out = []
    # Interleave a and b in reverse part order; c lacks its lines.
    for part in reversed(order):
        out.append(asm.add(part, b[part], now=0.1))
        out.append(asm.add(part, a[part], now=0.1))
        if part != 'lines':
            out.append(asm.add(part, c[part], now=0.2))
    done = [kf.id for kf in out if kf is not None]
    assert sorted(done) == [1, 2]
    assert asm.pending() == 1 and asm.expire(now=0.5) == []
    assert asm.expire(now=1.5) == [3_000_000_000]
    assert asm.counters.timed_out == 1 and asm.counters.completed == 2
    assert 'lines' in warnings[0]
    # The dropped bundle's last part, late, must not resurrect a half bundle.
    assert asm.add('lines', c['lines'], now=1.6) is None
    assert asm.counters.late_part == 1 and asm.pending() == 0


def test_assembler_drops_a_bundle_at_once_when_a_later_part_shows_its_part_is_lost():
    rng = np.random.default_rng(6)
    warnings = []
    asm = kt.BundleAssembler(timeout_s=30.0, warn=warnings.append)
    a, b, c = (m.keyframe_to_messages(_keyframe(rng, i, float(i))) for i in (1, 2, 3))
    for part in m.PARTS:                 # a's camera_info is lost, c's only late
        if part != 'camera_info':
            asm.add(part, a[part], now=0.0)
    for part in m.PARTS:
        asm.add(part, b[part], now=0.1)
    for part in m.PARTS:
        if part != 'camera_info':
            asm.add(part, c[part], now=0.2)
    # b's camera_info came after a's bundle began: a's will not come any more.
    assert asm.expire(now=0.3) == [1_000_000_000]
    assert 'camera_info' in warnings[0] and 'came first' in warnings[0]
    # c's camera_info is late, not lost (nothing later on that topic): c waits for it,
    # far longer than a busy mapper's callbacks lag.
    assert asm.expire(now=25.0) == [] and asm.pending() == 1
    kf = asm.add('camera_info', c['camera_info'], now=25.0)
    assert kf is not None and kf.id == 3
    assert asm.counters.timed_out == 1 and asm.counters.completed == 2


def test_assembler_counts_malformed_bundle():
    rng = np.random.default_rng(5)
    asm = kt.BundleAssembler(timeout_s=1.0)
    parts = m.keyframe_to_messages(_keyframe(rng))
    parts['color'].encoding = 'bgr16'
    results = [asm.add(p, parts[p], now=0.0) for p in m.PARTS]
    assert all(r is None for r in results)
    assert asm.counters.malformed == 1

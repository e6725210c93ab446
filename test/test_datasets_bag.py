"""rosbag2 round trips: sequence -> write_bag -> BagSequence, both storages and encodings."""
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from mmdslam_ros.camera import Camera
from mmdslam_ros.datasets import convert
from mmdslam_ros.datasets.bag import (
    IMAGE_TYPE,
    BagSequence,
    TopicNames,
    bag_topics,
    typestore,
    write_bag,
)
from mmdslam_ros.datasets.errors import DatasetError
from mmdslam_ros.datasets.images import decode_image, encode_image
from mmdslam_ros.datasets.sources import detect_kind, open_source
from mmdslam_ros.frame import RGBDFrame
from mmdslam_ros.geometry import se3_exp

CAMERA = Camera(52.5, 53.0, 31.7, 23.2, 64, 48)


@dataclass
class ListSequence:
    """A tiny in-memory sequence of the protocol, with float depth in metres."""

    frames: list
    camera: Camera = CAMERA
    name: str = 'fixture'

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        return self.frames[i]

    @property
    def stamps(self):
        return np.array([f.stamp for f in self.frames])


def make_sequence(n=5, with_gt=True) -> ListSequence:
    rng = np.random.default_rng(7)
    frames = []
    for i in range(n):
        color = rng.integers(0, 256, size=(48, 64, 3), dtype=np.uint8)
        depth = rng.uniform(0.3, 8.0, size=(48, 64)).astype(np.float32)
        depth[rng.random((48, 64)) < 0.1] = 0.0
        T = se3_exp(rng.normal(size=6) * 0.3)
        # Realistic stamps (1.3e9 s) with sub-microsecond parts: ns rounding must hold.
        frames.append(RGBDFrame(1305031102.175304 + i / 30.0, color, depth, CAMERA,
                                T if with_gt else None, i))
    return ListSequence(frames)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
@pytest.mark.parametrize('encoding', ['16UC1', '32FC1'])
def test_round_trip(tmp_path, storage, encoding):
    seq = make_sequence()
    out = tmp_path / 'out.bag'
    stats = write_bag(seq, out, storage=storage, depth_encoding=encoding, progress=False)
    assert stats.frames == 5 and stats.bytes > 5 * 64 * 48 * 3
    topics = bag_topics(out)
    names = TopicNames()
    assert topics[names.color] == ('sensor_msgs/msg/Image', 5)
    assert topics[names.depth] == ('sensor_msgs/msg/Image', 5)
    assert topics[names.camera_info] == ('sensor_msgs/msg/CameraInfo', 5)
    assert topics[names.groundtruth] == ('geometry_msgs/msg/PoseStamped', 5)
    with BagSequence(out) as back:
        assert len(back) == 5 and back.camera == CAMERA
        np.testing.assert_allclose(back.stamps, seq.stamps, rtol=0, atol=1e-9)
        for i in (4, 0, 2):  # random access, not only in order
            frame, orig = back[i], seq[i]
            assert frame.index == i
            np.testing.assert_array_equal(frame.color, orig.color)
            if encoding == '16UC1':
                mm = np.rint(orig.depth.astype(np.float64) * 1000)
                np.testing.assert_array_equal(np.rint(frame.depth.astype(np.float64) * 1000), mm)
                assert np.abs(frame.depth - orig.depth).max() <= 0.0005 + 1e-6
            else:
                np.testing.assert_array_equal(frame.depth, orig.depth)
            np.testing.assert_allclose(frame.gt_pose, orig.gt_pose, atol=1e-9)
        assert [f.index for f in back] == list(range(5))


def test_bare_storage_file_and_source_detection(tmp_path):
    write_bag(make_sequence(3, with_gt=False), tmp_path / 'b.bag', progress=False)
    mcap = tmp_path / 'b.bag' / 'b.bag.mcap'
    assert mcap.is_file() and detect_kind(tmp_path / 'b.bag') == 'bag'
    with open_source(mcap) as seq:
        assert len(seq) == 3 and seq.gt_poses is None and seq[1].gt_pose is None
        np.testing.assert_array_equal(seq[1].color, make_sequence(3)[1].color)


def test_missing_topic_lists_available_topics(tmp_path):
    write_bag(make_sequence(2), tmp_path / 'b.bag', progress=False)
    topics = TopicNames(color='/camera/camera/color/image_raw')
    with pytest.raises(DatasetError, match=r"colour topic '/camera/camera/color/image_raw' is "
                       r"not in the bag; it has: .*/camera/color/image_raw \(sensor_msgs/msg/Im"):
        BagSequence(tmp_path / 'b.bag', topics=topics)


def test_corrupt_and_missing_bag(tmp_path):
    bad = tmp_path / 'garbage.mcap'
    bad.write_bytes(b'\x89MCAP0\r\n' + np.random.default_rng(1).bytes(500))
    with pytest.raises(DatasetError, match=r'garbage\.mcap: corrupt or unreadable bag'):
        BagSequence(bad)
    with pytest.raises(DatasetError, match=r'nothing\.bag: bag does not exist'):
        BagSequence(tmp_path / 'nothing.bag')
    # A truncated storage file in a proper bag folder.
    write_bag(make_sequence(3), tmp_path / 'cut.bag', progress=False)
    storage = tmp_path / 'cut.bag' / 'cut.bag.mcap'
    storage.write_bytes(storage.read_bytes()[:4000])
    with pytest.raises(DatasetError, match=r'cut\.bag'):
        seq = BagSequence(tmp_path / 'cut.bag')
        [seq[i] for i in range(len(seq))]
    with pytest.raises(DatasetError, match='already exists'):
        write_bag(make_sequence(1), tmp_path / 'cut.bag', progress=False)


def test_write_rejects_mismatched_frame_and_leaves_no_bag(tmp_path):
    seq = make_sequence(3)
    seq.frames[2].depth = seq.frames[2].depth[:40]
    with pytest.raises(DatasetError, match=r'frame 2: colour \(48, 64, 3\) / depth \(40, 64\)'):
        write_bag(seq, tmp_path / 'm.bag', progress=False)
    assert not (tmp_path / 'm.bag').exists()


def test_out_of_order_stamps_warn_on_write(tmp_path):
    seq = make_sequence(3)
    seq.frames[1].stamp, seq.frames[2].stamp = seq.frames[2].stamp, seq.frames[1].stamp
    with pytest.warns(UserWarning, match='frame 2 stamp .* is not after the previous one'):
        write_bag(seq, tmp_path / 'o.bag', progress=False)
    with BagSequence(tmp_path / 'o.bag') as back:  # log time = stamp: read back in order
        np.testing.assert_allclose(back.stamps, sorted(seq.stamps), atol=1e-9)
        np.testing.assert_array_equal(back[1].color, seq[2].color)


def test_recorded_stamps_out_of_log_order_are_sorted_with_warning(tmp_path):
    depth = np.ones((48, 64), np.float32)
    _write_realsense_style_bag(tmp_path / 'rs.bag', 'bgr8', depth, order=(1, 0))
    topics = TopicNames(color='/camera/camera/color/image_raw',
                        depth='/camera/camera/aligned_depth_to_color/image_raw')
    with pytest.warns(UserWarning, match='colour stamps .* are out of order'):
        seq = BagSequence(tmp_path / 'rs.bag', topics=topics, camera=CAMERA)
    with seq:
        np.testing.assert_allclose(seq.stamps, [100.0, 100.033])
        assert seq[1].stamp == pytest.approx(100.033)


def _write_realsense_style_bag(path: Path, color_enc: str, depth: np.ndarray,
                               order=(0, 1)) -> np.ndarray:
    """Write a bag like realsense-ros with rs_launch.py: doubled namespace, no ground truth."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    store = typestore()
    t = store.types
    Header, Time, Image = (t['std_msgs/msg/Header'], t['builtin_interfaces/msg/Time'],
                           t['sensor_msgs/msg/Image'])
    rgb = np.random.default_rng(3).integers(0, 256, size=(48, 64, 3), dtype=np.uint8)
    src = rgb[..., ::-1] if color_enc == 'bgr8' else rgb[..., 0]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        color_c = writer.add_connection('/camera/camera/color/image_raw', IMAGE_TYPE,
                                        typestore=store)
        depth_c = writer.add_connection('/camera/camera/aligned_depth_to_color/image_raw',
                                        IMAGE_TYPE, typestore=store)
        for k in range(2):
            header = Header(stamp=Time(sec=100, nanosec=order[k] * 33_000_000), frame_id='cam')
            # Raw bytes built here, not by encode_image, so the reader is checked on its own.
            for conn, image, enc in ((color_c, src, color_enc), (depth_c, depth, '32FC1')):
                data = np.ascontiguousarray(image).astype(image.dtype.newbyteorder('<'))
                step, data = data.nbytes // 48, data.tobytes()
                msg = Image(header=header, height=48, width=64, encoding=enc, is_bigendian=0,
                            step=step, data=np.frombuffer(data, np.uint8))
                # Log times differ from stamps, as in a recording.
                writer.write(conn, 5_000_000_000 + k * 40_000_000 + (conn is depth_c),
                             store.serialize_cdr(msg, IMAGE_TYPE))
    return rgb


@pytest.mark.parametrize('color_enc', ['bgr8', 'mono8'])
def test_recorded_bag_encodings_and_given_camera(tmp_path, color_enc):
    depth = np.full((48, 64), 1.25, np.float32)
    depth[0, 0], depth[0, 1], depth[0, 2] = np.nan, np.inf, -1.0
    rgb = _write_realsense_style_bag(tmp_path / 'rs.bag', color_enc, depth)
    topics = TopicNames(color='/camera/camera/color/image_raw',
                        depth='/camera/camera/aligned_depth_to_color/image_raw',
                        camera_info='/camera/camera/color/camera_info')
    with pytest.raises(DatasetError, match="camera_info topic '/camera/camera/color/camera_info'"):
        BagSequence(tmp_path / 'rs.bag', topics=topics)
    with BagSequence(tmp_path / 'rs.bag', topics=topics, camera=CAMERA) as seq:
        np.testing.assert_allclose(seq.stamps, [100.0, 100.033])
        frame = seq[1]
        expected = rgb if color_enc == 'bgr8' else np.repeat(rgb[..., :1], 3, axis=2)
        np.testing.assert_array_equal(frame.color, expected)
        assert frame.depth[0, :3].tolist() == [0.0, 0.0, 0.0]  # NaN, inf, negative -> invalid
        assert np.all(frame.depth.reshape(-1)[3:] == np.float32(1.25))


def test_16uc1_marks_unrepresentable_depth_invalid():
    depth = np.array([[np.nan, -1.0, np.inf, 70.0, 65.535, 1.2]], np.float32)
    step, data = encode_image(depth, '16UC1')
    assert step == 12
    np.testing.assert_array_equal(np.frombuffer(data, '<u2'), [0, 0, 0, 0, 65535, 1200])


def test_decode_honours_step_and_endianness():
    img = np.arange(6, dtype=np.uint16).reshape(2, 3) * 1000
    padded = np.zeros((2, 8), np.uint8)  # step 8 > 3 * 2 bytes
    padded[:, :6] = img.astype('>u2').view(np.uint8)
    out = decode_image(2, 3, '16UC1', 8, True, padded.tobytes())
    np.testing.assert_array_equal(out, img / 1000.0)
    with pytest.raises(ValueError, match="unsupported image encoding 'yuv422'"):
        decode_image(2, 3, 'yuv422', 6, False, b'\0' * 12)
    with pytest.raises(ValueError, match='rgb8 image of 3x2 needs step >= 9 and 18 bytes'):
        decode_image(2, 3, 'rgb8', 9, False, b'\0' * 10)


def test_convert_command_writes_bag(tmp_path, capsys):
    import argparse

    from test_datasets_readers import make_tum
    folder, stamps, _ = make_tum(tmp_path, name='rgbd_dataset_freiburg2_xyz', n=3)
    parser = argparse.ArgumentParser()
    convert.add_arguments(parser)
    args = parser.parse_args(['auto', str(folder), str(tmp_path / 'tum.bag'), '--no-progress',
                              '--max-frames', '2'])
    assert convert.run(args) == 0
    assert 'wrote 2 frames (640x480)' in capsys.readouterr().out
    with BagSequence(tmp_path / 'tum.bag') as seq:
        assert len(seq) == 2 and seq.camera.fx == 520.9
        np.testing.assert_allclose(seq.stamps, stamps[:2], atol=1e-9)
        # freiburg2 frames are undistorted on reading; the bag holds them as read, with a
        # pinhole camera_info, so reading it does not undistort them again.
        from mmdslam_ros.datasets.tum import TUMSequence
        np.testing.assert_array_equal(seq[1].color, TUMSequence(folder)[1].color)
    assert convert.run(args) == 2  # exists
    assert 'already exists' in capsys.readouterr().err
    args = parser.parse_args(['tum', str(folder), str(folder), '--overwrite'])
    assert convert.run(args) == 2
    assert 'is not a rosbag2 bag; not overwriting' in capsys.readouterr().err
    assert (folder / 'rgb.txt').is_file()
    args = parser.parse_args(['tum', str(tmp_path / 'none'), str(tmp_path / 'x.bag')])
    assert convert.run(args) == 2
    assert 'TUM sequence folder does not exist' in capsys.readouterr().err


def test_convert_synthetic_scene(tmp_path):
    import argparse

    from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence
    parser = argparse.ArgumentParser()
    convert.add_arguments(parser)
    out = tmp_path / 'syn.bag'
    args = parser.parse_args(['synthetic', 'atlanta_room', str(out), '--no-progress',
                              '--max-frames', '1', '--depth-encoding', '32FC1'])
    assert convert.run(args) == 0
    expected = SyntheticSequence(SyntheticConfig(scene='atlanta_room'))[0]
    with BagSequence(out) as seq:
        frame = seq[0]
        assert len(seq) == 1 and seq.camera == expected.camera
        np.testing.assert_array_equal(frame.color, expected.color)
        np.testing.assert_array_equal(frame.depth, expected.depth)
        np.testing.assert_allclose(frame.gt_pose, expected.gt_pose, atol=1e-9)

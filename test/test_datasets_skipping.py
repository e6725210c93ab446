"""Corrupt or missing frames: skipped with a named warning and counted, or raised if strict."""
import warnings

import cv2
import numpy as np
import pytest
from test_datasets_readers import _depth_raw, make_replica, make_scannet, make_tum

from mmdslam_ros.datasets.bag import write_bag
from mmdslam_ros.datasets.errors import DatasetError
from mmdslam_ros.datasets.replica import ReplicaSequence
from mmdslam_ros.datasets.scannet import ScanNetSequence
from mmdslam_ros.datasets.sequence import FrameSkipped, SkippedFrameWarning
from mmdslam_ros.datasets.sources import open_source
from mmdslam_ros.datasets.tum import TUMSequence

N = 8
BAD = 5


def _depth_file(folder, i):
    return folder / (folder / 'depth.txt').read_text().splitlines()[3 + i].split()[1]


def _color_file(folder, i):
    return folder / (folder / 'rgb.txt').read_text().splitlines()[3 + i].split()[1]


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])


def _wrong_size(path):
    assert cv2.imwrite(str(path), _depth_raw(0, 32, 24))


DAMAGE = {
    'truncated': (_truncate, r'truncated depth image'),
    'missing': (lambda p: p.unlink(), r'missing depth image file'),
    'zero-byte': (lambda p: p.write_bytes(b''), r'empty depth image file \(0 bytes\)'),
    'wrong-size': (_wrong_size, r'depth image is 32x24, the camera is 64x48'),
}


@pytest.mark.parametrize('damage', sorted(DAMAGE))
def test_tum_damaged_depth_is_skipped_with_named_warning(tmp_path, damage):
    folder, stamps, poses = make_tum(tmp_path, n=N, w=64, h=48)
    (folder / 'camera.yaml').write_text('fx: 50\nfy: 50\ncx: 31.5\ncy: 23.5\nwidth: 64\n'
                                        'height: 48\n')
    bad_file = _depth_file(folder, BAD)
    damage_fn, reason = DAMAGE[damage]
    damage_fn(bad_file)
    with pytest.warns(SkippedFrameWarning, match=rf'{bad_file.name}: skipping frame {BAD} of '
                      rf'{N}: {reason}'):
        seq = open_source(folder)
    assert len(seq) == N - 1 and len(seq.skipped) == 1
    entry = seq.skipped[0]
    assert (entry.frame, entry.path) == (BAD, str(bad_file))
    frames = list(seq)
    assert [f.index for f in frames] == list(range(N - 1))
    # The frames after the hole keep their own stamps, poses and images.
    kept = [k for k in range(N) if k != BAD]
    np.testing.assert_allclose([f.stamp for f in frames], np.array(stamps)[kept])
    np.testing.assert_allclose(frames[BAD].gt_pose, poses[BAD + 1], atol=1e-6)
    np.testing.assert_allclose(frames[BAD].depth, _depth_raw(BAD + 1, 64, 48) / 5000.0,
                               rtol=1e-6)
    assert [seq.source_index(i) for i in range(len(seq))] == kept
    with pytest.raises(DatasetError, match=bad_file.name):
        list(open_source(folder, strict=True))


def test_damage_found_only_when_decoding_is_skipped_by_iteration(tmp_path):
    folder, _, _ = make_tum(tmp_path, n=N, w=64, h=48)
    (folder / 'camera.yaml').write_text('fx: 50\nfy: 50\ncx: 31.5\ncy: 23.5\nwidth: 64\n'
                                        'height: 48\n')
    bad_file = _color_file(folder, BAD)
    data = bytearray(bad_file.read_bytes())
    data[40:-20] = bytes(len(data) - 60)      # intact header and end chunk, garbage inside
    bad_file.write_bytes(bytes(data))
    seq = TUMSequence(folder)
    assert len(seq) == N and not seq.skipped            # the header check passes it
    with pytest.warns(SkippedFrameWarning, match=rf'{bad_file.name}: skipping frame {BAD}'):
        frames = list(seq)
    assert len(frames) == N - 1 and [s.frame for s in seq.skipped] == [BAD]
    with pytest.raises(FrameSkipped, match=rf'frame {BAD} skipped'):
        seq[BAD]
    assert len(seq.skipped) == 1                        # counted once per frame
    with pytest.raises(DatasetError, match=bad_file.name):
        TUMSequence(folder, strict=True)[BAD]


def test_replica_and_scannet_skip_missing_and_truncated(tmp_path):
    folder, poses = make_replica(tmp_path, n=4, w=1200, h=680)
    (folder / 'results' / 'depth000001.png').unlink()
    _truncate(folder / 'results' / 'frame000002.jpg')
    with pytest.warns(SkippedFrameWarning) as record:
        seq = ReplicaSequence(folder)
    assert len(record) == 2 and len(seq) == 2
    assert [(s.frame, s.reason) for s in seq.skipped] == [
        (1, 'missing depth image file'),
        (2, f'truncated colour image: the JPEG has no end marker '
            f'({(folder / "results" / "frame000002.jpg").stat().st_size} bytes)')]
    np.testing.assert_allclose(seq[1].gt_pose, poses[3], atol=1e-8)
    with pytest.raises(DatasetError, match='mismatched Replica counts'):
        ReplicaSequence(folder, strict=True)

    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        scannet, _ = make_scannet(tmp_path, n=4, bad_pose_index=-1)
    (scannet / 'depth' / '0.png').write_bytes(b'')
    (scannet / 'color' / '3.jpg').unlink()
    with pytest.warns(SkippedFrameWarning):
        seq = ScanNetSequence(scannet)
    assert [s.frame for s in seq.skipped] == [0, 3] and len(seq) == 2
    assert seq.camera.width == 64 and len(list(seq)) == 2
    with pytest.raises(DatasetError):
        ScanNetSequence(scannet, strict=True)


def test_bag_conversion_drops_skipped_frames(tmp_path):
    folder, stamps, _ = make_tum(tmp_path, n=N, w=64, h=48)
    (folder / 'camera.yaml').write_text('fx: 50\nfy: 50\ncx: 31.5\ncy: 23.5\nwidth: 64\n'
                                        'height: 48\n')
    _truncate(_depth_file(folder, BAD))
    with pytest.warns(SkippedFrameWarning):
        seq = open_source(folder)
    stats = write_bag(seq, tmp_path / 'bag', progress=False)
    assert stats.frames == N - 1
    with open_source(tmp_path / 'bag') as bag:
        assert len(bag) == N - 1 and not bag.skipped
        np.testing.assert_allclose(bag.stamps, np.delete(stamps, BAD), atol=1e-6)


def test_every_frame_unreadable_is_an_error(tmp_path):
    folder, _, _ = make_tum(tmp_path, n=2, w=64, h=48)
    (folder / 'camera.yaml').write_text('fx: 50\nfy: 50\ncx: 31.5\ncy: 23.5\nwidth: 64\n'
                                        'height: 48\n')
    for i in range(2):
        _depth_file(folder, i).write_bytes(b'')
    with pytest.raises(DatasetError, match='none of the 2 listed frames is readable'), \
            warnings.catch_warnings():
        warnings.simplefilter('ignore')
        open_source(folder)


def _bag_with_short_depth_message(path, bad=1, n=3):
    """Write n frames (colour + 32FC1 depth) whose frame `bad` depth data is cut short."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from mmdslam_ros.datasets.bag import IMAGE_TYPE, typestore
    store = typestore()
    t = store.types
    Header, Time, Image = (t['std_msgs/msg/Header'], t['builtin_interfaces/msg/Time'],
                           t['sensor_msgs/msg/Image'])
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        color_c = writer.add_connection('/color', IMAGE_TYPE, typestore=store)
        depth_c = writer.add_connection('/depth', IMAGE_TYPE, typestore=store)
        for k in range(n):
            header = Header(stamp=Time(sec=100, nanosec=k * 33_000_000), frame_id='cam')
            rgb = np.full((48, 64, 3), 50 + k, np.uint8)
            depth = np.full((48, 64), 1.0 + k, '<f4')
            for conn, image, enc in ((color_c, rgb, 'rgb8'), (depth_c, depth, '32FC1')):
                data = np.frombuffer(image.tobytes(), np.uint8)
                if conn is depth_c and k == bad:
                    data = data[:100]
                msg = Image(header=header, height=48, width=64, encoding=enc, is_bigendian=0,
                            step=image.nbytes // 48, data=data)
                writer.write(conn, 1_000_000_000 + k * 33_000_000 + (conn is depth_c),
                             store.serialize_cdr(msg, IMAGE_TYPE))


def test_bag_corrupt_message_is_skipped_by_iteration(tmp_path):
    from mmdslam_ros.camera import Camera
    from mmdslam_ros.datasets.bag import BagSequence, TopicNames
    _bag_with_short_depth_message(tmp_path / 'b.bag')
    topics = TopicNames(color='/color', depth='/depth')
    camera = Camera(50.0, 50.0, 31.5, 23.5, 64, 48)
    with BagSequence(tmp_path / 'b.bag', topics=topics, camera=camera) as seq:
        assert len(seq) == 3
        with pytest.warns(SkippedFrameWarning, match=r"skipping frame 1 of 3: topic '/depth'"):
            frames = list(seq)
        assert [f.depth[0, 0] for f in frames] == [1.0, 3.0] and len(seq.skipped) == 1
        with pytest.raises(FrameSkipped, match='frame 1 skipped'):
            seq[1]
    with BagSequence(tmp_path / 'b.bag', topics=topics, camera=camera, strict=True) as seq:
        with pytest.raises(DatasetError, match="topic '/depth'"):
            seq[1]


def test_convert_skips_or_stops_at_a_truncated_frame(tmp_path, capsys):
    import argparse

    from mmdslam_ros.datasets import convert
    folder, _, _ = make_tum(tmp_path, n=N, w=64, h=48)
    (folder / 'camera.yaml').write_text('fx: 50\nfy: 50\ncx: 31.5\ncy: 23.5\nwidth: 64\n'
                                        'height: 48\n')
    _truncate(_depth_file(folder, BAD))
    parser = argparse.ArgumentParser()
    convert.add_arguments(parser)
    with pytest.warns(SkippedFrameWarning):
        assert convert.run(parser.parse_args(['tum', str(folder), str(tmp_path / 'a.bag'),
                                              '--no-progress'])) == 0
    assert f'wrote {N - 1} frames' in capsys.readouterr().out
    assert convert.run(parser.parse_args(['tum', str(folder), str(tmp_path / 'b.bag'),
                                          '--no-progress', '--strict'])) == 2
    assert 'not a readable depth PNG' in capsys.readouterr().err
    assert not (tmp_path / 'b.bag').exists()

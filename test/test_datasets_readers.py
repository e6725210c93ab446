"""TUM, Replica and ScanNet readers on tiny fixture folders written in each exact format."""
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from mmdslam_ros.camera import Camera
from mmdslam_ros.datasets.errors import DatasetError
from mmdslam_ros.datasets.images import read_color, read_depth_png
from mmdslam_ros.datasets.replica import ReplicaSequence
from mmdslam_ros.datasets.scannet import ScanNetSequence
from mmdslam_ros.datasets.sequence import sequence_name
from mmdslam_ros.datasets.sources import detect_kind, open_source
from mmdslam_ros.datasets.tum import TUMSequence, associate
from mmdslam_ros.geometry import pose_to_tum, se3_exp

W, H = 64, 48


def _color(i: int, w: int = W, h: int = H) -> np.ndarray:
    rng = np.random.default_rng(i)
    # Smooth content: JPEG keeps it within a few levels, so values can be compared.
    base = rng.integers(40, 200, size=3)
    ramp = np.linspace(0, 40, w, dtype=np.float64)[None, :, None]
    return np.clip(base + ramp + np.zeros((h, 1, 1)), 0, 255).astype(np.uint8)


def _depth_raw(i: int, w: int = W, h: int = H) -> np.ndarray:
    rng = np.random.default_rng(100 + i)
    raw = rng.integers(1000, 20000, size=(h, w)).astype(np.uint16)
    raw[0, :5] = 0  # holes must stay 0
    return raw


def _write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def _write_depth(path: Path, raw: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), raw)


def _poses(n: int) -> list[np.ndarray]:
    return [se3_exp(np.array([0.1 * i, -0.05 * i, 0.02 * i, 0.01 * i, 0.03 * i, -0.02 * i]))
            for i in range(n)]


def make_tum(root: Path, name='rgbd_dataset_freiburg3_office', n=4, far_depth_index=None,
             w=640, h=480):
    """Write a TUM folder; depth stamps jittered by a few ms, optionally one 25 ms away."""
    folder = root / name
    t0 = 1305031102.175304
    rgb_lines = ['# color images', '# file: rgbd_dataset', '# timestamp filename']
    depth_lines = ['# depth maps', '# file: rgbd_dataset', '# timestamp filename']
    gt_lines = ['# ground truth trajectory', '# file: rgbd_dataset',
                '# timestamp tx ty tz qx qy qz qw']
    stamps = []
    for i in range(n):
        t = t0 + i / 30.0
        stamps.append(t)
        dt = 0.025 if i == far_depth_index else (0.004 if i % 2 else -0.003)
        _write_rgb(folder / 'rgb' / f'{t:.6f}.png', _color(i, w, h))
        _write_depth(folder / 'depth' / f'{t + dt:.6f}.png', _depth_raw(i, w, h))
        rgb_lines.append(f'{t:.6f} rgb/{t:.6f}.png')
        depth_lines.append(f'{t + dt:.6f} depth/{t + dt:.6f}.png')
    poses = _poses(n)
    for t, T in zip(stamps, poses):
        gt_lines.append(f'{t:.4f} ' + ' '.join(f'{v:.7f}' for v in pose_to_tum(T)))
    (folder / 'rgb.txt').write_text('\n'.join(rgb_lines) + '\n')
    (folder / 'depth.txt').write_text('\n'.join(depth_lines) + '\n')
    (folder / 'groundtruth.txt').write_text('\n'.join(gt_lines) + '\n')
    return folder, stamps, poses


def make_replica(root: Path, n=3, w=W, h=H):
    folder = root / 'room0'
    poses = _poses(n)
    for i in range(n):
        _write_rgb(folder / 'results' / f'frame{i:06d}.jpg', _color(i, w, h))
        _write_depth(folder / 'results' / f'depth{i:06d}.png', _depth_raw(i, w, h))
    (folder / 'traj.txt').write_text(
        ''.join(' '.join(f'{v:.9e}' for v in T.reshape(-1)) + '\n' for T in poses))
    return folder, poses


def make_scannet(root: Path, n=3, bad_pose_index=1):
    folder = root / 'scene0000_00'
    poses = _poses(n)
    for i in range(n):
        _write_rgb(folder / 'color' / f'{i}.jpg', _color(i, 2 * W, 2 * H))
        _write_depth(folder / 'depth' / f'{i}.png', _depth_raw(i))
        text = ('-inf -inf -inf -inf\n' * 4 if i == bad_pose_index
                else ''.join(' '.join(f'{v:.9f}' for v in row) + '\n' for row in poses[i]))
        (folder / 'pose').mkdir(parents=True, exist_ok=True)
        (folder / 'pose' / f'{i}.txt').write_text(text)
    (folder / 'intrinsic').mkdir(parents=True, exist_ok=True)
    K = np.array([[57.5, 0, 31.7, 0], [0, 57.9, 23.6, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    (folder / 'intrinsic' / 'intrinsic_depth.txt').write_text(
        ''.join(' '.join(f'{v:.6f}' for v in row) + '\n' for row in K))
    return folder, poses


# --- TUM ----------------------------------------------------------------------------------

def test_tum_reads_values_units_and_groundtruth(tmp_path):
    folder, stamps, poses = make_tum(tmp_path)
    seq = TUMSequence(folder)
    assert len(seq) == 4 and seq.name == folder.name
    np.testing.assert_allclose(seq.stamps, stamps)
    for i, frame in enumerate(seq):
        assert frame.index == i and frame.color.dtype == np.uint8
        np.testing.assert_array_equal(frame.color, _color(i, 640, 480))  # PNG is lossless
        assert frame.depth.dtype == np.float32
        np.testing.assert_allclose(frame.depth, _depth_raw(i, 640, 480) / 5000.0, rtol=1e-6)
        assert frame.depth[0, 0] == 0.0
        # groundtruth.txt stamps are rounded to 0.1 ms, so the pose is interpolated.
        np.testing.assert_allclose(frame.gt_pose, poses[i], atol=2e-3)
    assert seq.camera == Camera(535.4, 539.2, 320.1, 247.6, 640, 480)
    assert seq.distortion is None          # freiburg3's images are undistorted already


def test_tum_association_drops_far_depth(tmp_path):
    folder, stamps, _ = make_tum(tmp_path, n=5, far_depth_index=2)
    seq = TUMSequence(folder)
    assert len(seq) == 4
    np.testing.assert_allclose(seq.stamps, [stamps[i] for i in (0, 1, 3, 4)])
    np.testing.assert_allclose(seq[2].depth, _depth_raw(3, 640, 480) / 5000.0, rtol=1e-6)


def test_associate_is_one_to_one_and_greedy():
    first = np.array([0.0, 0.010, 0.100])
    second = np.array([0.008, 0.0301, 0.5])
    # 0.010 takes 0.008 (diff 2 ms) before 0.0 can; 0.0 is then 30.1 ms from 0.0301: unpaired.
    assert associate(first, second, 0.02) == [(1, 0)]
    assert associate(first, second, 0.031) == [(0, 1), (1, 0)]


@pytest.mark.parametrize('index', [1, 2])
def test_tum_freiburg1_and_2_frames_come_out_undistorted(tmp_path, index):
    from mmdslam_ros.undistortion import Undistorter
    folder, _, _ = make_tum(tmp_path, name=f'rgbd_dataset_freiburg{index}_desk', n=2)
    seq = TUMSequence(folder)
    assert seq.distortion is not None and seq.distortion[0] > 0.2   # TUM's k1
    raw = TUMSequence(folder, camera=seq.camera)                    # no distortion given
    assert raw.distortion is None
    und = Undistorter(seq.camera, seq.distortion)
    f, r = seq[1], raw[1]
    np.testing.assert_array_equal(r.color, _color(1, 640, 480))
    np.testing.assert_array_equal(f.color, und.color(r.color))
    np.testing.assert_array_equal(f.depth, und.depth(r.depth))
    assert not np.array_equal(f.color, r.color)
    # Depth is moved, never blended: every undistorted value is one of the raw values.
    assert np.isin(f.depth[f.depth > 0], r.depth).all()


def test_tum_camera_yaml_distortion_is_read_and_checked(tmp_path):
    folder, _, _ = make_tum(tmp_path, name='my_recording', n=2)
    base = 'fx: 500\nfy: 500\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\n'
    (folder / 'camera.yaml').write_text(base + 'distortion: [0.1, -0.2, 0, 0, 0.05]\n')
    np.testing.assert_allclose(TUMSequence(folder).distortion, [0.1, -0.2, 0, 0, 0.05])
    (folder / 'camera.yaml').write_text(base + 'distortion: [0, 0, 0, 0, 0]\n')
    assert TUMSequence(folder).distortion is None
    (folder / 'camera.yaml').write_text(base + 'distortion: [0.1, 0.2, 0.3]\n')
    with pytest.raises(DatasetError, match='distortion has 3 coefficients'):
        TUMSequence(folder)
    (folder / 'camera.yaml').write_text(base + 'distortion: [0.1, .nan, 0, 0]\n')
    with pytest.raises(DatasetError, match='not all finite'):
        TUMSequence(folder)


@pytest.mark.parametrize('index,expected', [(1, 517.3), (2, 520.9), (3, 535.4)])
def test_tum_freiburg_intrinsics_from_folder_name(tmp_path, index, expected):
    folder, _, _ = make_tum(tmp_path, name=f'rgbd_dataset_freiburg{index}_desk', n=2)
    assert TUMSequence(folder).camera.fx == expected


def test_tum_camera_yaml_and_argument_override(tmp_path):
    folder, _, _ = make_tum(tmp_path, name='my_recording', n=2, w=W, h=H)
    with pytest.raises(DatasetError, match='my_recording'):
        TUMSequence(folder)
    (folder / 'camera.yaml').write_text(
        'fx: 50.0\nfy: 51.0\ncx: 31.5\ncy: 23.5\nwidth: 64\nheight: 48\ndepth_scale: 1000.0\n')
    seq = TUMSequence(folder)
    assert seq.camera == Camera(50.0, 51.0, 31.5, 23.5, 64, 48)
    np.testing.assert_allclose(seq[0].depth, _depth_raw(0) / 1000.0, rtol=1e-6)
    given = Camera(40.0, 40.0, 32.0, 24.0, 64, 48)
    assert TUMSequence(folder, camera=given).camera == given


def test_tum_malformed_groundtruth_line_names_file_and_line(tmp_path):
    folder, _, _ = make_tum(tmp_path, n=3)
    lines = (folder / 'groundtruth.txt').read_text().splitlines()
    lines[4] = lines[4].rsplit(' ', 2)[0]  # line 5: two values short
    (folder / 'groundtruth.txt').write_text('\n'.join(lines) + '\n')
    with pytest.raises(DatasetError, match=r'groundtruth\.txt:5'):
        TUMSequence(folder)


def test_tum_non_numeric_pose_names_line(tmp_path):
    folder, _, _ = make_tum(tmp_path, n=3)
    lines = (folder / 'groundtruth.txt').read_text().splitlines()
    lines[3] = lines[3].replace(lines[3].split()[2], 'abc', 1)
    (folder / 'groundtruth.txt').write_text('\n'.join(lines) + '\n')
    with pytest.raises(DatasetError, match=r'groundtruth\.txt:4: non-numeric'):
        TUMSequence(folder)


def test_tum_missing_and_corrupt_files(tmp_path):
    folder, stamps, _ = make_tum(tmp_path, n=3)
    (folder / 'rgb' / f'{stamps[1]:.6f}.png').unlink()
    seq = TUMSequence(folder, strict=True)
    with pytest.raises(DatasetError, match=rf'{stamps[1]:.6f}\.png: missing'):
        seq[1]
    depth_file = folder / (folder / 'depth.txt').read_text().splitlines()[3 + 2].split()[1]
    depth_file.write_bytes(b'\x89PNG garbage bytes, not an image')
    with pytest.raises(DatasetError, match=depth_file.name):
        seq[2]
    (folder / 'depth.txt').unlink()
    with pytest.raises(DatasetError, match='depth.txt'):
        TUMSequence(folder)


def test_tum_out_of_order_stamps_are_sorted_with_warning(tmp_path):
    folder, stamps, _ = make_tum(tmp_path, n=3)
    lines = (folder / 'rgb.txt').read_text().splitlines()
    lines[3], lines[5] = lines[5], lines[3]
    (folder / 'rgb.txt').write_text('\n'.join(lines) + '\n')
    with pytest.warns(UserWarning, match='rgb.txt: stamps are out of order'):
        seq = TUMSequence(folder)
    np.testing.assert_allclose(seq.stamps, stamps)


# --- image files ------------------------------------------------------------------------

def test_eight_bit_depth_png_is_rejected(tmp_path):
    path = tmp_path / 'depth8.png'
    cv2.imwrite(str(path), np.full((H, W), 100, np.uint8))
    with pytest.raises(DatasetError, match=r'depth8\.png.*16-bit'):
        read_depth_png(path, 5000.0)


def test_corrupt_and_missing_colour(tmp_path):
    bad = tmp_path / 'bad.jpg'
    bad.write_bytes(np.random.default_rng(0).bytes(300))
    with pytest.raises(DatasetError, match=r'bad\.jpg'):
        read_color(bad)
    with pytest.raises(DatasetError, match=r'none\.png: missing'):
        read_color(tmp_path / 'none.png')


# --- Replica ------------------------------------------------------------------------------

def test_replica_values_poses_and_stamps(tmp_path):
    folder, poses = make_replica(tmp_path, w=1200, h=680)
    seq = ReplicaSequence(folder)
    assert seq.camera == Camera(600.0, 600.0, 599.5, 339.5, 1200, 680)
    assert len(seq) == 3
    np.testing.assert_allclose(seq.stamps, [0, 1 / 30, 2 / 30])
    frame = seq[2]
    np.testing.assert_allclose(frame.depth, _depth_raw(2, 1200, 680) / 6553.5, rtol=1e-6)
    assert np.abs(frame.color.astype(int) - _color(2, 1200, 680)).max() <= 4  # JPEG
    np.testing.assert_allclose(frame.gt_pose, poses[2], atol=1e-8)
    np.testing.assert_allclose(seq.gt_poses, np.stack(poses), atol=1e-8)
    assert ReplicaSequence(folder, fps=10.0).stamps[1] == pytest.approx(0.1)


def test_replica_mismatched_counts_and_bad_traj_line(tmp_path):
    folder, _ = make_replica(tmp_path)
    traj = folder / 'traj.txt'
    lines = traj.read_text().splitlines()
    traj.write_text('\n'.join(lines[:2]) + '\n')
    with pytest.raises(DatasetError, match='mismatched Replica counts: 3 .* 2 poses'):
        ReplicaSequence(folder)
    traj.write_text('\n'.join([lines[0], lines[1], lines[2] + ' 1.0']) + '\n')
    with pytest.raises(DatasetError, match=r'traj\.txt:3: expected 16'):
        ReplicaSequence(folder)


def test_replica_camera_size_mismatch_names_file(tmp_path):
    folder, _ = make_replica(tmp_path)  # 64x48 images, the Replica camera is 1200x680
    with pytest.raises(DatasetError, match=r'frame000000\.jpg: colour is 64x48'):
        ReplicaSequence(folder, strict=True)[0]
    # Not strict: every frame fails the size check when opening, and the error says why.
    with pytest.raises(DatasetError, match=r'none of the 3 .*depth000000\.png: depth image is '
                       r'64x48, the camera is 1200x680'), warnings.catch_warnings():
        warnings.simplefilter('ignore')
        ReplicaSequence(folder)


# --- ScanNet ------------------------------------------------------------------------------

def test_scannet_resizes_colour_and_handles_inf_pose(tmp_path):
    folder, poses = make_scannet(tmp_path)
    with pytest.warns(UserWarning, match='1 of 3 poses are invalid'):
        seq = ScanNetSequence(folder)
    assert seq.camera == Camera(57.5, 57.9, 31.7, 23.6, W, H)
    frame = seq[0]
    assert frame.color.shape == (H, W, 3)
    expected = cv2.resize(_color(0, 2 * W, 2 * H), (W, H), interpolation=cv2.INTER_AREA)
    assert np.abs(frame.color.astype(int) - expected).max() <= 4
    np.testing.assert_allclose(frame.depth, _depth_raw(0) / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(frame.gt_pose, poses[0], atol=1e-8)
    assert seq[1].gt_pose is None and np.isnan(seq.gt_poses[1]).all()
    np.testing.assert_allclose(seq[2].gt_pose, poses[2], atol=1e-8)


def test_scannet_numeric_order_and_mismatch(tmp_path):
    folder, _ = make_scannet(tmp_path, n=11, bad_pose_index=-1)
    seq = ScanNetSequence(folder)
    assert [Path(p).stem for p in seq._color_files][:3] == ['0', '1', '2']
    np.testing.assert_allclose(seq[10].depth, _depth_raw(10) / 1000.0, rtol=1e-6)
    (folder / 'pose' / '10.txt').unlink()
    with pytest.raises(DatasetError, match='11 color.*10 pose'):
        ScanNetSequence(folder)


def test_scannet_bad_pose_file_named(tmp_path):
    folder, _ = make_scannet(tmp_path, bad_pose_index=-1)
    (folder / 'pose' / '2.txt').write_text('1 0 0\n0 1 0\n')
    with pytest.raises(DatasetError, match=r'2\.txt: expected 16'):
        ScanNetSequence(folder)


# --- source detection ---------------------------------------------------------------------

def test_open_source_detects_layouts(tmp_path):
    tum, _, _ = make_tum(tmp_path, n=2)
    replica, _ = make_replica(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        scannet, _ = make_scannet(tmp_path)
        assert isinstance(open_source(scannet), ScanNetSequence)
    assert (detect_kind(tum), detect_kind(replica)) == ('tum', 'replica')
    assert isinstance(open_source(tum), TUMSequence)
    assert len(open_source(replica, strict=True)) == 3
    (tmp_path / 'empty').mkdir()
    with pytest.raises(DatasetError, match='unknown dataset layout'):
        open_source(tmp_path / 'empty')
    with pytest.raises(DatasetError, match='does not exist'):
        open_source(tmp_path / 'nothing')



def test_readers_share_indexing_bounds_and_unknown_pose(tmp_path):
    folder, poses = make_replica(tmp_path, w=1200, h=680)
    seq = ReplicaSequence(folder)
    last = seq[-1]
    assert last.index == 2 and last.stamp == pytest.approx(2 / 30)
    np.testing.assert_allclose(last.gt_pose, poses[2], atol=1e-8)
    for bad in (3, -4):
        with pytest.raises(IndexError, match=rf'{folder.name}: frame {bad} out of range'):
            seq[bad]
    seq.gt_poses[1] = np.nan            # an unknown pose is None, not a NaN matrix
    assert seq[1].gt_pose is None and seq.gt_pose(1) is None
    frame = seq[0]
    frame.gt_pose[0, 3] += 1.0          # frames get copies: the sequence is unchanged
    np.testing.assert_allclose(seq.gt_poses[0], poses[0], atol=1e-8)
    assert [f.index for f in seq] == [0, 1, 2]


def test_sequence_name_of_readers_and_synthetic(tmp_path):
    from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence
    folder, _ = make_replica(tmp_path, w=1200, h=680)
    assert sequence_name(ReplicaSequence(folder)) == folder.name
    synthetic = SyntheticSequence(SyntheticConfig(scene='office_boxes', n_frames=2,
                                                  width=64, height=48))
    assert sequence_name(synthetic) == 'office_boxes'

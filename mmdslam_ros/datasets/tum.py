"""TUM RGB-D reader (DESIGN §5): rgb.txt, depth.txt, groundtruth.txt, depth PNG x5000.

Colour and depth are paired as TUM's `associate.py` does (one-to-one, greedily by the
smallest stamp difference, at most `max_dt` apart). Ground truth is interpolated at the
colour stamp (linear translation, slerp rotation) when two samples bracket it within
`max_dt`, else the nearest sample within `max_dt` is used, else the pose is unknown (NaN).
"""
from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

from mmdslam_ros.camera import Camera
from mmdslam_ros.datasets.errors import DatasetError
from mmdslam_ros.datasets.images import (
    read_camera_distortion,
    read_camera_yaml,
    shipped_camera_file,
)
from mmdslam_ros.datasets.sequence import FrameSequence
from mmdslam_ros.geometry import pose_from_tum, quat_to_rotation, rotation_to_quat
from mmdslam_ros.undistortion import Undistorter, check_coefficients

TUM_DEPTH_SCALE = 5000.0


def read_tum_list(path: Path, columns: int, kind: str) -> tuple[np.ndarray, list]:
    """Read a TUM text file: '#' comments, then `stamp value...` lines.

    Args:
        path: the text file.
        columns: values after the stamp on each line.
        kind: what the file lists, for messages.

    Returns:
        (stamps [N] float64 seconds, rows: N pairs (line number, `columns` strings)), in
        file order.

    Raises:
        DatasetError: missing file or a malformed line (file and line number named).
    """
    if not path.is_file():
        raise DatasetError(path, f'missing {kind} file')
    try:
        text = path.read_text(encoding='utf-8')
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(path, f'cannot read {kind} file as UTF-8 text: {exc}') from None
    stamps, values = [], []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith('#'):
            continue
        parts = re.split(r'[\s,]+', line)
        if len(parts) != columns + 1:
            raise DatasetError(path, f'expected a stamp and {columns} value(s), got '
                               f'{len(parts)} field(s): {line[:60]!r}', line=number)
        try:
            stamp = float(parts[0])
        except ValueError:
            raise DatasetError(path, f'bad stamp {parts[0]!r}', line=number) from None
        if not np.isfinite(stamp):
            raise DatasetError(path, f'non-finite stamp {parts[0]!r}', line=number)
        stamps.append(stamp)
        values.append((number, parts[1:]))
    return np.array(stamps, dtype=np.float64), values


def _sorted_by_stamp(path: Path, stamps: np.ndarray, values: list) -> tuple[np.ndarray, list]:
    if np.all(np.diff(stamps) >= 0):
        return stamps, values
    warnings.warn(f'{path}: stamps are out of order; sorting them', stacklevel=3)
    order = np.argsort(stamps, kind='stable')
    return stamps[order], [values[i] for i in order]


def associate(first: np.ndarray, second: np.ndarray, max_dt: float) -> list[tuple[int, int]]:
    """Pair stamps one-to-one, greedily by smallest difference, at most `max_dt` apart.

    Args:
        first: [N] stamps (seconds).
        second: [M] stamps (seconds).
        max_dt: largest accepted difference (seconds).

    Returns:
        (index into first, index into second) pairs, ordered by the first stamp.
    """
    first, second = np.asarray(first, np.float64), np.asarray(second, np.float64)
    order = np.argsort(second, kind='stable')
    sorted_second = second[order]
    lo = np.searchsorted(sorted_second, first - max_dt, side='left')
    hi = np.searchsorted(sorted_second, first + max_dt, side='right')
    candidates = []
    for i, (a, b) in enumerate(zip(lo, hi)):
        for k in range(a, b):
            diff = abs(first[i] - sorted_second[k])
            if diff <= max_dt:
                candidates.append((diff, i, int(order[k])))
    candidates.sort()
    used_first, used_second, pairs = set(), set(), []
    for _, i, j in candidates:
        if i not in used_first and j not in used_second:
            used_first.add(i)
            used_second.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def _slerp(q0: np.ndarray, q1: np.ndarray, w: float) -> np.ndarray:
    if np.dot(q0, q1) < 0:
        q1 = -q1
    dot = min(1.0, float(np.dot(q0, q1)))
    theta = np.arccos(dot)
    if theta < 1e-9:
        q = (1 - w) * q0 + w * q1
    else:
        q = (np.sin((1 - w) * theta) * q0 + np.sin(w * theta) * q1) / np.sin(theta)
    return q / np.linalg.norm(q)


def interpolate_poses(gt_stamps: np.ndarray, gt_poses: np.ndarray, stamps: np.ndarray,
                      max_dt: float) -> np.ndarray:
    """Look up poses at `stamps`: interpolated between bracketing samples, else nearest.

    Args:
        gt_stamps: [G] sorted sample stamps (seconds).
        gt_poses: [G, 4, 4] sampled T_wc.
        stamps: [N] query stamps.
        max_dt: a sample further than this from the query is not used.

    Returns:
        [N, 4, 4] T_wc, NaN-filled where no sample is within `max_dt`.
    """
    out = np.full((len(stamps), 4, 4), np.nan)
    if len(gt_stamps) == 0:
        return out
    for n, t in enumerate(stamps):
        k = int(np.searchsorted(gt_stamps, t))
        before, after = k - 1, k
        has_before = before >= 0 and t - gt_stamps[before] <= max_dt
        has_after = after < len(gt_stamps) and gt_stamps[after] - t <= max_dt
        if has_after and gt_stamps[after] == t:
            out[n] = gt_poses[after]
        elif has_before and has_after:
            t0, t1 = gt_stamps[before], gt_stamps[after]
            w = (t - t0) / (t1 - t0)
            T0, T1 = gt_poses[before], gt_poses[after]
            q = _slerp(rotation_to_quat(T0[:3, :3]), rotation_to_quat(T1[:3, :3]), w)
            out[n] = np.eye(4)
            out[n, :3, :3] = quat_to_rotation(q)
            out[n, :3, 3] = (1 - w) * T0[:3, 3] + w * T1[:3, 3]
        elif has_before or has_after:
            nearest = before if not has_after or (
                has_before and t - gt_stamps[before] <= gt_stamps[after] - t) else after
            out[n] = gt_poses[nearest]
    return out


def read_tum_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory file (`stamp tx ty tz qx qy qz qw`).

    Returns:
        (stamps [N] sorted, poses [N, 4, 4] T_wc).
    """
    stamps, values = read_tum_list(path, 7, 'trajectory')
    stamps, values = _sorted_by_stamp(path, stamps, values)
    poses = np.empty((len(stamps), 4, 4))
    for n, (line, row) in enumerate(values):
        try:
            numbers = np.array([float(v) for v in row])
        except ValueError:
            raise DatasetError(path, f'non-numeric pose {" ".join(row)!r}', line=line) from None
        if not np.all(np.isfinite(numbers)) or np.linalg.norm(numbers[3:]) < 1e-9:
            raise DatasetError(path, f'invalid pose {" ".join(row)!r}', line=line)
        poses[n] = pose_from_tum(numbers)
    return stamps, poses


def freiburg_camera_file(folder: Path) -> Path:
    """Return the shipped camera file (intrinsics, distortion) of a TUM folder name."""
    match = re.search(r'freiburg([123])', folder.resolve().name)
    if not match:
        raise DatasetError(folder, 'cannot tell the camera: pass a Camera, add camera.yaml '
                           '(fx fy cx cy width height depth_scale) to the folder, or keep '
                           'the TUM name (rgbd_dataset_freiburg{1,2,3}_...)')
    return shipped_camera_file(f'tum_fr{match.group(1)}')


class TUMSequence(FrameSequence):
    """A TUM RGB-D sequence folder, read lazily in the sequence protocol."""

    def __init__(self, path: str | Path, camera: Camera | None = None, max_dt: float = 0.02,
                 depth_scale: float | None = None, strict: bool = False,
                 distortion=None):
        """Index the folder: lists, association, ground truth and intrinsics.

        Args:
            path: folder with rgb.txt, depth.txt and (optionally) groundtruth.txt.
            camera: intrinsics; else camera.yaml in the folder; else freiburg1/2/3 from
                the folder name.
            max_dt: largest stamp difference (s) for association and ground truth.
            depth_scale: PNG value per metre; else camera.yaml's, else 5000.
            strict: raise on the first unreadable image instead of skipping its frame
                with a SkippedFrameWarning (see `FrameSequence`).
            distortion: OpenCV coefficients [k1, k2, p1, p2(, k3)] of the images; else,
                without `camera`, the camera file's `distortion` (freiburg1 and 2 ship
                TUM's). Frames come out undistorted into the pinhole image of the same K
                (`mmdslam_ros.undistortion`), depth by nearest pixel.
        """
        self.path = Path(path)
        if not self.path.is_dir():
            raise DatasetError(self.path, 'TUM sequence folder does not exist')
        self.name = self.path.resolve().name
        rgb_t, rgb_v = _sorted_by_stamp(self.path / 'rgb.txt',
                                        *read_tum_list(self.path / 'rgb.txt', 1, 'colour list'))
        dep_t, dep_v = _sorted_by_stamp(self.path / 'depth.txt',
                                        *read_tum_list(self.path / 'depth.txt', 1, 'depth list'))
        pairs = associate(rgb_t, dep_t, max_dt)
        if not pairs:
            raise DatasetError(self.path / 'depth.txt', f'no depth stamp within {max_dt} s of '
                               'any colour stamp in rgb.txt')
        self.unmatched_color = len(rgb_t) - len(pairs)
        self.stamps = np.array([rgb_t[i] for i, _ in pairs])
        self._color_files = [self.path / rgb_v[i][1][0] for i, _ in pairs]
        self._depth_files = [self.path / dep_v[j][1][0] for _, j in pairs]
        gt_file = self.path / 'groundtruth.txt'
        if gt_file.is_file():
            gt_t, gt_T = read_tum_trajectory(gt_file)
            self.gt_poses = interpolate_poses(gt_t, gt_T, self.stamps, max_dt)
        else:
            self.gt_poses = None
        yaml_scale = None
        if camera is None:
            cam_file = self.path / 'camera.yaml'
            if not cam_file.is_file():
                cam_file = freiburg_camera_file(self.path)
            camera, yaml_scale = read_camera_yaml(cam_file)
            if distortion is None:
                distortion = read_camera_distortion(cam_file)
        self.camera = camera
        self.distortion = None if distortion is None else check_coefficients(distortion)
        self._undistort = (None if self.distortion is None
                           else Undistorter(camera, self.distortion))
        self.depth_scale = float(depth_scale or yaml_scale or TUM_DEPTH_SCALE)
        self._skip_unreadable(strict)

    def _images(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        color, depth = super()._images(i)
        if self._undistort is not None:
            color, depth = self._undistort.images(color, depth)
        return color, depth

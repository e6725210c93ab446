"""ScanNet reader for the exported layout (DESIGN §5).

color/N.jpg (1296 x 968, resized to the depth size with INTER_AREA), depth/N.png
(640 x 480, value / 1000 = metres), pose/N.txt (4x4 T_wc; ScanNet marks lost tracking
with -inf, which becomes an unknown pose), intrinsic/intrinsic_depth.txt. Frames are
stamped i / fps.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np

from mmdslam_ros.camera import Camera
from mmdslam_ros.datasets.errors import DatasetError
from mmdslam_ros.datasets.images import (
    check_camera,
    check_frame_sizes,
    read_color,
    read_depth_png,
)
from mmdslam_ros.datasets.replica import fill_gaps, numbered_map
from mmdslam_ros.datasets.sequence import FrameSequence

SCANNET_DEPTH_SCALE = 1000.0


def _read_matrix(path: Path) -> np.ndarray:
    """Read one 4x4 matrix written as 4 lines of 4 numbers."""
    if not path.is_file():
        raise DatasetError(path, 'missing matrix file')
    try:
        values = np.array(path.read_text(encoding='utf-8').split(), dtype=np.float64)
    except (ValueError, UnicodeDecodeError) as exc:
        raise DatasetError(path, f'not a 4x4 matrix of numbers: {exc}') from None
    if values.size != 16:
        raise DatasetError(path, f'expected 16 numbers (a 4x4 matrix), got {values.size}')
    return values.reshape(4, 4)


def _depth_size(paths: list[Path], strict: bool) -> tuple[int, int]:
    """Return (width, height) of the first depth image (the first readable one if not strict)."""
    for path in paths if not strict else paths[:1]:
        try:
            depth = read_depth_png(path, 1.0)
        except DatasetError:
            if strict:
                raise
            continue
        return depth.shape[1], depth.shape[0]
    raise DatasetError(paths[0].parent, 'no readable depth image to take the camera size from')


class ScanNetSequence(FrameSequence):
    """An exported ScanNet scene folder, read lazily in the sequence protocol."""

    def __init__(self, path: str | Path, fps: float = 30.0,
                 depth_scale: float = SCANNET_DEPTH_SCALE, strict: bool = False):
        """Index color/, depth/, pose/ and read the depth intrinsics.

        Args:
            path: scene folder with color/, depth/, pose/ and intrinsic/.
            fps: frame rate used to invent stamps (i / fps).
            depth_scale: PNG value per metre.
            strict: raise on the first unreadable image instead of skipping its frame
                with a SkippedFrameWarning (see `FrameSequence`).
        """
        self.path = Path(path)
        if not (self.path / 'color').is_dir():
            raise DatasetError(self.path / 'color', 'missing ScanNet color/ folder')
        self.name = self.path.resolve().name
        colors = numbered_map(self.path / 'color', r'(\d+)\.(?:jpg|png)')
        depths = numbered_map(self.path / 'depth', r'(\d+)\.png')
        poses = numbered_map(self.path / 'pose', r'(\d+)\.txt')
        self._color_files, self._depth_files = list(colors.values()), list(depths.values())
        pose_files = list(poses.values())
        counts = (len(self._color_files), len(self._depth_files), len(pose_files))
        if len(set(counts)) != 1 and not strict and pose_files:
            # An image went missing: pair by the pose numbers, skip that frame below.
            suffix = self._color_files[0].suffix if self._color_files else '.jpg'
            filled = (fill_gaps(colors, poses, self.path / 'color', '{}' + suffix),
                      fill_gaps(depths, poses, self.path / 'depth', '{}.png'))
            if None not in filled:
                self._color_files, self._depth_files = filled
                counts = (len(pose_files),) * 3
        if len(set(counts)) != 1 or counts[0] == 0:
            raise DatasetError(self.path, f'mismatched ScanNet counts: {counts[0]} color/*.jpg, '
                               f'{counts[1]} depth/*.png, {counts[2]} pose/*.txt')
        for c, d in zip(self._color_files, self._depth_files):
            if c.stem != d.stem:
                raise DatasetError(d, f'depth frame {d.stem} paired with colour {c.name}: '
                                   'the frame numbers of color/ and depth/ differ')
        self.gt_poses = np.stack([_read_matrix(p) for p in pose_files])
        bad = ~np.all(np.isfinite(self.gt_poses.reshape(len(pose_files), -1)), axis=1)
        self.gt_poses[bad] = np.nan
        self.invalid_poses = int(bad.sum())
        if self.invalid_poses:
            warnings.warn(f'{self.path / "pose"}: {self.invalid_poses} of {len(pose_files)} '
                          'poses are invalid (-inf/nan); those frames have no ground truth',
                          stacklevel=2)
        k_file = self.path / 'intrinsic' / 'intrinsic_depth.txt'
        K = _read_matrix(k_file)[:3, :3]
        width, height = _depth_size(self._depth_files, strict)
        self.camera = Camera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height)
        check_camera(self.camera, k_file, fields={'fx': 'K[0][0] (fx)', 'fy': 'K[1][1] (fy)',
                                                  'cx': 'K[0][2] (cx)', 'cy': 'K[1][2] (cy)'})
        self.depth_scale = float(depth_scale)
        self.stamps = np.arange(counts[0], dtype=np.float64) / float(fps)
        self._skip_unreadable(strict)

    def _frame_files(self, i: int) -> list:
        # Colour is resized to the depth size, so only the depth size must match.
        return [(self._color_files[i], 'colour image', None, False),
                (self._depth_files[i], 'depth image', (self.camera.width, self.camera.height),
                 True)]

    def _images(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        color = read_color(self._color_files[i])
        depth = read_depth_png(self._depth_files[i], self.depth_scale)
        size = (self.camera.width, self.camera.height)
        if color.shape[:2] != size[::-1]:
            color = cv2.resize(color, size, interpolation=cv2.INTER_AREA)
        check_frame_sizes(self.camera, color, depth, self._color_files[i], self._depth_files[i])
        return color, depth

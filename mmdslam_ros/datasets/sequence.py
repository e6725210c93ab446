"""The sequence protocol every recorded-data reader shares (DESIGN §1, §5).

A sequence has `name`, `camera`, `stamps` [N] seconds and `gt_poses` [N, 4, 4] (NaN rows
for unknown poses) or None; `len(seq)`, `seq[i]` (negative indices too) and iteration
yield RGBDFrame. Readers only say how to load frame i's images.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from mmdslam_ros.datasets.images import check_frame_sizes, read_color, read_depth_png
from mmdslam_ros.frame import RGBDFrame


class FrameSequence:
    """Indexing, bounds, ground-truth lookup and iteration over a reader's frames.

    Subclasses set `name`, `camera`, `stamps`, `gt_poses` and implement `_images`; file
    readers that list `_color_files`, `_depth_files` and `depth_scale` get `_images` free.
    """

    name: str
    stamps: np.ndarray
    gt_poses: np.ndarray | None
    _color_files: list[Path]
    _depth_files: list[Path]
    depth_scale: float

    def _images(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Load frame `i` (0 <= i < len) as (colour [H,W,3] uint8 RGB, depth [H,W] metres)."""
        color = read_color(self._color_files[i])
        depth = read_depth_png(self._depth_files[i], self.depth_scale)
        check_frame_sizes(self.camera, color, depth, self._color_files[i], self._depth_files[i])
        return color, depth

    def gt_pose(self, i: int) -> np.ndarray | None:
        """Return a copy of frame `i`'s ground-truth T_wc [4, 4], or None if unknown."""
        if self.gt_poses is None or not np.all(np.isfinite(self.gt_poses[i])):
            return None
        return self.gt_poses[i].copy()

    def __len__(self) -> int:
        return len(self.stamps)

    def __getitem__(self, i: int) -> RGBDFrame:
        if not -len(self) <= i < len(self):
            raise IndexError(f'{self.name}: frame {i} out of range (0..{len(self) - 1})')
        i %= len(self)
        color, depth = self._images(i)
        return RGBDFrame(float(self.stamps[i]), color, depth, self.camera, self.gt_pose(i), i)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]


def sequence_name(seq) -> str:
    """Return a sequence's name for messages and results.

    Readers have `.name`; SyntheticSequence has none, so its `config.scene` names it.
    """
    name = getattr(seq, 'name', None) or getattr(getattr(seq, 'config', None), 'scene', None)
    return str(name) if name else type(seq).__name__

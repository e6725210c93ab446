"""The sequence protocol every recorded-data reader shares (DESIGN §1, §5).

A sequence has `name`, `camera`, `stamps` [N] seconds and `gt_poses` [N, 4, 4] (NaN rows
for unknown poses) or None; `len(seq)`, `seq[i]` (negative indices too) and iteration
yield RGBDFrame. Readers only say how to load frame i's images.

Corrupt frames (DESIGN §5: bad input gets a clear message, a long run keeps going). A
reader opened with `strict=False` (the default) checks every listed image file when it
opens (missing, empty, truncated, wrong size or bit depth: header and tail only) and
leaves those frames out, so `len(seq)`, `seq[i]` and `frame.index` count the readable
frames only. Damage found later, when a frame is decoded, cannot change `len(seq)` any
more: `seq[i]` then raises `FrameSkipped` (a DatasetError) and iteration steps over the
frame. Each skip warns with a `SkippedFrameWarning` naming file, frame and reason, and is
recorded in `seq.skipped`. With `strict=True` nothing is checked ahead and the first bad
file raises DatasetError.
"""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mmdslam_ros.datasets.errors import DatasetError
from mmdslam_ros.datasets.images import (
    check_frame_sizes,
    image_file_problem,
    read_color,
    read_depth_png,
)
from mmdslam_ros.frame import RGBDFrame


class SkippedFrameWarning(UserWarning):
    """A frame of a dataset was left out because one of its files is unreadable."""


class SkippedFrame(NamedTuple):
    """One frame left out: its number in the dataset's own listing, the file and why."""

    frame: int          # 0-based position in the reader's listing (before any skip)
    path: str           # the file at fault (or the bag)
    reason: str


class FrameSkipped(DatasetError):
    """`seq[i]` of a non-strict sequence: frame i turned out unreadable and is skipped."""


class FrameSequence:
    """Indexing, bounds, ground-truth lookup, corrupt-frame skipping and iteration.

    Subclasses set `name`, `camera`, `stamps`, `gt_poses` and implement `_images`; file
    readers that list `_color_files`, `_depth_files` and `depth_scale` get `_images` free
    and call `_skip_unreadable()` at the end of `__init__`.
    """

    name: str
    stamps: np.ndarray
    gt_poses: np.ndarray | None
    _color_files: list[Path]
    _depth_files: list[Path]
    depth_scale: float
    strict: bool = True
    # Filled by `_skip_unreadable` and `__getitem__`; a class-level default would be shared.
    skipped: list[SkippedFrame]
    _source_index: np.ndarray | None = None
    _listed: int | None = None

    def _images(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Load frame `i` (0 <= i < len) as (colour [H,W,3] uint8 RGB, depth [H,W] metres)."""
        color = read_color(self._color_files[i])
        depth = read_depth_png(self._depth_files[i], self.depth_scale)
        check_frame_sizes(self.camera, color, depth, self._color_files[i], self._depth_files[i])
        return color, depth

    def _frame_files(self, i: int) -> list[tuple[Path, str, tuple[int, int] | None, bool]]:
        """Return frame i's files as (path, kind, expected (width, height) or None, is_depth)."""
        size = (self.camera.width, self.camera.height)
        return [(self._color_files[i], 'colour image', size, False),
                (self._depth_files[i], 'depth image', size, True)]

    def _init_skipping(self, strict: bool) -> None:
        self.strict = bool(strict)
        self.skipped = []
        self._listed = len(self.stamps)
        self._source_index = np.arange(self._listed)

    def _skip_unreadable(self, strict: bool) -> None:
        """Leave out the frames whose files fail the header check (non-strict only).

        Raises:
            DatasetError: every listed frame is unreadable.
        """
        self._init_skipping(strict)
        if self.strict:
            return
        keep = []
        for i in range(len(self.stamps)):
            for path, kind, size, is_depth in self._frame_files(i):
                problem = image_file_problem(path, kind, size, is_depth)
                if problem is not None:
                    self._record_skip(i, path, problem)
                    break
            else:
                keep.append(i)
        if not keep:
            first = self.skipped[0]
            raise DatasetError(getattr(self, 'path', self.name),
                               f'none of the {self._listed} listed frames is readable (frame '
                               f'{first.frame}: {first.path}: {first.reason})')
        if len(keep) == len(self.stamps):
            return
        self.stamps = self.stamps[keep]
        if self.gt_poses is not None:
            self.gt_poses = self.gt_poses[keep]
        self._color_files = [self._color_files[i] for i in keep]
        self._depth_files = [self._depth_files[i] for i in keep]
        self._source_index = self._source_index[keep]

    def _record_skip(self, listing_index: int, path, reason: str) -> None:
        entry = SkippedFrame(int(listing_index), str(path), reason)
        self.skipped.append(entry)
        warnings.warn(f'{path}: skipping frame {entry.frame} of {self._listed}: {reason}',
                      SkippedFrameWarning, stacklevel=4)

    def gt_pose(self, i: int) -> np.ndarray | None:
        """Return a copy of frame `i`'s ground-truth T_wc [4, 4], or None if unknown."""
        if self.gt_poses is None or not np.all(np.isfinite(self.gt_poses[i])):
            return None
        return self.gt_poses[i].copy()

    def source_index(self, i: int) -> int:
        """Return frame i's position in the dataset's own listing (before skipped frames)."""
        return int(self._source_index[i]) if self._source_index is not None else int(i)

    def __len__(self) -> int:
        return len(self.stamps)

    def __getitem__(self, i: int) -> RGBDFrame:
        if not -len(self) <= i < len(self):
            raise IndexError(f'{self.name}: frame {i} out of range (0..{len(self) - 1})')
        i %= len(self)
        try:
            color, depth = self._images(i)
        except FrameSkipped:
            raise
        except DatasetError as exc:
            if getattr(self, 'strict', True):
                raise
            if not any(s.frame == self.source_index(i) for s in self.skipped):
                self._record_skip(self.source_index(i), exc.path, exc.problem)
            raise FrameSkipped(exc.path, f'frame {i} skipped: {exc.problem}') from None
        return RGBDFrame(float(self.stamps[i]), color, depth, self.camera, self.gt_pose(i), i)

    def __iter__(self):
        for _, frame in readable_frames(self):
            yield frame


def readable_frames(seq, indices=None):
    """Yield (i, seq[i]) for each i of `indices` (default all), stepping over skipped frames.

    The one place a frame found unreadable only when decoded is left out (issue 25): the
    reader has warned and recorded it in `seq.skipped` (FrameSkipped); a strict reader's
    DatasetError goes through. Every path (iteration, bag writing, the plain pipeline)
    reads frames through here.
    """
    for i in (range(len(seq)) if indices is None else indices):
        try:
            frame = seq[i]
        except FrameSkipped:
            continue
        yield i, frame


def skipped_list(seq) -> list[dict]:
    """Return the frames `seq` left out as [{frame, file, reason}] (results.json)."""
    return [{'frame': s.frame, 'file': s.path, 'reason': s.reason}
            for s in getattr(seq, 'skipped', None) or []]


def sequence_name(seq) -> str:
    """Return a sequence's name for messages and results.

    Readers have `.name`; SyntheticSequence has none, so its `config.scene` names it.
    """
    name = getattr(seq, 'name', None) or getattr(getattr(seq, 'config', None), 'scene', None)
    return str(name) if name else type(seq).__name__

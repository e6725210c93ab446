"""Replica reader in the NICE-SLAM layout (DESIGN §5).

results/frameNNNNNN.jpg, results/depthNNNNNN.png (value / 6553.5 = metres) and traj.txt
with one row-major 4x4 T_wc per line; 1200 x 680, fx = fy = 600, cx = 599.5, cy = 339.5.
Replica has no stamps: frame i is stamped i / fps.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from mmdslam_ros.camera import Camera
from mmdslam_ros.datasets.errors import DatasetError
from mmdslam_ros.datasets.sequence import FrameSequence

REPLICA_CAMERA = Camera(600.0, 600.0, 599.5, 339.5, 1200, 680)
REPLICA_DEPTH_SCALE = 6553.5


def numbered_map(folder: Path, pattern: str) -> dict[int, Path]:
    """Map the frame number of each file matching `pattern` to its path, in numeric order."""
    regex = re.compile(pattern)
    found = []
    for path in folder.iterdir() if folder.is_dir() else ():
        match = regex.fullmatch(path.name)
        if match:
            found.append((int(match.group(1)), path))
    return dict(sorted(found))


def fill_gaps(numbered: dict[int, Path], numbers, folder: Path,
              missing_name: str) -> list[Path] | None:
    """Return the files of the frames `numbers`, a missing one as the path it should have.

    Returns None when a file's number is not among `numbers` (the listing cannot be
    trusted, so pairing by number would be a guess).
    """
    numbers = list(numbers)
    if not set(numbered) <= set(numbers):
        return None
    return [numbered.get(k, folder / missing_name.format(k)) for k in numbers]


def read_matrix_rows(path: Path) -> np.ndarray:
    """Read a text file of one row-major 4x4 matrix per line.

    Returns:
        [N, 4, 4] float64.

    Raises:
        DatasetError: missing file, or a line without 16 numbers (line number named).
    """
    if not path.is_file():
        raise DatasetError(path, 'missing trajectory file')
    poses = []
    try:
        lines = path.read_text(encoding='utf-8').splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(path, f'cannot read trajectory as UTF-8 text: {exc}') from None
    for number, line in enumerate(lines, start=1):
        if not line.strip() or line.lstrip().startswith('#'):
            continue
        parts = line.split()
        try:
            values = np.array([float(v) for v in parts])
        except ValueError:
            raise DatasetError(path, f'non-numeric value in {line[:60]!r}', line=number) from None
        if values.size != 16:
            raise DatasetError(path, f'expected 16 numbers (a 4x4 pose), got {values.size}',
                               line=number)
        poses.append(values.reshape(4, 4))
    return np.array(poses).reshape(-1, 4, 4)


class ReplicaSequence(FrameSequence):
    """A NICE-SLAM Replica scene folder, read lazily in the sequence protocol."""

    def __init__(self, path: str | Path, fps: float = 30.0, camera: Camera | None = None,
                 depth_scale: float = REPLICA_DEPTH_SCALE, strict: bool = False):
        """Index results/ and read traj.txt.

        Args:
            path: scene folder (holds results/ and traj.txt).
            fps: frame rate used to invent stamps (i / fps).
            camera: intrinsics, if the render differs from the standard one.
            depth_scale: PNG value per metre.
            strict: raise on the first unreadable image instead of skipping its frame
                with a SkippedFrameWarning (see `FrameSequence`).
        """
        self.path = Path(path)
        results = self.path / 'results'
        if not results.is_dir():
            raise DatasetError(results, 'missing Replica results/ folder')
        self.name = self.path.resolve().name
        colors = numbered_map(results, r'frame(\d+)\.(?:jpg|png)')
        depths = numbered_map(results, r'depth(\d+)\.png')
        self._color_files, self._depth_files = list(colors.values()), list(depths.values())
        traj = self.path / 'traj.txt'
        self.gt_poses = read_matrix_rows(traj)
        counts = (len(self._color_files), len(self._depth_files), len(self.gt_poses))
        if len(set(counts)) != 1 and not strict and counts[2] > 0:
            # A frame whose image went missing: pair by number, skip that frame below.
            suffix = self._color_files[0].suffix if self._color_files else '.jpg'
            numbers = range(counts[2])
            filled = (fill_gaps(colors, numbers, results, 'frame{:06d}' + suffix),
                      fill_gaps(depths, numbers, results, 'depth{:06d}.png'))
            if None not in filled:
                self._color_files, self._depth_files = filled
                counts = (counts[2],) * 3
        if len(set(counts)) != 1 or counts[0] == 0:
            raise DatasetError(self.path, f'mismatched Replica counts: {counts[0]} colour '
                               f'frame*.jpg, {counts[1]} depth*.png in results/, {counts[2]} '
                               f'poses in {traj.name}')
        self.camera = camera or REPLICA_CAMERA
        self.depth_scale = float(depth_scale)
        self.stamps = np.arange(counts[0], dtype=np.float64) / float(fps)
        self._skip_unreadable(strict)

"""Open any supported RGB-D source by its path (DESIGN §1: every source yields RGBDFrame)."""
from __future__ import annotations

from pathlib import Path

from mmdslam_ros.datasets.errors import DatasetError

KINDS = ('tum', 'replica', 'scannet', 'bag')


def detect_kind(path: str | Path) -> str:
    """Tell which reader fits `path`: 'tum', 'replica', 'scannet' or 'bag'.

    Raises:
        DatasetError: the path matches no known layout.
    """
    path = Path(path)
    if path.is_file():
        if path.suffix in ('.mcap', '.db3'):
            return 'bag'
        raise DatasetError(path, 'not a dataset: a file that is not a .mcap or .db3 bag')
    if not path.is_dir():
        raise DatasetError(path, 'does not exist')
    if (path / 'metadata.yaml').is_file():
        return 'bag'
    if (path / 'rgb.txt').is_file():
        return 'tum'
    if (path / 'results').is_dir() and (path / 'traj.txt').is_file():
        return 'replica'
    if (path / 'color').is_dir() and (path / 'pose').is_dir():
        return 'scannet'
    if len(list(path.glob('*.mcap')) + list(path.glob('*.db3'))) == 1:
        return 'bag'
    raise DatasetError(path, 'unknown dataset layout: expected TUM (rgb.txt), Replica '
                       '(results/ + traj.txt), ScanNet (color/ + pose/) or a rosbag2 bag '
                       '(metadata.yaml, .mcap, .db3)')


def open_source(path: str | Path, kind: str | None = None, strict: bool = False, **options):
    """Open a dataset folder or bag as a sequence (len, [i] -> RGBDFrame, .camera, ...).

    Args:
        path: dataset folder, rosbag2 folder or bare .mcap / .db3 file.
        kind: one of KINDS; detected from the layout when None.
        strict: raise DatasetError on the first unreadable frame; by default such a frame
            is skipped with a SkippedFrameWarning and recorded in `seq.skipped` (see
            datasets/sequence.py).
        **options: passed to the reader (e.g. camera=, max_dt=, topics=).
    """
    kind = kind or detect_kind(path)
    options['strict'] = strict
    if kind == 'tum':
        from mmdslam_ros.datasets.tum import TUMSequence
        return TUMSequence(path, **options)
    if kind == 'replica':
        from mmdslam_ros.datasets.replica import ReplicaSequence
        return ReplicaSequence(path, **options)
    if kind == 'scannet':
        from mmdslam_ros.datasets.scannet import ScanNetSequence
        return ScanNetSequence(path, **options)
    if kind == 'bag':
        from mmdslam_ros.datasets.bag import BagSequence
        return BagSequence(path, **options)
    raise DatasetError(path, f'unknown source kind {kind!r}; use one of {", ".join(KINDS)}')

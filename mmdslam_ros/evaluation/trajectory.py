"""TUM trajectory files and stamp association (DESIGN §1 pose convention, §6 ATE protocol).

A TUM trajectory line is `stamp tx ty tz qx qy qz qw`: the camera-to-world pose `T_wc`
at `stamp` seconds. Association pairs two stamp lists one-to-one by nearest stamp, as the
TUM benchmark's `associate.py` does.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from mmdslam_ros.geometry import pose_from_tum, pose_to_tum


def read_tum_trajectory(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory file.

    Lines starting with '#' and blank lines are skipped; fields may be separated by
    spaces, tabs or commas. Out-of-order stamps are sorted with a warning.

    Args:
        path: file to read.

    Returns:
        (stamps [N] float64 seconds, poses [N, 4, 4] float64 T_wc), sorted by stamp.

    Raises:
        ValueError: the file is not UTF-8 text, or a line does not hold 8 finite numbers
            with a non-zero quaternion; the message names the file and line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8')
    except UnicodeDecodeError as exc:
        raise ValueError(f'{path}: not a UTF-8 text trajectory file ({exc.reason} at byte '
                         f'{exc.start})') from None
    stamps, poses = [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith('#'):
            continue
        fields = line.replace(',', ' ').split()
        if len(fields) != 8:
            raise ValueError(f'{path}:{lineno}: expected 8 fields '
                             f'"stamp tx ty tz qx qy qz qw", got {len(fields)}: {line!r}')
        try:
            values = np.array([float(f) for f in fields])
        except ValueError:
            raise ValueError(f'{path}:{lineno}: non-numeric field in {line!r}') from None
        if not np.all(np.isfinite(values)):
            raise ValueError(f'{path}:{lineno}: NaN or infinite value in {line!r}')
        if np.linalg.norm(values[4:8]) < 1e-12:
            raise ValueError(f'{path}:{lineno}: zero quaternion in {line!r}')
        stamps.append(values[0])
        poses.append(pose_from_tum(values[1:]))
    stamps = np.asarray(stamps, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    if len(stamps) > 1 and np.any(np.diff(stamps) < 0):
        warnings.warn(f'{path}: stamps are not in increasing order; sorting them',
                      stacklevel=2)
        order = np.argsort(stamps, kind='stable')
        stamps, poses = stamps[order], poses[order]
    return stamps, poses


def write_tum_trajectory(path, stamps: np.ndarray, poses: np.ndarray) -> None:
    """Write poses as a TUM trajectory file (parent folders are created).

    Args:
        path: file to write.
        stamps: [N] seconds, written with microsecond precision as TUM does.
        poses: [N, 4, 4] T_wc; values are written with 12 significant digits.

    Raises:
        ValueError: mismatched lengths, wrong shapes or non-finite values.
    """
    stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f'write_tum_trajectory: poses must be [N, 4, 4], got {poses.shape}')
    if len(stamps) != len(poses):
        raise ValueError(f'write_tum_trajectory: {len(stamps)} stamps but {len(poses)} poses')
    if not (np.all(np.isfinite(stamps)) and np.all(np.isfinite(poses))):
        bad = np.flatnonzero(~np.isfinite(stamps) | ~np.isfinite(poses).all(axis=(1, 2)))
        raise ValueError(f'write_tum_trajectory: non-finite stamp or pose at index {bad[0]}')
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [TUM_HEADER] + [tum_line(stamp, T) for stamp, T in zip(stamps, poses)]
    path.write_text('\n'.join(lines) + '\n', encoding='utf-8')


TUM_HEADER = '# timestamp tx ty tz qx qy qz qw'


def tum_line(stamp: float, T: np.ndarray) -> str:
    """Return one TUM trajectory line (no newline) of a stamp and a T_wc [4, 4]."""
    return f'{stamp:.6f} ' + ' '.join(f'{v:.12g}' for v in pose_to_tum(T))


def associate(stamps_a: np.ndarray, stamps_b: np.ndarray,
              max_dt: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Pair two stamp lists one-to-one, closest pairs first (TUM `associate.py`).

    Every candidate pair with |a - b| <= max_dt is ranked by its time difference and taken
    greedily, so each stamp is used at most once.

    Args:
        stamps_a: [N] seconds, any order.
        stamps_b: [M] seconds, any order.
        max_dt: largest accepted time difference (seconds).

    Returns:
        (idx_a [K], idx_b [K]) int64 indices into the inputs, ordered by idx_a.
    """
    a = np.asarray(stamps_a, dtype=np.float64).reshape(-1)
    b = np.asarray(stamps_b, dtype=np.float64).reshape(-1)
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError('associate: stamps contain NaN or infinite values')
    if not max_dt >= 0:
        raise ValueError(f'associate: max_dt must be >= 0, got {max_dt}')
    empty = np.zeros(0, dtype=np.int64)
    if len(a) == 0 or len(b) == 0:
        return empty, empty.copy()
    order_b = np.argsort(b, kind='stable')
    b_sorted = b[order_b]
    lo = np.searchsorted(b_sorted, a - max_dt, side='left')
    hi = np.searchsorted(b_sorted, a + max_dt, side='right')
    counts = hi - lo
    cand_a = np.repeat(np.arange(len(a)), counts)
    cand_b = np.concatenate([np.arange(s, e) for s, e in zip(lo, hi)] or [empty])
    cand_b = order_b[cand_b.astype(np.int64)]
    dt = np.abs(a[cand_a] - b[cand_b])
    keep = dt <= max_dt  # the search bounds can admit a float-rounding neighbour
    cand_a, cand_b, dt = cand_a[keep], cand_b[keep], dt[keep]
    used_a = np.zeros(len(a), dtype=bool)
    used_b = np.zeros(len(b), dtype=bool)
    pairs = []
    for k in np.lexsort((cand_b, cand_a, dt)):
        ia, ib = cand_a[k], cand_b[k]
        if not used_a[ia] and not used_b[ib]:
            used_a[ia] = used_b[ib] = True
            pairs.append((ia, ib))
    if not pairs:
        return empty, empty.copy()
    pairs.sort()
    idx = np.asarray(pairs, dtype=np.int64)
    return idx[:, 0], idx[:, 1]


def as_trajectories(who: str, gt_stamps, gt_poses, est_stamps, est_poses,
                    whole_pose: bool = True) -> tuple:
    """Return both trajectories as float64 arrays, checked for shape and finiteness.

    Args:
        who: the caller's name, first word of every error message.
        whole_pose: require the rotation to be finite too (else positions only).

    Raises:
        ValueError: stamps and poses do not match in length or shape, or are not finite.
    """
    out = []
    for name, stamps, poses in (('ground truth', gt_stamps, gt_poses),
                                ('estimate', est_stamps, est_poses)):
        stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) != len(stamps):
            raise ValueError(f'{who}: {name} needs [N] stamps and [N, 4, 4] poses, got '
                             f'{stamps.shape} and {poses.shape}')
        if not np.all(np.isfinite(poses if whole_pose else poses[:, :3, 3])):
            raise ValueError(f'{who}: {name} has non-finite '
                             f'{"poses" if whole_pose else "positions"}')
        out += [stamps, poses]
    return tuple(out)

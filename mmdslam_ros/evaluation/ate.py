"""Absolute trajectory error (DESIGN §6; paper §IV, Table I "ATE RMSE").

The reported number is the true root-mean-square of the translational error over all
frames associated by stamp, after a rigid SE(3) Umeyama alignment of the estimate onto
the ground truth without scale. It equals `evo_ape tum gt.txt est.txt -a` (with the same
`--t_max_diff`), and is not the mean error that some SLAM codebases print as "RMSE".
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mmdslam_ros.evaluation.trajectory import as_trajectories, associate, read_tum_trajectory
from mmdslam_ros.geometry import umeyama_alignment

MIN_MATCHED = 3  # a rigid alignment needs three non-collinear positions


@dataclass
class ATEResult:
    """Translational ATE statistics (metres) and the alignment that produced them."""

    rmse: float  # sqrt(mean(e^2)) over all matched frames
    mean: float
    median: float
    std: float  # population standard deviation, as evo
    max: float
    n_matched: int  # frames associated between estimate and ground truth
    n_estimated: int  # poses in the estimate
    n_gt: int  # poses in the ground truth
    R: np.ndarray  # [3, 3] rotation applied to the estimate
    t: np.ndarray  # [3] translation applied to the estimate
    aligned_positions: np.ndarray  # [K, 3] estimate after alignment
    gt_positions: np.ndarray  # [K, 3] associated ground truth
    errors: np.ndarray = field(default=None)  # [K] per-frame translational errors
    stamps: np.ndarray = field(default=None)  # [K] estimate stamps of the matched frames

    def summary(self) -> dict:
        """Return the scalar statistics as a plain dict (for JSON reports)."""
        return {'ate_rmse_m': self.rmse, 'ate_mean_m': self.mean,
                'ate_median_m': self.median, 'ate_std_m': self.std, 'ate_max_m': self.max,
                'n_matched': self.n_matched, 'n_estimated': self.n_estimated,
                'n_gt': self.n_gt}


def ate_rmse(gt_stamps: np.ndarray, gt_poses: np.ndarray, est_stamps: np.ndarray,
             est_poses: np.ndarray, max_dt: float = 0.02, align: bool = True) -> ATEResult:
    """Compute the ATE of an estimated trajectory against ground truth.

    Args:
        gt_stamps: [N] seconds.
        gt_poses: [N, 4, 4] ground-truth T_wc.
        est_stamps: [M] seconds.
        est_poses: [M, 4, 4] estimated T_wc.
        max_dt: largest stamp difference accepted when associating (seconds).
        align: rigidly align the estimate onto the ground truth first (no scale).

    Returns:
        The ATEResult over every associated frame.

    Raises:
        ValueError: mismatched inputs, non-finite poses, or fewer than 3 associated frames.
    """
    gt_stamps, gt_poses, est_stamps, est_poses = as_trajectories(
        'ate_rmse', gt_stamps, gt_poses, est_stamps, est_poses, whole_pose=False)
    idx_gt, idx_est = associate(gt_stamps, est_stamps, max_dt)
    if len(idx_gt) < MIN_MATCHED:
        raise ValueError(_association_failure(gt_stamps, est_stamps, len(idx_gt), max_dt))
    gt_xyz = gt_poses[idx_gt, :3, 3]
    est_xyz = est_poses[idx_est, :3, 3]
    if align:
        R, t, _ = umeyama_alignment(est_xyz, gt_xyz, with_scale=False)
    else:
        R, t = np.eye(3), np.zeros(3)
    aligned = est_xyz @ R.T + t
    errors = np.linalg.norm(aligned - gt_xyz, axis=1)
    return ATEResult(
        rmse=float(np.sqrt(np.mean(errors ** 2))), mean=float(np.mean(errors)),
        median=float(np.median(errors)), std=float(np.std(errors)),
        max=float(np.max(errors)), n_matched=int(len(errors)),
        n_estimated=int(len(est_stamps)), n_gt=int(len(gt_stamps)), R=R, t=t,
        aligned_positions=aligned, gt_positions=gt_xyz, errors=errors,
        stamps=est_stamps[idx_est])


def read_trajectories(gt_path, est_path) -> tuple[tuple, tuple]:
    """Read ((gt stamps, poses), (est stamps, poses)) from two TUM trajectory files.

    Raises:
        ValueError: a file holds no poses (OSError: it cannot be read).
    """
    gt, est = read_tum_trajectory(gt_path), read_tum_trajectory(est_path)
    for name, path, (stamps, _) in (('ground truth', gt_path, gt), ('estimate', est_path, est)):
        if len(stamps) == 0:
            raise ValueError(f'{path}: {name} trajectory holds no poses')
    return gt, est


def ate_from_files(gt_path, est_path, max_dt: float = 0.02, align: bool = True) -> ATEResult:
    """Compute the ATE between two TUM trajectory files (see `ate_rmse`)."""
    gt, est = read_trajectories(gt_path, est_path)
    return ate_rmse(*gt, *est, max_dt=max_dt, align=align)


def _association_failure(gt_stamps, est_stamps, n_matched: int, max_dt: float) -> str:
    msg = (f'ATE needs at least {MIN_MATCHED} frames associated within {max_dt} s, got '
           f'{n_matched} ({len(est_stamps)} estimated, {len(gt_stamps)} ground-truth poses)')
    if len(gt_stamps) and len(est_stamps):
        msg += (f'; estimate stamps span {est_stamps.min():.6f}..{est_stamps.max():.6f}, '
                f'ground truth {gt_stamps.min():.6f}..{gt_stamps.max():.6f} '
                '(different time bases?)')
    return msg


def piecewise_ate(gt_stamps: np.ndarray, gt_poses: np.ndarray, est_stamps: np.ndarray,
                  est_poses: np.ndarray, split_stamps, max_dt: float = 0.02,
                  align: bool = True) -> tuple[list[tuple[float, float, ATEResult]], float]:
    """ATE of each piece of the ground truth between `split_stamps`, each aligned alone.

    For ground truth that was itself estimated and jumps somewhere (a KinectFusion
    relocalisation, say; `mmdslam bench depth-consistency` finds such steps): one rigid
    alignment over the jump charges the estimate for it, a piece on either side does not.
    Not the protocol's ATE (`ate_rmse`), which stays the number to report.

    Args:
        split_stamps: stamps (s) where a new piece starts; each must leave at least
            MIN_MATCHED ground-truth poses on both sides.

    Returns:
        ([(first stamp, last stamp, ATEResult) per piece], pooled RMSE over all pieces' frames).

    Raises:
        ValueError: a split outside the ground truth or a piece too short to align.
    """
    gt_stamps = np.asarray(gt_stamps, dtype=np.float64)
    est_stamps = np.asarray(est_stamps, dtype=np.float64)
    edges = [-np.inf, *sorted(float(s) for s in split_stamps), np.inf]
    pieces = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        g = (gt_stamps >= lo) & (gt_stamps < hi)
        # Estimates a little outside the piece may still be the nearest to its ends.
        e = (est_stamps >= lo - max_dt) & (est_stamps < hi + max_dt)
        if g.sum() < MIN_MATCHED:
            raise ValueError(f'the ground-truth piece from {lo:.6f} s to {hi:.6f} s holds '
                             f'{int(g.sum())} poses; a split must leave at least '
                             f'{MIN_MATCHED} on each side')
        result = ate_rmse(gt_stamps[g], np.asarray(gt_poses)[g], est_stamps[e],
                          np.asarray(est_poses)[e], max_dt=max_dt, align=align)
        pieces.append((float(gt_stamps[g].min()), float(gt_stamps[g].max()), result))
    squares = np.concatenate([r.errors ** 2 for _, _, r in pieces])
    return pieces, float(np.sqrt(squares.mean()))

"""Relative pose error over a fixed time interval (drift per second; TUM RGB-D protocol).

The paper reports absolute error only (§IV, Table I); relative error is how drift is
compared between trackers: for every estimated frame i and the frame j about `delta_s`
seconds later, the error of the relative motion is E = (G_i^-1 G_j)^-1 (P_i^-1 P_j), with
G the ground truth and P the estimate (both T_wc). Its translation norm and rotation
angle are the RPE of that pair; no alignment is needed, since a rigid change of the
estimate's world frame cancels in P_i^-1 P_j. On a uniformly sampled trajectory this is
`evo_rpe --delta N --delta_unit f --all_pairs` with N frames per `delta_s`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmdslam_ros.evaluation.trajectory import as_trajectories, associate
from mmdslam_ros.geometry import rotation_angle_deg


@dataclass
class RPEResult:
    """Relative pose error statistics over pairs `delta_s` apart."""

    trans_rmse: float       # metres: sqrt(mean(|t(E)|^2)) over all pairs
    trans_mean: float
    trans_median: float
    trans_max: float
    rot_rmse_deg: float     # degrees: sqrt(mean(angle(E)^2))
    rot_mean_deg: float
    rot_median_deg: float
    rot_max_deg: float
    n_pairs: int            # (i, j) pairs compared
    delta_s: float          # interval between the two frames of a pair (s)
    trans_errors: np.ndarray  # [K] per-pair translational errors (m)
    rot_errors_deg: np.ndarray  # [K] per-pair rotation angles (deg)

    def summary(self) -> dict:
        """Return the scalar statistics as a plain dict (for JSON reports)."""
        return {'rpe_trans_rmse_m': self.trans_rmse, 'rpe_trans_mean_m': self.trans_mean,
                'rpe_trans_median_m': self.trans_median, 'rpe_trans_max_m': self.trans_max,
                'rpe_rot_rmse_deg': self.rot_rmse_deg, 'rpe_rot_mean_deg': self.rot_mean_deg,
                'rpe_rot_median_deg': self.rot_median_deg,
                'rpe_rot_max_deg': self.rot_max_deg, 'n_pairs': self.n_pairs,
                'delta_s': self.delta_s}


def rpe(gt_stamps: np.ndarray, gt_poses: np.ndarray, est_stamps: np.ndarray,
        est_poses: np.ndarray, delta_s: float = 1.0, max_dt: float = 0.02,
        delta_tol: float | None = None) -> RPEResult:
    """Compute the relative pose error of an estimate over pairs `delta_s` seconds apart.

    Frames are first associated with the ground truth by stamp (as for the ATE). Every
    associated frame i is paired with the associated frame j whose stamp is nearest to
    t_i + delta_s; pairs whose interval is off by more than `delta_tol` (the frame a
    second later was lost, or the sequence ended) are left out.

    Args:
        gt_stamps: [N] seconds; gt_poses: [N, 4, 4] ground-truth T_wc.
        est_stamps: [M] seconds; est_poses: [M, 4, 4] estimated T_wc.
        delta_s: interval of a pair (seconds).
        max_dt: largest stamp difference accepted when associating (seconds).
        delta_tol: largest deviation of a pair's interval from `delta_s` (seconds);
            None uses `max_dt` or half the median frame interval, whichever is larger
            (at 30 Hz the partner must be the frame at t_i + delta_s; at 7.5 Hz, where
            no frame lies exactly a second later, the nearest one is taken).

    Returns:
        The RPEResult over every pair.

    Raises:
        ValueError: bad shapes, non-finite poses, a non-positive interval, or no pair
            (the trajectory is shorter than `delta_s`); the message says which.
    """
    if not (np.isfinite(delta_s) and delta_s > 0):
        raise ValueError(f'rpe: delta_s must be positive and finite, got {delta_s}')
    if delta_tol is not None and not 0 <= delta_tol < delta_s:
        raise ValueError(f'rpe: delta_tol must be in [0, delta_s), got {delta_tol}')
    gt_stamps, gt_poses, est_stamps, est_poses = as_trajectories(
        'rpe', gt_stamps, gt_poses, est_stamps, est_poses)
    idx_gt, idx_est = associate(gt_stamps, est_stamps, max_dt)
    order = np.argsort(est_stamps[idx_est], kind='stable')
    idx_gt, idx_est = idx_gt[order], idx_est[order]
    t = est_stamps[idx_est]
    if delta_tol is None:
        delta_tol = min(max(max_dt, 0.5 * _median_interval(t)), 0.5 * delta_s)
    G, P = gt_poses[idx_gt], est_poses[idx_est]
    i, j = _pairs(t, delta_s, delta_tol)
    if len(i) == 0:
        span = f'{t[-1] - t[0]:.3f} s' if len(t) else 'no frames'
        raise ValueError(f'rpe: no pair of associated frames {delta_s} s apart '
                         f'({len(t)} associated of {len(est_stamps)} estimated, {span})')
    G_rel = _inverse(G[i]) @ G[j]
    P_rel = _inverse(P[i]) @ P[j]
    E = _inverse(G_rel) @ P_rel
    te = np.linalg.norm(E[:, :3, 3], axis=1)
    re = rotation_angle_deg(E[:, :3, :3])
    return RPEResult(
        trans_rmse=float(np.sqrt(np.mean(te ** 2))), trans_mean=float(np.mean(te)),
        trans_median=float(np.median(te)), trans_max=float(np.max(te)),
        rot_rmse_deg=float(np.sqrt(np.mean(re ** 2))), rot_mean_deg=float(np.mean(re)),
        rot_median_deg=float(np.median(re)), rot_max_deg=float(np.max(re)),
        n_pairs=int(len(i)), delta_s=float(delta_s), trans_errors=te, rot_errors_deg=re)


def _median_interval(t: np.ndarray) -> float:
    """Return the median positive step of sorted stamps t (0 for fewer than two)."""
    steps = np.diff(t)
    steps = steps[steps > 0]
    return float(np.median(steps)) if len(steps) else 0.0


def _pairs(t: np.ndarray, delta_s: float, delta_tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Return index pairs (i, j) into sorted stamps t [K] with t_j - t_i ~ delta_s."""
    if len(t) < 2:
        empty = np.zeros(0, np.int64)
        return empty, empty.copy()
    target = t + delta_s
    hi = np.clip(np.searchsorted(t, target), 1, len(t) - 1)
    lo = hi - 1
    j = np.where(np.abs(t[lo] - target) <= np.abs(t[hi] - target), lo, hi)
    i = np.arange(len(t))
    ok = (j > i) & (np.abs(t[j] - target) <= delta_tol)
    return i[ok], j[ok]


def _inverse(T: np.ndarray) -> np.ndarray:
    """Return the inverses of rigid transforms T [N, 4, 4]."""
    R = T[:, :3, :3]
    out = np.zeros_like(T)
    out[:, :3, :3] = np.transpose(R, (0, 2, 1))
    out[:, :3, 3] = -np.einsum('nji,nj->ni', R, T[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out

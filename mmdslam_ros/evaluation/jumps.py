"""Per-frame jumps of a trajectory: |estimated motion − true motion| between frames (issue 22 §3).

A tracker can have a small ATE and still jump: one frame placed centimetres off while
the camera moved millimetres, pulled back a frame later. RPE over a second and ATE
average such a frame away; a user sees it (a map smeared, a robot's pose twitching).
For each pair of consecutive tracked frames i, j (by stamp, both associated with the
ground truth as for the ATE) the jump is the translation of (G_i⁻¹ G_j)⁻¹ (P_i⁻¹ P_j):
its norm is ‖t(P_i⁻¹ P_j) − t(G_i⁻¹ G_j)‖, the difference of the two motions in the
first frame's camera, independent of any alignment. The bench prints the largest.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmdslam_ros.evaluation.trajectory import as_trajectories, associate

TARGET_M = 0.03        # issue 22: no frame moves more than 3 cm beyond the true motion


@dataclass
class JumpResult:
    """The per-pair jumps (metres) and where the largest one is."""

    jumps: np.ndarray          # [K - 1] over consecutive associated frames
    stamps: np.ndarray         # [K - 1] stamp of the second frame of each pair
    true_motion: np.ndarray    # [K - 1] ‖t(G_i⁻¹ G_j)‖ of each pair

    @property
    def max(self) -> float:
        return float(self.jumps.max()) if len(self.jumps) else 0.0

    @property
    def at(self) -> float:
        """Stamp of the frame that ends the largest jump (nan without pairs)."""
        return float(self.stamps[np.argmax(self.jumps)]) if len(self.jumps) else float('nan')

    @property
    def true_at(self) -> float:
        """The true motion (metres) of the pair with the largest jump (nan without pairs):
        it tells a tracker's jump from the ground truth's own (7-Scenes' KinectFusion poses
        step 3.6 cm in one frame at 4.07 s)."""
        return float(self.true_motion[np.argmax(self.jumps)]) if len(self.jumps) else float('nan')

    def over(self, limit: float = TARGET_M) -> int:
        """Return how many frames jump by more than `limit` metres."""
        return int(np.sum(self.jumps > limit))


def frame_jumps(gt_stamps: np.ndarray, gt_poses: np.ndarray, est_stamps: np.ndarray,
                est_poses: np.ndarray, max_dt: float = 0.02) -> JumpResult:
    """Return the jumps between consecutive associated frames of an estimate.

    Args:
        gt_stamps: [N] seconds; gt_poses: [N, 4, 4] ground-truth T_wc.
        est_stamps: [M] seconds; est_poses: [M, 4, 4] estimated T_wc.
        max_dt: largest stamp difference accepted when associating (seconds).

    Raises:
        ValueError: bad shapes or non-finite poses (the message says which).
    """
    gt_stamps, gt_poses, est_stamps, est_poses = as_trajectories(
        'frame_jumps', gt_stamps, gt_poses, est_stamps, est_poses)
    idx_gt, idx_est = associate(gt_stamps, est_stamps, max_dt)
    order = np.argsort(est_stamps[idx_est], kind='stable')
    G, P = gt_poses[idx_gt[order]], est_poses[idx_est[order]]
    t = est_stamps[idx_est[order]]
    if len(t) < 2:
        empty = np.zeros(0)
        return JumpResult(empty, empty.copy(), empty.copy())
    g, p = _motion(G), _motion(P)
    return JumpResult(np.linalg.norm(p - g, axis=1), t[1:], np.linalg.norm(g, axis=1))


def _motion(T: np.ndarray) -> np.ndarray:
    """Return t(T_i⁻¹ T_i+1) [K - 1, 3]: each step's translation in the earlier camera."""
    return np.einsum('nji,nj->ni', T[:-1, :3, :3], T[1:, :3, 3] - T[:-1, :3, 3])

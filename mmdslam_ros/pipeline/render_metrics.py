"""Render metrics of a run: PSNR and SSIM at ground-truth poses (DESIGN §6).

PSNR (pixels with valid ground-truth depth only) and plain SSIM of renders at the
ground-truth poses of every 5th non-keyframe frame, at the sequence's full resolution.
The map lives in the tracker's frame, so each ground-truth pose is first moved into it
by the rigid transform that best maps estimated onto ground-truth poses (`map_to_world`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

EVAL_EVERY = 5      # evaluation renders every 5th non-keyframe frame (DESIGN §6)


def eval_frame_indices(stamps, kf_stamps, every: int = EVAL_EVERY) -> list[int]:
    """Return the indices of every `every`-th frame, keyframes (stamps within 1 ms) out."""
    kf = np.sort(np.asarray(list(kf_stamps), dtype=np.float64))
    out = []
    for i in range(0, len(stamps), every):
        if len(kf):
            j = np.searchsorted(kf, stamps[i])
            near = [abs(kf[k] - stamps[i]) for k in (j - 1, j) if 0 <= k < len(kf)]
            if near and min(near) < 1e-3:
                continue
        out.append(i)
    return out


def map_to_world(gt_poses: np.ndarray, est_poses: np.ndarray) -> np.ndarray:
    """Return the rigid A [4, 4] that best maps estimated poses onto ground truth.

    Uses whole poses (A = T_gt T_est^-1 averaged: chordal rotation mean, then the mean
    translation), not positions only: on a short, nearly straight trajectory the
    position-only Umeyama rotation of the ATE is ill-conditioned, and a render at a
    slightly wrong rotation would be scored as a bad map.

    Args:
        gt_poses: [K, 4, 4] ground-truth T_wc of associated frames.
        est_poses: [K, 4, 4] estimated T_wc of the same frames.
    """
    rel = gt_poses @ np.linalg.inv(est_poses)
    U, _, Vt = np.linalg.svd(rel[:, :3, :3].sum(axis=0))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    t = np.mean(gt_poses[:, :3, 3] - est_poses[:, :3, 3] @ R.T, axis=0)
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = R, t
    return A


def render_metrics(out: Path, sequence, n_frames, kf_stamps, mapper, ate_pairs,
                    gt_index) -> dict:
    from mmdslam_ros.evaluation.image_metrics import psnr, ssim
    from mmdslam_ros.evaluation.report import image_strip

    A_inv = np.linalg.inv(map_to_world(ate_pairs[0], ate_pairs[1]))
    stamps = np.asarray(sequence.stamps, dtype=np.float64)[:n_frames]
    has_gt = set(gt_index.tolist())
    picks = [i for i in eval_frame_indices(stamps, kf_stamps) if i in has_gt]
    psnrs, ssims, pairs, labels = [], [], [], []
    for i in picks:
        frame = sequence[i]
        T_map = A_inv @ frame.gt_pose      # ground truth moved into the map's frame
        color, _, _ = mapper.render(frame.camera, T_map)
        color = np.asarray(color)
        mask = frame.depth > 0
        p = psnr(color, frame.color, mask=mask if mask.any() else None)
        s = ssim(color, frame.color)
        psnrs.append(p)
        ssims.append(s)
        if len(pairs) < 4 or i == picks[-1]:
            pairs.append((color, frame.color))
            labels.append(f'frame {i}: PSNR {p:.1f} dB')
    res = {'eval_frames': len(picks), 'eval_every': EVAL_EVERY,
           'eval_resolution': 'full (sequence camera)',
           'psnr_masked_by': 'valid ground-truth depth'}
    if psnrs:
        res.update({'psnr_db': float(np.mean(psnrs)), 'ssim': float(np.mean(ssims)),
                    'psnr_per_frame': [float(p) for p in psnrs]})
        if len(pairs) > 5:
            pairs, labels = pairs[:4] + pairs[-1:], labels[:4] + labels[-1:]
        image_strip(pairs, out / 'renders.png', labels)
    return res

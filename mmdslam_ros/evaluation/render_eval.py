"""Held-out render evaluation of a map at tracked and at aligned ground-truth poses (DESIGN §6).

The paper scores the map on frames it was not trained on, by PSNR and SSIM (Table I/II).
Which pose such a frame is rendered at matters once the poses come from the tracker:

- the *tracked* pose, as MonoGS evaluates: what a user of the SLAM system sees, tracking
  error included;
- the *aligned ground-truth* pose: ground truth moved into the map's frame by the rigid
  transform that best maps the tracked trajectory onto it, so a good map is not scored as
  bad for a tracking error it cannot fix (nor a drifted one as good).

Held-out views are every 5th frame with the keyframes left out, at the full input
resolution; PSNR counts the pixels with valid ground-truth depth, SSIM the whole image.
A map with an exposure model renders each view through the exposure it predicts at the
view's stamp (interpolated between the keyframes' estimates: a sensor's auto-exposure
changes the image, not the scene); the scores without it are kept beside them
(`*_no_exposure`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EVAL_EVERY = 5      # evaluation renders every 5th non-keyframe frame (DESIGN §6)


@dataclass
class EvalView:
    """A held-out frame and the two poses (map frame) it is rendered at."""

    index: int                 # frame index in the sequence
    color: np.ndarray          # [H, W, 3] uint8 ground-truth image
    depth: np.ndarray          # [H, W] float32 metres, 0 invalid (PSNR mask)
    camera: object             # the sequence camera (full input resolution)
    T_tracked: np.ndarray      # [4, 4] T_wc the tracker estimated (map frame)
    T_gt: np.ndarray           # [4, 4] ground-truth T_wc moved into the map frame
    stamp: float | None = None  # the frame's stamp (the map's exposure prediction)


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


def match_stamps(stamps: np.ndarray, tracked_stamps: np.ndarray, tol: float = 1e-3
                 ) -> np.ndarray:
    """Return, per frame stamp, the index of the tracked stamp within `tol` s, or -1."""
    tracked_stamps = np.asarray(tracked_stamps, dtype=np.float64)
    out = np.full(len(stamps), -1, dtype=np.int64)
    if len(tracked_stamps) == 0:
        return out
    order = np.argsort(tracked_stamps)
    srt = tracked_stamps[order]
    for i, s in enumerate(np.asarray(stamps, dtype=np.float64)):
        j = int(np.searchsorted(srt, s))
        best = min((k for k in (j - 1, j) if 0 <= k < len(srt)),
                   key=lambda k: abs(srt[k] - s))
        if abs(srt[best] - s) < tol:
            out[i] = order[best]
    return out


def held_out_views(frames, tracked_stamps, tracked_poses, kf_stamps,
                   every: int = EVAL_EVERY) -> tuple[list[EvalView], np.ndarray]:
    """Build the held-out views of a tracked sequence.

    Args:
        frames: the sequence's frames (RGBDFrame with .stamp, .gt_pose, .camera), in order.
        tracked_stamps: [N] stamps of the tracked frames.
        tracked_poses: [N, 4, 4] their T_wc in the map frame.
        kf_stamps: stamps of the keyframes (left out of the evaluation).
        every: evaluation stride.

    Returns:
        (views, A [4, 4] map -> ground-truth world). Frames without a tracked pose or a
        ground-truth pose are left out.

    Raises:
        ValueError: when fewer than 3 tracked frames have ground truth (no alignment).
    """
    stamps = np.array([f.stamp for f in frames], dtype=np.float64)
    k = match_stamps(stamps, tracked_stamps)
    tracked_poses = np.asarray(tracked_poses, dtype=np.float64).reshape(-1, 4, 4)
    has = [i for i, f in enumerate(frames) if k[i] >= 0 and f.gt_pose is not None
           and np.all(np.isfinite(f.gt_pose))]
    if len(has) < 3:
        raise ValueError(f'only {len(has)} tracked frames have a ground-truth pose; the '
                         'render evaluation needs 3 to align the map to ground truth')
    A = map_to_world(np.array([frames[i].gt_pose for i in has]),
                     tracked_poses[k[has]])
    A_inv = np.linalg.inv(A)
    ok = set(has)
    views = [EvalView(i, frames[i].color, frames[i].depth, frames[i].camera,
                      tracked_poses[k[i]], A_inv @ frames[i].gt_pose, float(stamps[i]))
             for i in eval_frame_indices(stamps, kf_stamps, every) if i in ok]
    return views, A


def score_views(mapper, views: list[EvalView], keep: int = 0) -> dict:
    """Render every view at its tracked and its aligned ground-truth pose; score both.

    Args:
        mapper: anything with `render_exposures(camera, T_wc, stamps) -> ([color uint8 per
            stamp], depth, alpha)`, each colour through the map's exposure at its stamp
            (None: without), as `Mapper.render_exposures`.
        views: the held-out views.
        keep: return the renders of this many views (at the ground-truth pose) for strips.

    Returns:
        psnr_track / ssim_track (tracked pose), psnr_gt / ssim_gt (aligned ground-truth
        pose), their per-frame lists, the same at the tracked pose without the exposure
        (psnr_track_no_exposure, ssim_track_no_exposure), eval_frames, `renders`:
        [(render, image, label)], and `track_colors`: each view's render at its tracked
        pose (with exposure), for callers that score it further without rendering again.
    """
    from mmdslam_ros.evaluation.image_metrics import psnr, ssim
    per = {'psnr_track': [], 'ssim_track': [], 'psnr_gt': [], 'ssim_gt': [],
           'psnr_track_no_exposure': [], 'ssim_track_no_exposure': []}
    renders, track_colors = [], []
    for j, v in enumerate(views):
        mask = v.depth > 0
        # One rasterisation per pose; the exposure is applied to it afterwards.
        track, track_raw = mapper.render_exposures(v.camera, v.T_tracked, [v.stamp, None])[0]
        gt = mapper.render_exposures(v.camera, v.T_gt, [v.stamp])[0][0]
        track_colors.append(track)
        for tag, color in (('track', track), ('gt', gt), ('track_no_exposure', track_raw)):
            p = psnr(color, v.color, mask=mask if mask.any() else None)
            per[f'psnr_{tag}'].append(float(p))
            per[f'ssim_{tag}'].append(float(ssim(color, v.color)))
            if tag == 'gt' and j < keep:
                renders.append((color, v.color, f'frame {v.index}: {p:.2f} dB'))
    out = {key: float(np.mean(vals)) if vals else None for key, vals in per.items()}
    out.update({f'{key}_per_frame': vals for key, vals in per.items()})
    out['eval_frames'] = [v.index for v in views]
    out['renders'] = renders
    out['track_colors'] = track_colors
    return out

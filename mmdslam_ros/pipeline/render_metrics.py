"""Render metrics of a run: PSNR and SSIM at aligned ground-truth and at tracked poses.

PSNR (pixels with valid ground-truth depth only) and plain SSIM of renders of every 5th
non-keyframe frame, at the sequence's full resolution (DESIGN §6), at two poses: the
ground-truth pose moved into the map's (the tracker's) frame by the rigid transform that
best maps estimated onto ground-truth poses (`map_to_world`): psnr_db / ssim; and the
tracked pose, as MonoGS evaluates, tracking error included: psnr_track_db / ssim_track.
Each render goes through the exposure the map predicts at the frame's stamp
(`Mapper.exposure_at`: the keyframes' estimates interpolated in time); the tracked-pose
scores without it are psnr_track_db_no_exposure / ssim_track_no_exposure.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from mmdslam_ros.evaluation.render_eval import (  # noqa: F401 - re-exported here
    EVAL_EVERY,
    eval_frame_indices,
    map_to_world,
    match_stamps,
    render_colors,
)


def render_metrics(out: Path, sequence, n_frames, kf_stamps, mapper, ate_pairs,
                   gt_index, tracked=None) -> dict:
    """Score renders of the held-out frames; write DIR/renders.png (at ground-truth poses).

    Args:
        ate_pairs: (ground-truth poses, estimated poses) of associated frames.
        gt_index: frame indices that have a ground-truth pose.
        tracked: (stamps [N], T_wc [N, 4, 4]) of the tracked frames, for the renders at
            the tracked pose; None to score at ground-truth poses only.
    """
    from mmdslam_ros.evaluation.image_metrics import psnr, ssim
    from mmdslam_ros.evaluation.report import image_strip

    A_inv = np.linalg.inv(map_to_world(ate_pairs[0], ate_pairs[1]))
    stamps = np.asarray(sequence.stamps, dtype=np.float64)[:n_frames]
    has_gt = set(gt_index.tolist())
    picks = [i for i in eval_frame_indices(stamps, kf_stamps) if i in has_gt]
    k_tr = match_stamps(stamps, tracked[0]) if tracked is not None else None
    psnrs, ssims, pairs, labels = [], [], [], []
    psnrs_tr, ssims_tr, psnrs_raw, ssims_raw = [], [], [], []
    for i in picks:
        frame = sequence[i]
        T_map = A_inv @ frame.gt_pose      # ground truth moved into the map's frame
        color = render_colors(mapper, frame.camera, T_map, [float(stamps[i])])[0]
        mask = frame.depth > 0
        p = psnr(color, frame.color, mask=mask if mask.any() else None)
        s = ssim(color, frame.color)
        psnrs.append(p)
        ssims.append(s)
        if k_tr is not None and k_tr[i] >= 0:
            T_tr = np.asarray(tracked[1])[k_tr[i]]
            c_tr, c_raw = render_colors(mapper, frame.camera, T_tr, [float(stamps[i]), None])
            psnrs_tr.append(psnr(c_tr, frame.color, mask=mask if mask.any() else None))
            ssims_tr.append(ssim(c_tr, frame.color))
            psnrs_raw.append(psnr(c_raw, frame.color, mask=mask if mask.any() else None))
            ssims_raw.append(ssim(c_raw, frame.color))
        if len(pairs) < 4 or i == picks[-1]:
            pairs.append((color, frame.color))
            labels.append(f'frame {i}: PSNR {p:.1f} dB')
    res = {'eval_frames': len(picks), 'eval_every': EVAL_EVERY,
           'eval_resolution': 'full (sequence camera)',
           'psnr_masked_by': 'valid ground-truth depth'}
    if psnrs:
        res.update({'psnr_db': float(np.mean(psnrs)), 'ssim': float(np.mean(ssims)),
                    'psnr_per_frame': [float(p) for p in psnrs]})
    if psnrs_tr:
        res.update({'psnr_track_db': float(np.mean(psnrs_tr)),
                    'ssim_track': float(np.mean(ssims_tr)), 'eval_frames_track': len(psnrs_tr),
                    'psnr_track_per_frame': [float(p) for p in psnrs_tr],
                    'psnr_track_db_no_exposure': float(np.mean(psnrs_raw)),
                    'ssim_track_no_exposure': float(np.mean(ssims_raw))})
        if len(pairs) > 5:
            pairs, labels = pairs[:4] + pairs[-1:], labels[:4] + labels[-1:]
        image_strip(pairs, out / 'renders.png', labels)
    return res

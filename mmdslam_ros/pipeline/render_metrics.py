"""Render metrics of a run: PSNR and SSIM at aligned ground-truth and at tracked poses.

The held-out frames of `mmdslam run` (every 5th non-keyframe frame with a ground-truth
and a tracked pose, full resolution, DESIGN §6) scored by `render_eval.score_views`, as
`mmdslam bench mapping` scores them: at the ground-truth pose moved into the map's (the
tracker's) frame by the rigid transform that best maps estimated onto ground-truth poses
(`map_to_world`): psnr_db / ssim; and at the tracked pose, as MonoGS evaluates, tracking
error included: psnr_track_db / ssim_track. Each render goes through the exposure the map
predicts at the frame's stamp (`Mapper.exposure_at`); the tracked-pose scores without it
are psnr_track_db_no_exposure / ssim_track_no_exposure.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from mmdslam_ros.evaluation.render_eval import (
    EVAL_EVERY,
    EvalView,
    eval_frame_indices,
    map_to_world,
    match_stamps,
    score_views,
)

STRIP_VIEWS = 5     # render | image pairs in renders.png (the first held-out views)


def render_metrics(out: Path, sequence, n_frames, kf_stamps, mapper, ate_pairs,
                   gt_index, tracked) -> dict:
    """Score renders of the held-out frames; write DIR/renders.png (at ground-truth poses).

    Args:
        ate_pairs: (ground-truth poses, estimated poses) of associated frames.
        gt_index: frame indices that have a ground-truth pose.
        tracked: (stamps [N], T_wc [N, 4, 4]) of the tracked frames.
    """
    from mmdslam_ros.evaluation.report import image_strip

    A_inv = np.linalg.inv(map_to_world(ate_pairs[0], ate_pairs[1]))
    stamps = np.asarray(sequence.stamps, dtype=np.float64)[:n_frames]
    k_tr = match_stamps(stamps, tracked[0])
    has_gt = set(gt_index.tolist())
    views = []
    for i in eval_frame_indices(stamps, kf_stamps):
        if i in has_gt and k_tr[i] >= 0:
            frame = sequence[i]
            views.append(EvalView(i, frame.color, frame.depth, frame.camera,
                                  np.asarray(tracked[1])[k_tr[i]], A_inv @ frame.gt_pose,
                                  float(stamps[i])))
    res = {'eval_frames': len(views), 'eval_frame_indices': [v.index for v in views],
           'eval_every': EVAL_EVERY,
           'eval_resolution': 'full (sequence camera)',
           'psnr_masked_by': 'valid ground-truth depth'}
    if not views:
        return res
    s = score_views(mapper, views, keep=STRIP_VIEWS)
    res.update({'psnr_db': s['psnr_gt'], 'ssim': s['ssim_gt'],
                'psnr_per_frame': s['psnr_gt_per_frame'],
                'psnr_track_db': s['psnr_track'], 'ssim_track': s['ssim_track'],
                'eval_frames_track': len(views),
                'psnr_track_per_frame': s['psnr_track_per_frame'],
                'psnr_track_db_no_exposure': s['psnr_track_no_exposure'],
                'ssim_track_no_exposure': s['ssim_track_no_exposure']})
    image_strip([r[:2] for r in s['renders']], out / 'renders.png',
                labels=[r[2] for r in s['renders']])
    return res


def add_map_floor(out: Path, res: dict, sequence, o3d) -> dict:
    """Score the map floor (`evaluation.tsdf_floor`) on the run's held-out frames; put it in
    `res` as 'map_floor' (with the run's lead over it) and rewrite DIR/results.json.

    A run with no scored views (no ground truth, no map) gets the reason instead, and so
    does a floor that fails: the run's own outputs are written already and stay as they are.
    """
    from mmdslam_ros.evaluation import tsdf_floor
    from mmdslam_ros.evaluation.report import write_results_json
    held = res.get('eval_frame_indices') or []
    if not held:
        res['map_floor'] = {'error': 'the run scored no held-out views (no ground truth or '
                                     'no map), so there is nothing to compare'}
        write_results_json(Path(out) / 'results.json', res)
        return res
    try:
        floor = tsdf_floor.map_floor(o3d, sequence, int(res.get('frames') or 0), held)
    except Exception as exc:  # noqa: BLE001 - an evaluation extra must not end the run badly
        res['map_floor'] = {'error': f'the TSDF floor failed: {exc!r}'}
    else:
        for key, ours in (('psnr_track_minus_floor_db', res.get('psnr_track_db')),
                          ('psnr_gt_minus_floor_db', res.get('psnr_db'))):
            if ours is not None and floor['tsdf_psnr_db'] is not None:
                floor[key] = float(ours) - floor['tsdf_psnr_db']
        res['map_floor'] = floor
    write_results_json(Path(out) / 'results.json', res)
    return res

"""Evaluate a run and write its outputs (DESIGN §6).

- ATE RMSE over every tracked frame, SE(3)-aligned without scale;
- render metrics (`render_metrics`) when there is a map and an ATE;
- tracker FPS (frames / tracking time), mapper its/s (iterations / training time) and
  system FPS (frames / wall time of the whole run); the ROS path adds system_fps_live
  (frames / tracking_wall_s, first frame published -> last tracked, mapping beside it)
  and mapping_tail_s (last frame tracked -> mapper budget reached).

Outputs in DIR: trajectory.txt (TUM, every tracked frame), map.ply, results.json,
trajectory.png and renders.png (render | ground truth pairs).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from mmdslam_ros.pipeline.render_metrics import render_metrics


def write_outputs(out_dir, sequence, n_frames: int, stamps, poses, kf_stamps, mapper,
                  info: dict, map_ply: Path | None = None,
                  mapper_stats: dict | None = None) -> dict:
    """Evaluate a run and write trajectory.txt, map.ply, results.json and the PNGs.

    Args:
        map_ply: the map's PLY when another process wrote it (`mapper` was loaded from
            it); None to save `mapper` to DIR/map.ply here.
        mapper_stats: the mapper's statistics when `mapper` is such a loaded copy.
    """
    from mmdslam_ros.datasets.sequence import sequence_name
    from mmdslam_ros.evaluation.report import plot_trajectory, write_results_json
    from mmdslam_ros.evaluation.trajectory import write_tum_trajectory

    t_eval = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stamps = np.asarray(stamps, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    write_tum_trajectory(out / 'trajectory.txt', stamps, poses)
    results = {'mode': info.get('mode'), 'sequence': sequence_name(sequence),
               'frames': n_frames,
               'frames_tracked': int(len(stamps)), 'keyframes': int(len(kf_stamps)),
               'wall_s': info['wall_s'],
               'system_fps': n_frames / info['wall_s'] if info['wall_s'] > 0 else 0.0,
               'tracker_fps': (len(stamps) / info['track_s']
                               if info.get('track_s') else None),
               'mapper_its_per_s': (info['iterations'] / info['train_s']
                                    if info.get('train_s') else None),
               'mapper_iterations': info.get('iterations', 0)}
    results.update({k: v for k, v in info.items()
                    if k not in results and k not in ('track_s', 'train_s', 'iterations')})
    gt_stamps, gt_poses, gt_index = _ground_truth(sequence, n_frames)
    ate = None
    if len(gt_stamps) >= 3 and len(stamps) >= 3:
        from mmdslam_ros.evaluation.ate import ate_rmse
        try:
            ate = ate_rmse(gt_stamps, gt_poses, stamps, poses)
            results['ate'] = ate.summary()
            results['ate_rmse_m'] = ate.rmse
            plot_trajectory(ate.gt_positions, ate.aligned_positions, out / 'trajectory.png',
                            title='trajectory (top view)', ate_m=ate.rmse)
        except ValueError as exc:
            results['ate_error'] = str(exc)
    else:
        results['ate_error'] = 'no ground truth' if len(gt_stamps) < 3 else 'too few poses'
    if mapper is not None:
        if map_ply is None:
            if hasattr(mapper, 'apply_pending'):
                mapper.apply_pending()      # pose corrections queued after the last iteration
            map_ply = mapper.save_ply(out / 'map.ply')
        results['map_ply'] = str(map_ply)
        try:
            core = mapper_stats if mapper_stats is not None else mapper.stats()
            results['mapper'] = {k: v for k, v in core.items()
                                 if isinstance(v, (int, float, str, bool))}
        except Exception as exc:  # noqa: BLE001 - statistics are informative only
            results['mapper'] = {'error': repr(exc)}
        if ate is not None:
            results.update(render_metrics(out, sequence, n_frames, kf_stamps, mapper,
                                           _pairs(gt_stamps, gt_poses, stamps, poses),
                                           gt_index, tracked=(stamps, poses)))
    if 'timings_s' in results:
        results['timings_s']['evaluation'] = time.perf_counter() - t_eval
    write_results_json(out / 'results.json', results)
    return results


def _pairs(gt_stamps, gt_poses, stamps, poses):
    from mmdslam_ros.evaluation.trajectory import associate
    i_gt, i_est = associate(gt_stamps, stamps, 0.02)
    return gt_poses[i_gt], poses[i_est]


def _ground_truth(sequence, n_frames):
    gt = getattr(sequence, 'gt_poses', None)
    st = getattr(sequence, 'stamps', None)
    if gt is None or st is None:
        return np.zeros(0), np.zeros((0, 4, 4)), np.zeros(0, int)
    gt = np.asarray(gt, dtype=np.float64)[:n_frames]
    st = np.asarray(st, dtype=np.float64)[:n_frames]
    if gt.ndim != 3 or len(gt) != len(st):
        return np.zeros(0), np.zeros((0, 4, 4)), np.zeros(0, int)
    ok = np.all(np.isfinite(gt.reshape(len(gt), -1)), axis=1)
    return st[ok], gt[ok], np.flatnonzero(ok)


def summary_text(res: dict, out_dir) -> str:
    """Return a short human-readable summary of a results dict."""
    def fmt(v, f):
        return format(v, f) if isinstance(v, (int, float)) else 'n/a'
    lines = [f'results in {out_dir}:',
             f'  frames {res.get("frames")} (tracked {res.get("frames_tracked")}), '
             f'keyframes {res.get("keyframes")}',
             f'  ATE RMSE {fmt(res.get("ate_rmse_m"), ".4f")} m' +
             (f'  ({res["ate_error"]})' if 'ate_error' in res else ''),
             f'  PSNR {fmt(res.get("psnr_db"), ".2f")} dB, SSIM {fmt(res.get("ssim"), ".3f")}'
             f' over {res.get("eval_frames", 0)} renders at aligned ground-truth poses; '
             f'PSNR {fmt(res.get("psnr_track_db"), ".2f")} dB, SSIM '
             f'{fmt(res.get("ssim_track"), ".3f")} at the tracked poses',
             f'  tracker {fmt(res.get("tracker_fps"), ".1f")} FPS, mapper '
             f'{fmt(res.get("mapper_its_per_s"), ".1f")} its/s, system '
             f'{fmt(res.get("system_fps"), ".2f")} FPS, wall {fmt(res.get("wall_s"), ".1f")} s']
    core = res.get('mapper') or {}
    if 'n_gaussians' in core:       # bounded memory (issue 10): map size and peak RSS
        lines.append(f'  map {core["n_gaussians"]} Gaussians (cap {core.get("max_gaussians")}),'
                     f' peak RSS of the mapper\'s process {fmt(core.get("peak_rss_mb"), ".0f")}'
                     ' MiB')
    if res.get('timings_s'):
        lines.append('  time (s): ' + ', '.join(f'{k.replace("_", " ")} {v:.1f}'
                                                for k, v in res['timings_s'].items()))
    if 'tracking_wall_s' in res:
        lines += [f'  live (mapper process training beside tracking): '
                  f'{fmt(res.get("system_fps_live"), ".2f")} FPS over '
                  f'{fmt(res.get("tracking_wall_s"), ".1f")} s (first frame published -> last'
                  f' tracked); mapping tail {fmt(res.get("mapping_tail_s"), ".1f")} s '
                  + _tail_goal(res.get('mapper_budget_iterations')),
                  '  system FPS above = frames / (replay start -> map saved); tracker FPS = '
                  'frames / tracking compute; mapper its/s = iterations / training compute']
    return '\n'.join(lines)


def _tail_goal(budget_iterations) -> str:
    """What the mapping tail waited for: an iteration count, or the wall-clock budget."""
    if budget_iterations:
        return f'to {budget_iterations} iterations'
    return 'to the keyframes\' wall-clock budget (keyframe_budget_s)'

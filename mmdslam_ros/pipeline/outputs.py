"""Evaluate a run and write its outputs (DESIGN §6).

- ATE RMSE over every tracked frame, SE(3)-aligned without scale;
- render metrics (`render_metrics`) when there is a map and an ATE;
- tracker FPS (frames / tracking time), mapper its/s (iterations / training time) and
  system FPS (frames / wall time of the whole run); the ROS path adds system_fps_live
  (frames / tracking_wall_s, first frame published -> last tracked, mapping beside it)
  and mapping_tail_s (last frame tracked -> mapper budget reached).

Outputs in DIR: trajectory.txt (TUM, every tracked frame), map.ply, results.json,
trajectory.png and renders.png (render | ground truth pairs).

A run never loses its work (DESIGN §1, issue 25): `prepare_output_dir` refuses a folder
it cannot write before any work, `TrajectoryLog` writes trajectory.txt as frames are
tracked, and `save_stopped_run` writes what exists when a run fails or is interrupted
(trajectory, map, results.json with "status" and "reason") and returns the `RunStopped`
that `mmdslam run` turns into one line and one of the EXIT_CODES.
"""
from __future__ import annotations

import os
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
    from mmdslam_ros.evaluation.report import write_results_json

    t_eval = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stamps, poses = _write_trajectory(out, stamps, poses)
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
    results.setdefault('status', 'ok')
    gt_stamps, gt_poses, gt_index = _ground_truth(sequence, n_frames)
    ate = _ate(results, out, gt_stamps, gt_poses, stamps, poses)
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


def _write_trajectory(out: Path, stamps, poses) -> tuple[np.ndarray, np.ndarray]:
    """Replace out/trajectory.txt (atomically) by `stamps`, `poses`; return them as arrays."""
    from mmdslam_ros.evaluation.trajectory import write_tum_trajectory
    stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    tmp = out / 'trajectory.txt.tmp'
    write_tum_trajectory(tmp, stamps, poses)
    os.replace(tmp, out / 'trajectory.txt')
    return stamps, poses


def _ate(results: dict, out: Path, gt_stamps, gt_poses, stamps, poses):
    """Put the ATE (or why there is none) in `results`, plot it; return it or None."""
    from mmdslam_ros.evaluation.report import plot_trajectory
    if len(gt_stamps) < 3 or len(stamps) < 3:
        results['ate_error'] = 'no ground truth' if len(gt_stamps) < 3 else 'too few poses'
        return None
    from mmdslam_ros.evaluation.ate import ate_rmse
    try:
        ate = ate_rmse(gt_stamps, gt_poses, stamps, poses)
    except ValueError as exc:
        results['ate_error'] = str(exc)
        return None
    results['ate'] = ate.summary()
    results['ate_rmse_m'] = ate.rmse
    plot_trajectory(ate.gt_positions, ate.aligned_positions, out / 'trajectory.png',
                    title='trajectory (top view)', ate_m=ate.rmse)
    return ate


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
    floor = res.get('map_floor') or {}
    if 'error' in floor:
        lines.append(f'  map floor (TSDF at ground-truth poses): {floor["error"]}')
    elif floor:
        lines.append(f'  map floor (TSDF at ground-truth poses, {floor["voxel_m"] * 100:.0f} cm '
                     f'voxels, {floor["frames_fused"]} frames fused): PSNR '
                     f'{fmt(floor.get("tsdf_psnr_db"), ".2f")} dB, SSIM '
                     f'{fmt(floor.get("tsdf_ssim"), ".3f")}; the map at the tracked poses '
                     f'{fmt(floor.get("psnr_track_minus_floor_db"), "+.2f")} dB')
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


# --- when a run does not end well (issue 25) ---------------------------------------------
EXIT_OK = 0             # the run finished; every output written
EXIT_FAILED = 1         # the run stopped on an error (bad frame with --strict, tracker, timeout)
EXIT_USAGE = 2          # refused before any work: options, input or output folder
EXIT_MAPPER = 3         # the mapper failed; the tracker's outputs are complete
EXIT_INTERRUPTED = 130  # SIGINT (Ctrl-C)
EXIT_TERMINATED = 143   # SIGTERM
EXIT_CODES = {EXIT_OK: 'ok', EXIT_FAILED: 'failed', EXIT_USAGE: 'refused before any work',
              EXIT_MAPPER: 'the mapper failed', EXIT_INTERRUPTED: 'interrupted (SIGINT)',
              EXIT_TERMINATED: 'terminated (SIGTERM)'}


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C so the same saving path runs."""


class OutputDirError(ValueError):
    """The output folder cannot be used; the message names it and says why."""


class RunStopped(RuntimeError):
    """A run ended early or in part; what it had is on disk.

    Attributes:
        status: 'failed' or 'interrupted' (results.json's "status").
        reason: why, in words.
        exit_code: one of EXIT_CODES.
        saved: names of the files written, with what they hold.
        results: the results dict written to results.json.
    """

    def __init__(self, status: str, reason: str, exit_code: int, saved: list[str],
                 results: dict, out_dir):
        super().__init__(f'{status}: {reason}')
        self.status, self.reason, self.exit_code = status, reason, exit_code
        self.saved, self.results, self.out_dir = saved, results, Path(out_dir)

    def line(self, prog: str = 'mmdslam run') -> str:
        """Return the one line `prog` prints: what happened and what was saved."""
        saved = ', '.join(self.saved) if self.saved else 'nothing'
        return f'{prog}: {self.status}: {self.reason}; saved {saved} in {self.out_dir}'


def prepare_output_dir(path) -> Path:
    """Create the output folder and check it can be written; return it.

    Done before any work, so a run never tracks a whole sequence to fail at its first
    write (issue 25).

    Raises:
        OutputDirError: `path` is a file, cannot be created, or cannot be written.
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise OutputDirError(f'{out}: is a file, not a folder; give --out a folder')
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputDirError(f'{out}: cannot create the output folder: '
                             f'{exc.strerror or exc}') from None
    probe = out / f'.mmdslam_write_test_{os.getpid()}'
    try:
        probe.write_bytes(b'ok')
        probe.unlink()
    except OSError as exc:
        raise OutputDirError(f'{out}: cannot write in the output folder: '
                             f'{exc.strerror or exc}') from None
    return out


class TrajectoryLog:
    """trajectory.txt written as the run goes: one TUM line per tracked frame, flushed.

    It holds each frame's pose as tracked; the end of the run (or `save_stopped_run`)
    replaces the file by the trajectory after bundle adjustment. A run killed outright
    still leaves these lines.
    """

    def __init__(self, path):
        from mmdslam_ros.evaluation.trajectory import TUM_HEADER
        self.path = Path(path)
        self.count = 0       # lines written
        self._offered = 0    # poses handed over so far, written or not (non-finite)
        self._file = open(self.path, 'w', encoding='utf-8')
        self._file.write(TUM_HEADER + '\n')
        self._file.flush()

    def add(self, stamp: float, T_wc) -> None:  # noqa: N803 - the package's pose name
        """Append one tracked frame's pose."""
        from mmdslam_ros.evaluation.trajectory import tum_line
        self._offered += 1
        if self._file is None or not np.all(np.isfinite(T_wc)):
            return
        self._file.write(tum_line(float(stamp), np.asarray(T_wc, dtype=np.float64)) + '\n')
        self._file.flush()
        self.count += 1

    def extend(self, stamps, poses) -> None:
        """Append the frames of a whole trajectory beyond those already handed over."""
        for stamp, T in zip(stamps[self._offered:], poses[self._offered:]):
            self.add(stamp, T)

    def close(self) -> None:
        """Close the file (idempotent)."""
        if self._file is not None:
            self._file.close()
            self._file = None


def stop_status(exc: BaseException) -> tuple[str, str, int]:
    """Return (status, reason, exit code) of the exception that stopped a run."""
    if isinstance(exc, Terminated):
        return 'interrupted', 'terminated (SIGTERM)', EXIT_TERMINATED
    if isinstance(exc, KeyboardInterrupt):
        return 'interrupted', 'interrupted (SIGINT)', EXIT_INTERRUPTED
    from mmdslam_ros.datasets.errors import DatasetError
    if isinstance(exc, (DatasetError, TimeoutError)):
        return 'failed', str(exc), EXIT_FAILED     # these messages name what failed
    return 'failed', f'{type(exc).__name__}: {exc}', EXIT_FAILED


def save_stopped_run(out_dir, status: str, reason: str, exit_code: int, sequence,
                     n_frames: int, trajectory, kf_stamps, info: dict, mapper=None,
                     map_ply: Path | None = None) -> RunStopped:
    """Write what a stopped run has and return the RunStopped that says so.

    Args:
        trajectory: (stamps, poses) from the tracker, or None when it has none to give
            (the poses `TrajectoryLog` wrote stay then).
        mapper: a live in-process Mapper to save as map.ply; else `map_ply`, the map
            another process saved now; else a map.ply saved earlier in the run is kept.
        info: results of the run so far (mode, frames, warnings, skipped frames...).
    """
    from mmdslam_ros.datasets.sequence import sequence_name
    from mmdslam_ros.evaluation.report import write_results_json
    out = Path(out_dir)
    results = {'status': status, 'reason': reason, 'exit_code': exit_code,
               'mode': info.get('mode'), 'sequence': sequence_name(sequence),
               'frames': n_frames}
    results.update({k: v for k, v in info.items() if k not in results})
    saved = []
    path = out / 'trajectory.txt'
    if trajectory is not None and len(trajectory[0]):
        stamps, poses = _write_trajectory(out, *trajectory)
        saved.append(f'trajectory.txt ({len(stamps)} poses)')
    else:
        stamps, poses = _read_poses(path)
        if len(stamps):
            saved.append(f'trajectory.txt ({len(stamps)} poses as tracked)')
    results['frames_tracked'] = int(len(stamps))
    results['keyframes'] = int(len(kf_stamps))
    gt_stamps, gt_poses, _ = _ground_truth(sequence, n_frames)
    _ate(results, out, gt_stamps, gt_poses, stamps, poses)
    if mapper is not None:
        try:
            if hasattr(mapper, 'apply_pending'):
                mapper.apply_pending()
            map_ply = mapper.save_ply(out / 'map.ply')
        except Exception as exc:  # noqa: BLE001 - the rest is saved all the same
            results['map_error'] = f'saving the map failed: {exc!r}'
    if map_ply is not None:
        results['map_ply'] = str(map_ply)
        saved.append('map.ply')
    elif (out / 'map.ply').is_file():
        age = time.time() - (out / 'map.ply').stat().st_mtime
        results['map_ply'] = str(out / 'map.ply')
        results['map_saved_s_ago'] = age
        saved.append(f'map.ply (last saved {age:.0f} s ago)')
    write_results_json(out / 'results.json', results)
    saved.append('results.json')
    return RunStopped(status, reason, exit_code, saved, results, out)


def _read_poses(path: Path) -> tuple[np.ndarray, np.ndarray]:
    from mmdslam_ros.evaluation.trajectory import read_tum_trajectory
    try:
        return read_tum_trajectory(path)
    except (OSError, ValueError):
        return np.zeros(0), np.zeros((0, 4, 4))

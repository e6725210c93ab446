"""`mmdslam bench tracking`: accuracy and speed of the point-line tracker (§III-A, Table III).

Runs the tracker core (no ROS) on the noisy synthetic scenes, the realistic-sensor loop
scene when the package has it, the shared 7-Scenes piece when it is present, and any
TUM-format folder, with lines on and off (the PLFC ablation). Per run it prints: ATE RMSE
(cm, over every tracked frame, SE(3)-aligned; "(N lost)" next to it when N frames have no
pose), RPE over 1 s (translation cm, rotation deg, RMSE over all pairs), the largest jump
between consecutive frames (|estimated − true motion|, cm; `evaluation.jumps`), frames lost /
skipped, tracker FPS (frames / time spent in `track`), p95 frame time, keyframes, local
BA runs and mean time, loops detected / accepted / rejected, global BA count and total
time ('-' where the tracker does not report them).

By default a run ends as `mmdslam run` ends: the tracker's final global BA and the dense
keyframe edges (`Tracker.optimize_global`, after `close`, not counted in FPS), so the
bench measures what users get; `--no-final-ba` measures the trajectory without them.

Results vary from run to run when local mapping runs on its own thread (what a BA
optimises depends on timing): `--runs N` repeats every run and prints the median and the
spread (min-max) of each metric; `--deterministic` runs local mapping (and any other
tracker thread) inline with fixed seeds, so that a run is repeatable.
Frames are loaded before timing, so rendering or decoding is not counted.
"""
from __future__ import annotations

import argparse
import os
import random
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from mmdslam_ros.config import config_from_dict, config_to_dict, parse_overrides
from mmdslam_ros.datasets.sequence import sequence_name
from mmdslam_ros.evaluation.jumps import TARGET_M as JUMP_TARGET_M
from mmdslam_ros.evaluation.jumps import frame_jumps
from mmdslam_ros.tracking.config import TrackerConfig
from mmdslam_ros.tracking.tracker import Tracker

SCENES = ('atlanta_room', 'office_boxes', 'lowtex_lines')
LOOP_SCENE = 'loop_room'          # realistic-sensor sequence with loops (datasets/synthetic)
SHARED_7SCENES = '7scenes_redkitchen_0000_0299'
RPE_DELTA_S = 1.0
STAT_KEYS = ('loops_detected', 'loops_accepted', 'loops_rejected', 'global_ba_count',
             'global_ba_ms')
COLUMNS = [('sequence', 'sequence'), ('lines', 'lines'), ('ate_cm', 'ATE cm'),
           ('rpe_t_cm', 'RPE cm/s'), ('rpe_r_deg', 'RPE deg/s'), ('jump_cm', 'jump cm'),
           ('frames', 'frames'), ('tracked', 'tracked'), ('lost', 'lost'),
           ('skipped', 'skipped'), ('fps', 'FPS'), ('p95_ms', 'p95 ms'),
           ('keyframes', 'KFs'), ('keyframes_culled', 'culled'), ('ba_runs', 'BA runs'),
           ('ba_ms', 'BA ms'),
           ('loops_detected', 'loops'), ('loops_accepted', 'acc'), ('loops_rejected', 'rej'),
           ('global_ba_count', 'GBA'), ('global_ba_ms', 'GBA ms')]
NUMBER_FORMAT = '.3g'
JUMP_TARGET_CM = 100 * JUMP_TARGET_M


def synthetic_scenes() -> tuple:
    """Return every synthetic scene the package can render."""
    from mmdslam_ros.datasets.synthetic import SCENES as ALL
    return tuple(ALL)


def default_scenes() -> list:
    """Return the scenes run by default: the three noisy rooms and the loop scene if any."""
    return list(SCENES) + ([LOOP_SCENE] if LOOP_SCENE in synthetic_scenes() else [])


def shared_data_dirs() -> list[Path]:
    """Return where the shared real-data folder may be: $MMDSLAM_SHARED_DATA, ../shared/data.

    `../shared/data` is looked for beside the source checkout and beside the current folder.
    """
    here = Path(__file__).resolve()
    env = os.environ.get('MMDSLAM_SHARED_DATA')
    return ([Path(env)] if env else []) + [here.parents[3] / 'shared' / 'data',
                                           Path.cwd().parent / 'shared' / 'data',
                                           Path.cwd() / 'shared' / 'data']


def default_tum() -> list[str]:
    """Return the shared 7-Scenes piece as the default TUM folder, when it is present."""
    for root in shared_data_dirs():
        folder = root / SHARED_7SCENES
        if (folder / 'rgb.txt').is_file():
            return [str(folder)]
    return []


def add_sequence_arguments(parser: argparse.ArgumentParser, scenes: list) -> None:
    """Declare the sequence options shared with `bench reference`; `scenes`: the default."""
    parser.add_argument('--scenes', nargs='*', default=None, choices=synthetic_scenes(),
                        help='synthetic scenes to run (default: '
                             f'{" ".join(scenes)}; none with --scenes alone)')
    parser.add_argument('--frames', type=int, default=0,
                        help='frames per synthetic scene (0 = the scene\'s own length: 300, '
                             f'{LOOP_SCENE} all its laps)')
    parser.add_argument('--width', type=int, default=640)
    parser.add_argument('--height', type=int, default=480)
    parser.add_argument('--seed', type=int, default=0,
                        help='seed of the synthetic scenes (and of --deterministic runs)')
    parser.add_argument('--no-noise', action='store_true',
                        help='exact synthetic sensor data (no noise, no realistic sensor)')
    parser.add_argument('--realistic', action=argparse.BooleanOptionalAction, default=None,
                        help='realistic-sensor mode of the synthetic scenes (default: on for '
                             f'{LOOP_SCENE} only)')
    parser.add_argument('--tum', nargs='*', default=None, metavar='PATH',
                        help='TUM-format folders (rgb.txt, depth.txt, groundtruth.txt); '
                             'default: the shared 7-Scenes piece when present; none with '
                             '--tum alone')
    parser.add_argument('--max-frames', type=int, default=0,
                        help='use only the first N frames of each TUM folder (0 = all)')
    parser.add_argument('--stride', type=int, default=1,
                        help='use every K-th frame of each sequence: a camera K times '
                             'faster (rows are named <sequence>-strideK)')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the benchmark's options."""
    add_sequence_arguments(parser, default_scenes())
    parser.add_argument('--lines', choices=('both', 'on', 'off'), default='both')
    parser.add_argument('--runs', type=int, default=1,
                        help='repeat every run N times; print median and spread (min-max)')
    parser.add_argument('--deterministic', action='store_true',
                        help='local mapping (and every tracker thread) inline, fixed seeds: '
                             'a repeatable run')
    parser.add_argument('--final-ba', action=argparse.BooleanOptionalAction, default=True,
                        help='end each run as `mmdslam run` does: the tracker\'s global BA '
                             'and dense keyframe edges after the last frame, not counted in '
                             'FPS (default: on; --no-final-ba measures without them)')
    parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                        help='override a TrackerConfig field in every run (repeatable), '
                             'e.g. --set use_loop_closing=false')
    parser.add_argument('--out', type=Path, default=None,
                        help='write <out>/<sequence>[-nolines]/trajectory.txt (last run) and '
                             'results.json')


def tracker_config(overrides: list[str], use_lines: bool,
                   deterministic: bool) -> TrackerConfig:
    """Return the TrackerConfig of one run: defaults, `KEY=VALUE` overrides, mode switches.

    Raises:
        ValueError: a malformed or unknown override (the message names it).
    """
    values = parse_overrides(overrides)
    if 'use_lines' in values:
        raise ValueError('--set use_lines: choose lines with --lines on|off|both')
    values['use_lines'] = use_lines
    cfg = config_from_dict(TrackerConfig, values)
    if deterministic:
        # Every '*_thread' switch: local mapping today, and any thread added beside it.
        inline = {name: False for name, value in config_to_dict(cfg).items()
                  if name.endswith('_thread') and isinstance(value, bool)}
        cfg = cfg.replace(**inline)
    return cfg


def seed_everything(seed: int) -> None:
    """Fix the random generators a tracker run may draw from (NumPy, Python, OpenCV)."""
    import cv2
    np.random.seed(seed)
    random.seed(seed)
    cv2.setRNGSeed(seed)


def _synthetic(scene: str, args):
    from mmdslam_ros.datasets import synthetic
    n_frames = args.frames if args.frames > 0 else synthetic.scene_frames(scene)
    realistic = False if args.no_noise and args.realistic is None else args.realistic
    cfg = synthetic.SyntheticConfig(scene=scene, width=args.width, height=args.height,
                                    n_frames=n_frames, seed=args.seed, realistic=realistic)
    if not args.no_noise:
        cfg = synthetic.noisy(cfg)
    return synthetic.SyntheticSequence(cfg)


def _load_frames(seq, limit: int = 0, stride: int = 1) -> list:
    """Return frames 0, stride, 2 stride, ... of seq's first `limit` (0 = all)."""
    n = len(seq) if limit <= 0 else min(limit, len(seq))
    frames = []
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')  # readers warn per skipped frame; we print one line
        for i in range(0, n, stride):
            try:
                frames.append(seq[i])
            except (OSError, ValueError) as exc:
                print(f'bench tracking: skipping frame {i}: {exc}', file=sys.stderr)
    return frames


def sequence_frames(seq, limit: int, stride: int) -> tuple[str, list]:
    """Return (row name, frames) of an opened sequence: its first `limit` frames (0 = all),
    every `stride`-th; a strided row is named `<sequence>-strideK`."""
    name = sequence_name(seq)
    return (name if stride == 1 else f'{name}-stride{stride}'), _load_frames(seq, limit, stride)


def _ground_truth(frames: list) -> tuple[np.ndarray, np.ndarray]:
    gt = [(f.stamp, f.gt_pose) for f in frames
          if f.gt_pose is not None and np.all(np.isfinite(f.gt_pose))]
    return (np.array([s for s, _ in gt]), np.array([T for _, T in gt]).reshape(-1, 4, 4))


def trajectory_errors(frames: list, stamps: np.ndarray, poses: np.ndarray,
                      label: str) -> dict:
    """Return ATE (cm) and RPE over RPE_DELTA_S of poses against the frames' ground truth.

    Keys ate_cm, ate_matched, rpe_t_cm, rpe_r_deg, rpe_pairs, jump_cm (the largest
    |estimated − true motion| between consecutive frames), jump_at (its stamp),
    jump_true_cm (the ground truth's motion over that pair), jumps_over (frames over
    the 3 cm target); a metric that cannot be computed is left out and
    `label: no ATE/RPE: why` printed on stderr.
    """
    from mmdslam_ros.evaluation.ate import ate_rmse
    from mmdslam_ros.evaluation.rpe import rpe

    out = {}
    gt_stamps, gt_poses = _ground_truth(frames)
    if len(gt_stamps) < 3 or len(stamps) < 3:
        return out
    try:
        ate = ate_rmse(gt_stamps, gt_poses, stamps, poses)
        out.update(ate_cm=100.0 * ate.rmse, ate_matched=ate.n_matched)
    except ValueError as exc:
        print(f'{label}: no ATE: {exc}', file=sys.stderr)
    try:
        rel = rpe(gt_stamps, gt_poses, stamps, poses, delta_s=RPE_DELTA_S)
        out.update(rpe_t_cm=100.0 * rel.trans_rmse, rpe_r_deg=rel.rot_rmse_deg,
                   rpe_pairs=rel.n_pairs)
    except ValueError as exc:
        print(f'{label}: no RPE: {exc}', file=sys.stderr)
    jumps = frame_jumps(gt_stamps, gt_poses, stamps, poses)
    if len(jumps.jumps):
        out.update(jump_cm=100.0 * jumps.max, jump_at=jumps.at,
                   jump_true_cm=100.0 * jumps.true_at,
                   jumps_over=jumps.over(JUMP_TARGET_M))
    return out


def run_sequence(name: str, camera, frames: list, use_lines: bool,
                 config: TrackerConfig | None = None, seed: int | None = None,
                 final_ba: bool = False) -> tuple[dict, tuple]:
    """Track `frames` once and return (result row, (stamps [N], poses [N, 4, 4])).

    Args:
        name: sequence name for the row.
        camera: the frames' camera.
        frames: RGBDFrames, loaded beforehand.
        use_lines: the PLFC switch (ignored when `config` is given).
        config: the tracker configuration (default: TrackerConfig().replace(use_lines=...)).
        seed: fix the random generators first (deterministic runs).
        final_ba: after the last frame, close the tracker and run its global BA and dense
            edges, as `mmdslam run` does (`pipeline.plain.final_global_ba`).
    """
    from mmdslam_ros.pipeline.plain import final_global_ba

    cfg = config if config is not None else TrackerConfig().replace(use_lines=use_lines)
    if seed is not None:
        seed_everything(seed)
    tracker = Tracker(camera, cfg)
    times = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        for i, frame in enumerate(frames):
            t0 = time.perf_counter()
            tracker.track(frame, frames[i + 1] if i + 1 < len(frames) else None)
            times.append(time.perf_counter() - t0)
        tracker.close()
        if final_ba:
            final_global_ba(tracker)
    stamps, poses = tracker.trajectory()
    # The tracker counts each result state once per frame (a fresh tracker, never reset).
    stats = tracker.stats
    row = {'sequence': name, 'lines': 'on' if cfg.features.use_lines else 'off',
           'frames': len(frames), 'tracked': len(stamps), 'lost': stats['lost'],
           'skipped': stats['skipped'], 'relocalised': stats['relocalised'],
           'fps': len(frames) / max(sum(times), 1e-9),
           'mean_ms': 1e3 * float(np.mean(times)) if times else 0.0,
           'p95_ms': 1e3 * float(np.percentile(times, 95)) if times else 0.0,
           'keyframes': stats['keyframes'],
           'keyframes_culled': stats.get('keyframes_culled', 0), 'ba_runs': stats['ba_runs'],
           'ba_ms': stats['mean_ba_ms'], 'warnings': len(caught)}
    row.update({k: stats[k] for k in STAT_KEYS if k in stats})
    row.update(trajectory_errors(frames, stamps, poses, f'bench tracking: {name}'))
    # Frames without a pose (lost or skipped) are not in the ATE: say how many.
    row['untracked'] = len(frames) - len(stamps)
    return row, (stamps, poses)


def summarise_runs(rows: list[dict]) -> dict:
    """Return one row per metric over repeated runs: median, with '<key>_min' / '<key>_max'.

    Non-numeric values (names) are taken from the first run; a metric that some runs lack
    is summarised over the runs that have it.
    """
    out = {'runs': len(rows)}
    for key in dict.fromkeys(k for r in rows for k in r):
        values = [r[key] for r in rows if r.get(key) is not None]
        numeric = [v for v in values if isinstance(v, (int, float, np.integer, np.floating))
                   and not isinstance(v, bool)]
        if values and len(numeric) == len(values):
            arr = np.asarray(numeric, dtype=np.float64)
            med = float(np.median(arr))
            out[key] = int(med) if all(isinstance(v, (int, np.integer)) for v in numeric) \
                and med.is_integer() else med
            out[key + '_min'], out[key + '_max'] = float(arr.min()), float(arr.max())
        elif values:
            out[key] = values[0]
    return out


def _fmt(v) -> str:
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if abs(v) >= 1000:  # no exponent for big numbers (ms): '1049', not '1.05e+03'
        return f'{v:.0f}'
    return format(float(v), NUMBER_FORMAT)


def display_row(row: dict, columns: list = COLUMNS) -> dict:
    """Return the printed cells of a result row (single run or `summarise_runs` output).

    A metric that varied over runs prints as 'median (min-max)'; the ATE cell carries
    '(N lost)' when N frames have no pose.
    """
    cells = {}
    for key, _ in columns:
        v = row.get(key)
        if v is None or isinstance(v, str):
            cells[key] = v
            continue
        lo, hi = row.get(key + '_min'), row.get(key + '_max')
        text = _fmt(v)
        if lo is not None and hi is not None and lo != hi:
            text += f' ({_fmt(lo)}-{_fmt(hi)})'
        cells[key] = text
    untracked = row.get('untracked', 0) or 0
    if untracked > 0:
        lost = f'{_fmt(untracked)} lost'
        cells['ate_cm'] = f'{cells["ate_cm"] or "-"} ({lost})'
    return cells


def format_rows(rows: list[dict]) -> str:
    """Format result rows as the benchmark's text table."""
    from mmdslam_ros.evaluation.report import format_table
    return format_table([display_row(r) for r in rows], COLUMNS)


def selected_sources(args, scenes_default: list) -> list[tuple[str, str]]:
    """Return [('synthetic', scene) | ('tum', folder)] chosen by `add_sequence_arguments`."""
    scenes = scenes_default if args.scenes is None else args.scenes
    tum = default_tum() if args.tum is None else args.tum
    return [('synthetic', s) for s in scenes] + [('tum', p) for p in tum]


def open_sequences(args, scenes_default: list) -> list[tuple]:
    """Open the sequences `add_sequence_arguments` chose: [(sequence, frame limit)].

    Synthetic scenes run whole (`--frames` sets their length), TUM folders up to
    `--max-frames`. Every folder is opened first, so a wrong path fails at once.

    Raises:
        ValueError: a folder cannot be opened (the message names it).
    """
    from mmdslam_ros.datasets.sources import open_source

    chosen = selected_sources(args, scenes_default)
    folders = {}
    for kind, what in chosen:
        if kind == 'tum':
            try:
                folders[what] = open_source(what)
            except (OSError, ValueError) as exc:
                raise ValueError(f'cannot open {what}: {exc}') from None
    return [(folders[what], args.max_frames) if kind == 'tum' else (_synthetic(what, args), 0)
            for kind, what in chosen]


def sequence_arguments_problem(args) -> str:
    """Return what is wrong with the options of `add_sequence_arguments` ('' if nothing)."""
    if args.frames < 0 or args.max_frames < 0:
        return '--frames and --max-frames must be >= 0'
    if args.stride < 1:
        return f'--stride must be >= 1, got {args.stride}'
    if args.width < 8 or args.height < 8:
        return f'image size {args.width}x{args.height} too small (min 8x8)'
    return ''


def _check_args(args) -> str:
    if args.runs < 1:
        return f'--runs must be >= 1, got {args.runs}'
    return sequence_arguments_problem(args)


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print one table row per (sequence, lines) run."""
    from mmdslam_ros.evaluation.report import write_results_json
    from mmdslam_ros.evaluation.trajectory import write_tum_trajectory

    problem = _check_args(args)
    if problem:
        print(f'bench tracking: {problem}', file=sys.stderr)
        return 2
    line_modes = {'both': (True, False), 'on': (True,), 'off': (False,)}[args.lines]
    try:
        configs = {lines: tracker_config(args.set, lines, args.deterministic)
                   for lines in line_modes}
    except ValueError as exc:
        print(f'bench tracking: {exc}', file=sys.stderr)
        return 2
    try:
        sequences = open_sequences(args, default_scenes())
    except ValueError as exc:
        print(f'bench tracking: {exc}', file=sys.stderr)
        return 2
    if not sequences:
        print('bench tracking: nothing to run (no --scenes, no --tum)', file=sys.stderr)
        return 2
    mode = ('deterministic (inline local mapping, fixed seeds)' if args.deterministic
            else 'local mapping on its own thread')
    mode += ('; final global BA and dense edges as `mmdslam run`' if args.final_ba
             else '; no final global BA (--no-final-ba)')
    print(f'bench tracking: {mode}; {args.runs} run(s) per row'
          + (f'; overrides {" ".join(args.set)}' if args.set else ''), flush=True)
    rows, summaries = [], []
    for seq, limit in sequences:
        name, frames = sequence_frames(seq, limit, args.stride)
        if not frames:
            print(f'bench tracking: {name}: no frames', file=sys.stderr)
            continue
        for use_lines in line_modes:
            runs = []
            for k in range(args.runs):
                row, (stamps, poses) = run_sequence(
                    name, seq.camera, frames, use_lines, configs[use_lines],
                    seed=args.seed if args.deterministic else None, final_ba=args.final_ba)
                row['run'] = k
                runs.append(row)
            rows.extend(runs)
            summary = summarise_runs(runs) if args.runs > 1 else runs[0]
            summaries.append(summary)
            print(format_rows([summary]), flush=True)
            if args.out is not None and len(stamps):
                folder = args.out / (name if use_lines else f'{name}-nolines')
                write_tum_trajectory(folder / 'trajectory.txt', stamps, poses)
        del frames
    print()
    if args.runs > 1:
        print(f'median over {args.runs} runs, (min-max) where the runs differ')
    print(format_rows(summaries))
    if any(r.get('untracked', 0) for r in summaries):
        print('(N lost): N frames have no pose (lost or skipped); the ATE is the RMSE over '
              'the others')
    print(f'RPE: RMSE over frame pairs {RPE_DELTA_S:g} s apart; jump: largest |estimated - '
          f'true motion| between consecutive frames (target <= {JUMP_TARGET_CM:g} cm); GBA ms: '
          'total global BA time')
    if args.out is not None:
        write_results_json(args.out / 'results.json', {
            'benchmark': 'tracking', 'width': args.width, 'height': args.height,
            'noise': not args.no_noise, 'deterministic': args.deterministic,
            'final_ba': args.final_ba,
            'runs_per_row': args.runs, 'overrides': list(args.set),
            'tracker': {('on' if k else 'off'): config_to_dict(c) for k, c in configs.items()},
            'runs': rows, 'summary': summaries})
    return 0

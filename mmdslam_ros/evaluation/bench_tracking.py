"""`mmdslam bench tracking`: accuracy and speed of the point-line tracker (§III-A, Table III).

Runs the tracker core (no ROS) on the noisy synthetic scenes and on any TUM-format folder,
with lines on and off (the PLFC ablation), and prints per run: ATE RMSE (cm, all tracked
frames, SE(3)-aligned), frames lost / skipped, tracker FPS (frames / time spent in
`track`, local mapping on its own thread), p95 frame time, BA runs and mean local-BA time.
Frames are loaded before timing, so rendering or decoding is not counted.
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from mmdslam_ros.config import config_to_dict
from mmdslam_ros.datasets.sequence import sequence_name
from mmdslam_ros.tracking.config import TrackerConfig
from mmdslam_ros.tracking.tracker import Tracker

SCENES = ('atlanta_room', 'office_boxes', 'lowtex_lines')
COLUMNS = [('sequence', 'sequence'), ('lines', 'lines'), ('ate_cm', 'ATE cm'),
           ('frames', 'frames'), ('tracked', 'tracked'), ('lost', 'lost'),
           ('skipped', 'skipped'), ('fps', 'FPS'), ('p95_ms', 'p95 ms'),
           ('keyframes', 'KFs'), ('ba_runs', 'BA runs'), ('ba_ms', 'BA ms')]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the benchmark's options."""
    parser.add_argument('--scenes', nargs='*', default=list(SCENES), choices=SCENES,
                        help='synthetic scenes to run (none with --scenes and no names)')
    parser.add_argument('--frames', type=int, default=300, help='frames per synthetic scene')
    parser.add_argument('--width', type=int, default=640)
    parser.add_argument('--height', type=int, default=480)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--no-noise', action='store_true', help='exact synthetic sensor data')
    parser.add_argument('--tum', nargs='*', default=[], metavar='PATH',
                        help='TUM-format folders (rgb.txt, depth.txt, groundtruth.txt)')
    parser.add_argument('--max-frames', type=int, default=0,
                        help='use only the first N frames of each TUM folder (0 = all)')
    parser.add_argument('--lines', choices=('both', 'on', 'off'), default='both')
    parser.add_argument('--out', type=Path, default=None,
                        help='write <out>/<sequence>[-nolines]/trajectory.txt and results.json')


def _synthetic(scene: str, args):
    from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
    cfg = SyntheticConfig(scene=scene, width=args.width, height=args.height,
                          n_frames=args.frames, seed=args.seed)
    if not args.no_noise:
        cfg = noisy(cfg)
    return SyntheticSequence(cfg)


def _load_frames(seq, limit: int = 0) -> list:
    n = len(seq) if limit <= 0 else min(limit, len(seq))
    frames = []
    for i in range(n):
        try:
            frames.append(seq[i])
        except (OSError, ValueError) as exc:
            print(f'bench tracking: skipping frame {i}: {exc}', file=sys.stderr)
    return frames


def run_sequence(name: str, camera, frames: list, use_lines: bool) -> tuple[dict, tuple]:
    """Track `frames` once and return (result row, (stamps [N], poses [N, 4, 4]))."""
    from mmdslam_ros.evaluation.ate import ate_rmse

    tracker = Tracker(camera, TrackerConfig(use_lines=use_lines))
    times = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        for frame in frames:
            t0 = time.perf_counter()
            tracker.track(frame)
            times.append(time.perf_counter() - t0)
        tracker.close()
    stamps, poses = tracker.trajectory()
    # The tracker counts each result state once per frame (a fresh tracker, never reset).
    stats = tracker.stats
    row = {'sequence': name, 'lines': 'on' if use_lines else 'off', 'frames': len(frames),
           'tracked': len(stamps), 'lost': stats['lost'], 'skipped': stats['skipped'],
           'relocalised': stats['relocalised'],
           'fps': len(frames) / max(sum(times), 1e-9),
           'mean_ms': 1e3 * float(np.mean(times)) if times else 0.0,
           'p95_ms': 1e3 * float(np.percentile(times, 95)) if times else 0.0,
           'keyframes': stats['keyframes'], 'ba_runs': stats['ba_runs'],
           'ba_ms': stats['mean_ba_ms'], 'warnings': len(caught)}
    gt = [(f.stamp, f.gt_pose) for f in frames
          if f.gt_pose is not None and np.all(np.isfinite(f.gt_pose))]
    if len(gt) >= 3 and len(stamps) >= 3:
        try:
            ate = ate_rmse(np.array([s for s, _ in gt]), np.array([T for _, T in gt]),
                           stamps, poses)
            row['ate_cm'] = 100.0 * ate.rmse
            row['ate_matched'] = ate.n_matched
        except ValueError as exc:
            print(f'bench tracking: {name}: no ATE: {exc}', file=sys.stderr)
    return row, (stamps, poses)


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print one table row per (sequence, lines) run."""
    from mmdslam_ros.evaluation.report import format_table, write_results_json
    from mmdslam_ros.evaluation.trajectory import write_tum_trajectory

    line_modes = {'both': (True, False), 'on': (True,), 'off': (False,)}[args.lines]
    sources = [('synthetic', s) for s in args.scenes] + [('tum', p) for p in args.tum]
    if not sources:
        print('bench tracking: nothing to run (no --scenes, no --tum)', file=sys.stderr)
        return 2
    rows = []
    for kind, what in sources:
        if kind == 'synthetic':
            seq = _synthetic(what, args)
            frames = _load_frames(seq)
        else:
            from mmdslam_ros.datasets.sources import open_source
            try:
                seq = open_source(what)
            except (OSError, ValueError) as exc:
                print(f'bench tracking: cannot open {what}: {exc}', file=sys.stderr)
                return 2
            frames = _load_frames(seq, args.max_frames)
        name = sequence_name(seq)
        if not frames:
            print(f'bench tracking: {name}: no frames', file=sys.stderr)
            continue
        for use_lines in line_modes:
            row, (stamps, poses) = run_sequence(name, seq.camera, frames, use_lines)
            rows.append(row)
            print(format_table([row], COLUMNS, '.3g'), flush=True)
            if args.out is not None and len(stamps):
                folder = args.out / (name if use_lines else f'{name}-nolines')
                write_tum_trajectory(folder / 'trajectory.txt', stamps, poses)
        del frames
    print('\n' + format_table(rows, COLUMNS, '.3g'))
    if args.out is not None:
        write_results_json(args.out / 'results.json', {
            'benchmark': 'tracking', 'width': args.width, 'height': args.height,
            'noise': not args.no_noise, 'tracker': config_to_dict(TrackerConfig()),
            'runs': rows})
    return 0

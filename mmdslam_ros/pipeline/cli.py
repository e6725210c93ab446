"""`mmdslam run`: options, parameter files, and the choice of plain or node pipeline.

`--no-ros` runs `plain.run_slam` (the cores in this process, no DDS); otherwise the
input is converted to a bag where needed and `ros.run_ros` replays it through the nodes,
on a DDS domain of its own (`ros.choose_domain`).

When things go wrong (issue 25) the output folder is checked before any work, and a
run that fails or is interrupted writes what it has and ends with one line saying what
was saved and one of the exit codes of `outputs.EXIT_CODES`:

    0    ok
    1    failed: an error stopped the run (an unreadable frame with --strict, a
         tracker error, a timeout); trajectory so far, map, results.json written
    2    refused before any work: bad options, input or camera file, output folder
    3    the mapper failed; tracking went on, the whole trajectory is written, the map
         as last saved (if ever)
    130  interrupted (SIGINT, Ctrl-C); trajectory so far, current map, results.json
    143  terminated (SIGTERM); as 130
"""
from __future__ import annotations

import argparse
import signal
import sys
import time
import warnings
from pathlib import Path

from mmdslam_ros.pipeline.outputs import (
    EXIT_OK,
    EXIT_USAGE,
    OutputDirError,
    RunStopped,
    Terminated,
    prepare_output_dir,
    save_stopped_run,
    stop_status,
    summary_text,
)
from mmdslam_ros.pipeline.plain import run_slam
from mmdslam_ros.pipeline.render_metrics import add_map_floor
from mmdslam_ros.pipeline.ros import choose_domain, ensure_bag, run_ros


def _load_configs(tracker_params: str | None, mapper_params: str | None):
    from mmdslam_ros.config import load_core_config
    from mmdslam_ros.mapping.config import MapperConfig
    from mmdslam_ros.tracking.config import TrackerConfig
    return (load_core_config(TrackerConfig, tracker_params, 'tracker'),
            load_core_config(MapperConfig, mapper_params, 'mapper'))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add `mmdslam run` options."""
    parser.add_argument('src', help='TUM / Replica / ScanNet folder, or a rosbag2 bag')
    parser.add_argument('--out', required=True, help='results folder')
    parser.add_argument('--no-ros', action='store_true',
                        help='plain Python on the cores (no DDS)')
    parser.add_argument('--frames', type=int, default=None, help='first N frames only')
    parser.add_argument('--no-mapper', action='store_true',
                        help='track only (plain Python path)')
    parser.add_argument('--tracker-params', help='tracker YAML (tracker: ros__parameters:)')
    parser.add_argument('--mapper-params', help='mapper YAML (mapper: ros__parameters:)')
    parser.add_argument('--rate', type=float, default=1.0, help='replay speed factor (ROS)')
    parser.add_argument('--no-progress', action='store_true',
                        help='no progress reports (bars on a terminal, else a line every 5 s)')
    parser.add_argument('--strict', action='store_true',
                        help='stop at the first unreadable frame (default: skip it, warn, count '
                        'and list it in results.json)')
    parser.add_argument('--no-final-ba', action='store_true',
                        help='skip the global bundle adjustment after the last frame')
    parser.add_argument('--domain-id', type=int, default=None,
                        help='DDS domain of the nodes (ROS path; default: ROS_DOMAIN_ID if set, '
                        'else a free one of this machine)')
    parser.add_argument('--autosave-s', type=float, default=120.0,
                        help='ROS path: the mapper saves map.ply this often (s) during the run, '
                        'so a mapper that dies leaves its last map; 0: only at the end')
    parser.add_argument('--refine-s', type=float, default=REFINE_S,
                        help='after the last frame and the owed training, train the map on '
                        'every keyframe alike for this many more seconds (0: stop at the '
                        f'budget; default {REFINE_S:g})')
    parser.add_argument('--tsdf-floor', action='store_true',
                        help='also score the map floor: a TSDF fused at the ground-truth '
                        'poses (Open3D, an evaluation reference only), ray cast at the same '
                        'held-out views (results.json "map_floor")')
    parser.add_argument('--settle-share', type=float, default=SETTLE_SHARE,
                        help='the last share of --refine-s trains the map without density '
                        'control or conversion (0: edits to the end; default '
                        f'{SETTLE_SHARE:g})')


# Seconds of all-keyframe training after the owed budget (MonoGS ends its runs with such a
# refinement): the live window trains the recent keyframes most. 7-Scenes piece, a tail
# of 22 s vs 65 s (416 vs 820 iterations): 20.91 vs 22.47 dB, SSIM 0.681 vs 0.707.
REFINE_S = 30.0
# Share of that refinement which settles the map: no Gaussian is cloned, split, pruned,
# merged or converted any more, so the last ones born are fitted before the map is saved
# (3DGS stops editing halfway through its iterations; `bench mapping --refine` likewise).
SETTLE_SHARE = 0.5


def run(args: argparse.Namespace) -> int:
    """Run `mmdslam run`; return one of `outputs.EXIT_CODES`."""
    try:
        out = prepare_output_dir(args.out)
    except OutputDirError as exc:
        print(f'mmdslam run: {exc}', file=sys.stderr)
        return EXIT_USAGE
    previous = _sigterm_raises()
    # One line per warning (a skipped frame names its file), not Python's two with a
    # line of our source.
    format_warning = warnings.formatwarning
    warnings.formatwarning = lambda message, *_, **__: f'mmdslam run: warning: {message}\n'
    try:
        return _run(args, out)
    except RunStopped as stop:
        print(stop.line(), file=sys.stderr)
        return stop.exit_code
    finally:
        warnings.formatwarning = format_warning
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _run(args: argparse.Namespace, out: Path) -> int:
    from mmdslam_ros.datasets.sources import open_source
    try:
        tracker_cfg, mapper_cfg = _load_configs(args.tracker_params, args.mapper_params)
        if not args.no_ros and args.no_mapper:
            raise ValueError('--no-mapper applies to --no-ros only')
        if not args.refine_s >= 0:
            raise ValueError(f'--refine-s must be >= 0 seconds, got {args.refine_s}')
        if not 0 <= args.settle_share <= 1:
            raise ValueError(f'--settle-share must lie in [0, 1], got {args.settle_share}')
        o3d = _open3d_for_floor() if args.tsdf_floor else None
        domain = None if args.no_ros else choose_domain(args.domain_id)
        seq = open_source(args.src, strict=args.strict)
    except (ValueError, FileNotFoundError) as exc:
        print(f'mmdslam run: {exc}', file=sys.stderr)
        return EXIT_USAGE
    if args.no_ros:
        res = run_slam(seq, tracker_cfg, mapper_cfg, out, max_frames=args.frames,
                       use_mapper=not args.no_mapper, progress=not args.no_progress,
                       final_ba=not args.no_final_ba, refine_s=args.refine_s,
                       settle_share=args.settle_share)
        eval_seq = seq
    else:
        print(f'mmdslam run: DDS domain {domain.id} ({domain.how})', file=sys.stderr)
        t0 = time.perf_counter()
        try:
            bag = ensure_bag(args.src, out, args.frames, not args.no_progress,
                             strict=args.strict, sequence=seq)
        except (ValueError, KeyboardInterrupt) as exc:
            # Stopped while converting: nothing tracked yet, but say why in results.json.
            status, reason, code = stop_status(exc)
            reason += ' (while converting the input to a bag, before tracking)'
            raise save_stopped_run(out, status, reason, code, seq, len(seq), None, [],
                                   {'mode': 'ros-nodes-mapper-process',
                                    'ros_domain_id': domain.id}) from exc
        timings = {'input_bag': time.perf_counter() - t0}
        bag_seq = open_source(bag, strict=args.strict)
        res = run_ros(bag, tracker_cfg, mapper_cfg, out, sequence=bag_seq,
                      rate=args.rate, progress=not args.no_progress,
                      final_ba=not args.no_final_ba, timings=timings,
                      autosave_s=args.autosave_s, input_sequence=seq,
                      domain_id=domain.id, refine_s=args.refine_s,
                      settle_share=args.settle_share)
        eval_seq = bag_seq
    if o3d is not None:
        res = add_map_floor(out, res, eval_seq, o3d)
    print(summary_text(res, out))
    return EXIT_OK      # a run that did not end well raised RunStopped instead


def _open3d_for_floor():
    """Return open3d for --tsdf-floor, or raise ValueError naming its install line."""
    from mmdslam_ros.evaluation.tsdf_floor import INSTALL_HINT, import_open3d
    o3d, why = import_open3d()
    if o3d is None:
        raise ValueError(f'--tsdf-floor needs Open3D, which is not available ({why}); '
                         f'{INSTALL_HINT}')
    return o3d


def _sigterm_raises():
    """Make SIGTERM raise `Terminated` (a KeyboardInterrupt) so it saves as Ctrl-C does.

    Returns the previous handler, or None where handlers cannot be set (not the main thread).
    """
    def on_term(signum, frame):
        raise Terminated()
    try:
        return signal.signal(signal.SIGTERM, on_term)
    except ValueError:
        return None

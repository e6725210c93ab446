"""`mmdslam run`: options, parameter files, and the choice of plain or node pipeline.

`--no-ros` runs `plain.run_slam` (the cores in this process, no DDS); otherwise the
input is converted to a bag where needed and `ros.run_ros` replays it through the nodes.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from mmdslam_ros.pipeline.outputs import summary_text
from mmdslam_ros.pipeline.plain import run_slam
from mmdslam_ros.pipeline.ros import ensure_bag, run_ros


def _load_configs(tracker_params: str | None, mapper_params: str | None):
    from mmdslam_ros.mapping.config import MapperConfig
    from mmdslam_ros.tracking.config import TrackerConfig
    return (_load_core(TrackerConfig, tracker_params, 'tracker'),
            _load_core(MapperConfig, mapper_params, 'mapper'))


def _load_core(cls, path, section):
    # A node's YAML holds its node parameters too; keep only the core's fields.
    import dataclasses

    from mmdslam_ros.config import config_from_dict, load_yaml_section
    if not path:
        return cls()
    values = load_yaml_section(path, section)
    names = {f.name for f in dataclasses.fields(cls)}
    return config_from_dict(cls, {k: v for k, v in values.items() if k in names})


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
                        help='stop at the first unreadable frame (default: skip it, warn, count)')
    parser.add_argument('--no-final-ba', action='store_true',
                        help='skip the global bundle adjustment after the last frame')


def run(args: argparse.Namespace) -> int:
    """Run `mmdslam run`."""
    from mmdslam_ros.datasets.sources import open_source
    try:
        tracker_cfg, mapper_cfg = _load_configs(args.tracker_params, args.mapper_params)
        if args.no_ros:
            seq = open_source(args.src, strict=args.strict)
            res = run_slam(seq, tracker_cfg, mapper_cfg, args.out, max_frames=args.frames,
                           use_mapper=not args.no_mapper, progress=not args.no_progress,
                           final_ba=not args.no_final_ba)
        else:
            if args.no_mapper:
                print('mmdslam run: --no-mapper applies to --no-ros only', file=sys.stderr)
                return 2
            os.makedirs(args.out, exist_ok=True)
            t0 = time.perf_counter()
            bag = ensure_bag(args.src, Path(args.out), args.frames, not args.no_progress,
                             strict=args.strict)
            timings = {'input_bag': time.perf_counter() - t0}
            seq = open_source(bag, strict=args.strict)
            res = run_ros(bag, tracker_cfg, mapper_cfg, args.out, sequence=seq,
                          rate=args.rate, progress=not args.no_progress,
                          final_ba=not args.no_final_ba, timings=timings)
    except (ValueError, FileNotFoundError, TimeoutError, RuntimeError) as exc:
        print(f'mmdslam run: {exc}', file=sys.stderr)
        return 1
    print(summary_text(res, args.out))
    return 0

"""`mmdslam demo`: synthetic Atlanta-world sequence -> bag -> real nodes -> results.

Generates the embedded synthetic room with Kinect-like sensor noise, writes it as an
MCAP bag with RealSense topic names, replays it through the tracker node in this process
and the mapper node in a child process over loopback DDS (`pipeline.ros.run_ros`) and writes
results/demo/ like
`mmdslam run`. The default, 200 frames at 320x240 played at 10 Hz (20 s of hand-held
motion), is sized to finish well within 10 minutes on 2 CPU cores.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add `mmdslam demo` options."""
    parser.add_argument('--out', default='results/demo', help='results folder')
    parser.add_argument('--frames', type=int, default=200, help='number of frames')
    parser.add_argument('--width', type=int, default=320, help='image width (px)')
    parser.add_argument('--height', type=int, default=240, help='image height (px)')
    parser.add_argument('--fps', type=float, default=10.0,
                        help='frame rate of the synthetic camera (Hz)')
    parser.add_argument('--scene', default='atlanta_room',
                        help='atlanta_room | office_boxes | lowtex_lines')
    parser.add_argument('--seed', type=int, default=0, help='scene, path and noise seed')
    parser.add_argument('--iterations-per-keyframe', type=int, default=None,
                        help='mapper iterations after each keyframe instead of the '
                             'wall-clock keyframe_budget_s (default: the budget)')
    parser.add_argument('--rate', type=float, default=0.0,
                        help='replay speed factor; 0 = as fast as the tracker takes it')


def run(args: argparse.Namespace) -> int:
    """Run the demo; print a summary; 0 on success."""
    from mmdslam_ros.ros_env import apply_loopback_env
    env = apply_loopback_env()          # before rclpy is imported: DDS stays on 127.0.0.1
    import dataclasses

    from mmdslam_ros.datasets.bag import write_bag
    from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
    from mmdslam_ros.mapping.config import MapperConfig
    from mmdslam_ros.pipeline.outputs import RunStopped, summary_text
    from mmdslam_ros.pipeline.ros import run_ros
    from mmdslam_ros.tracking.config import TrackerConfig

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        cfg = noisy(SyntheticConfig(scene=args.scene, width=args.width, height=args.height,
                                    n_frames=args.frames, fps=args.fps, seed=args.seed))
        seq = SyntheticSequence(cfg)
    except ValueError as exc:
        print(f'mmdslam demo: {exc}', file=sys.stderr)
        return 2
    print(f'mmdslam demo: {args.frames} frames of {args.scene} at {args.width}x{args.height}, '
          f'{args.fps:g} Hz, sensor noise on; DDS on loopback (domain '
          f'{env["ROS_DOMAIN_ID"]})')
    bag = out / 'bag'
    write_bag(seq, bag, storage='mcap', overwrite=True)
    mapper_cfg = MapperConfig()
    if args.iterations_per_keyframe is not None:
        # An iteration count per keyframe instead of the wall-clock budget.
        mapper_cfg = dataclasses.replace(mapper_cfg, keyframe_budget_s=0.0,
                                         iterations_per_keyframe=args.iterations_per_keyframe)
    try:
        res = run_ros(bag, TrackerConfig(), mapper_cfg, out, sequence=seq, rate=args.rate)
    except RunStopped as stop:      # what the run had is saved; its line says what
        print(stop.line('mmdslam demo'), file=sys.stderr)
        return stop.exit_code
    except (RuntimeError, TimeoutError, ValueError) as exc:
        print(f'mmdslam demo: {exc}', file=sys.stderr)
        return 1
    print(summary_text(res, out))
    print(f'  demo total (bag writing included) {time.perf_counter() - t0:.1f} s; images: '
          f'{out / "trajectory.png"}, {out / "renders.png"}')
    return 0

"""`mmdslam convert`: a TUM / Replica / ScanNet / synthetic sequence to a rosbag2 bag.

The bag has the RealSense topic names (see `bag.TopicNames`), so whatever reads a camera
bag reads a converted dataset too.
"""
from __future__ import annotations

import argparse
import sys

from mmdslam_ros.datasets.errors import DatasetError

SOURCES = ('tum', 'replica', 'scannet', 'synthetic', 'auto')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the convert options to `parser`."""
    parser.add_argument('kind', choices=SOURCES, help='source format (auto: detect)')
    parser.add_argument('src', help='dataset folder, or a scene name for synthetic')
    parser.add_argument('out', help='bag folder to write (e.g. bags/room; no .bag suffix)')
    parser.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap',
                        help='rosbag2 storage plugin (default mcap)')
    parser.add_argument('--depth-encoding', choices=('16UC1', '32FC1'), default='16UC1',
                        help='16UC1 millimetres (as RealSense) or 32FC1 metres')
    parser.add_argument('--max-frames', type=int, default=None, help='write at most N frames')
    parser.add_argument('--overwrite', action='store_true', help='replace an existing OUT')
    parser.add_argument('--strict', action='store_true',
                        help='stop at the first unreadable frame (default: skip it with a '
                        'warning)')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def open_input(kind: str, src: str, strict: bool = False):
    """Open the conversion input as a sequence (a synthetic scene at its own length)."""
    if kind == 'synthetic':
        from mmdslam_ros.datasets.synthetic import (
            SyntheticConfig,
            SyntheticSequence,
            scene_frames,
        )
        return SyntheticSequence(SyntheticConfig(scene=src, n_frames=scene_frames(src)))
    from mmdslam_ros.datasets.sources import open_source
    return open_source(src, None if kind == 'auto' else kind, strict=strict)


def run(args: argparse.Namespace) -> int:
    """Convert, then print frames/s and MB written; 2 on bad input."""
    from mmdslam_ros.datasets.bag import write_bag
    if args.max_frames is not None and args.max_frames < 1:
        print('mmdslam convert: --max-frames must be at least 1', file=sys.stderr)
        return 2
    if str(args.out).rstrip('/').endswith('.bag'):
        # rosbags' AnyReader (and tools built on it) take a path ending in .bag for ROS 1.
        print(f'mmdslam convert: note: {args.out} ends in .bag, which rosbags\' AnyReader '
              'reads as a ROS 1 bag; mmdslam reads it either way, but a name without the '
              'suffix is safer', file=sys.stderr)
    try:
        seq = open_input(args.kind, args.src, args.strict)
        stats = write_bag(seq, args.out, storage=args.storage,
                          depth_encoding=args.depth_encoding, progress=not args.no_progress,
                          max_frames=args.max_frames, overwrite=args.overwrite)
    except (DatasetError, ValueError) as exc:
        print(f'mmdslam convert: {exc}', file=sys.stderr)
        return 2
    except OSError as exc:
        print(f'mmdslam convert: cannot write {args.out}: {exc}', file=sys.stderr)
        return 1
    rate = stats.frames / stats.seconds if stats.seconds > 0 else float('inf')
    print(f'wrote {stats.frames} frames ({seq.camera.width}x{seq.camera.height}) to {args.out}'
          f' [{args.storage}, depth {args.depth_encoding}]: {stats.bytes / 1e6:.1f} MB in '
          f'{stats.seconds:.2f} s = {rate:.1f} frames/s')
    return 0

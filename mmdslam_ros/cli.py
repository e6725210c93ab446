"""The `mmdslam` command: one thin dispatcher over the package's tools.

Each subcommand lives in its own module exposing `add_arguments(parser)` and
`run(args) -> int`; modules are imported only when their subcommand runs, so
`mmdslam eval` never loads torch or rclpy.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

# name -> (module, one-line help)
COMMANDS = {
    'demo': ('mmdslam_ros.demo', 'synthetic sequence -> bag -> tracker + mapper nodes -> results'),
    'run': ('mmdslam_ros.pipeline.cli', 'run SLAM on a TUM / Replica / ScanNet folder or a bag'),
    'synth': ('mmdslam_ros.datasets.synthetic', 'write a synthetic Atlanta-world TUM folder'),
    'convert': ('mmdslam_ros.datasets.convert', 'convert a dataset folder to a rosbag2 bag'),
    'replay': ('mmdslam_ros.nodes.replay_node', 'play a bag onto ROS topics'),
    'eval': ('mmdslam_ros.evaluation.cli_eval', 'ATE RMSE of an estimate against ground truth'),
    'tracker': ('mmdslam_ros.nodes.tracker_node', 'run the tracker node'),
    'mapper': ('mmdslam_ros.nodes.mapper_node', 'run the mapper node'),
}
BENCHES = {
    'tracking': ('mmdslam_ros.evaluation.bench_tracking', 'tracker accuracy and speed'),
    'mapping': ('mmdslam_ros.evaluation.bench_mapping', 'mapper quality and speed'),
    'graph': ('mmdslam_ros.evaluation.bench_graph', 'pose graph and global BA: gtsam vs own LM'),
    'reference': ('mmdslam_ros.evaluation.bench_reference',
                  'our tracker beside ORB-SLAM3 and Open3D on the same sequences'),
    'depth-consistency': ('mmdslam_ros.evaluation.depth_consistency',
                          'trajectories (ground truth too) checked against the depth images'),
}


def build_parser(selected: tuple = ()) -> argparse.ArgumentParser:
    """Build the argument parser; only the `selected` subcommand's module is imported."""
    parser = argparse.ArgumentParser(prog='mmdslam', description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest='command', required=True)
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=module)
        if selected[:1] == (name,):
            _add_module_arguments(module, p)
    bench = sub.add_parser('bench', help='benchmarks that print their numbers')
    bench_sub = bench.add_subparsers(dest='bench', required=True)
    for name, (module, help_) in BENCHES.items():
        p = bench_sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=module)
        if selected[:2] == ('bench', name):
            _add_module_arguments(module, p)
    return parser


def command_words(argv) -> tuple:
    """Return the subcommand words of `argv` (e.g. `('bench', 'tracking')`).

    They pick the one module `build_parser` imports, so `build_parser(command_words(argv))`
    parses `argv` exactly as `main` does, without running anything (test/test_readme.py).
    """
    return tuple(a for a in argv if not a.startswith('-'))[:2]


def _add_module_arguments(module: str, parser: argparse.ArgumentParser) -> None:
    # Only the chosen subcommand is imported: `mmdslam eval` must not pay for torch.
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        parser.set_defaults(_import_error=str(exc))
        return
    mod.add_arguments(parser)


def _one_blas_thread(words: tuple, argv: list) -> None:
    # `run` and `demo` track here and map in a child process, and share the cores out
    # themselves (the mapper sets its torch threads). NumPy's BLAS and OpenCV would start a
    # thread per core on top, which stalls the tracker on a small machine. Set before NumPy
    # is imported; a value the user exported wins.
    if words[:1] in (('run',), ('demo',)) and '--no-ros' not in argv:
        for var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
            os.environ.setdefault(var, '1')


def main(argv=None) -> int:
    """Run the `mmdslam` command line."""
    argv = list(sys.argv[1:] if argv is None else argv)
    words = command_words(argv)
    _one_blas_thread(words, argv)
    args = build_parser(words).parse_args(argv)
    if getattr(args, '_import_error', None):
        print(f'mmdslam: cannot load {args._module}: {args._import_error}', file=sys.stderr)
        return 2
    mod = importlib.import_module(args._module)
    try:
        return int(mod.run(args) or 0)
    except KeyboardInterrupt:
        print('mmdslam: interrupted', file=sys.stderr)
        return 130


if __name__ == '__main__':
    sys.exit(main())

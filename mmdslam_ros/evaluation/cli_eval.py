"""`mmdslam eval GT EST`: ATE RMSE of a TUM trajectory against ground truth (DESIGN §6).

Prints the same RMSE as `evo_ape tum GT EST -a --t_max_diff MAX_DT`, in centimetres.
"""
from __future__ import annotations

import argparse
import sys
import warnings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the `eval` subcommand's arguments to `parser`."""
    parser.add_argument('gt', help='ground-truth trajectory (TUM format)')
    parser.add_argument('est', help='estimated trajectory (TUM format)')
    parser.add_argument('--max-dt', type=float, default=0.02,
                        help='largest stamp difference when associating poses (s, default '
                             '0.02)')
    parser.add_argument('--no-align', action='store_true',
                        help='compare raw positions, without the rigid SE(3) alignment')
    parser.add_argument('--split-at', type=float, nargs='+', default=None, metavar='STAMP',
                        help='also print the ATE of each ground-truth piece between these '
                             'stamps (s), each aligned on its own: for ground truth that '
                             'jumps (see `mmdslam bench depth-consistency`)')
    parser.add_argument('--plot', metavar='PNG', help='write a top-view trajectory plot')
    parser.add_argument('--json', metavar='JSON', help='write the statistics as JSON')


def run(args: argparse.Namespace) -> int:
    """Evaluate the trajectories named in `args`; return the exit status."""
    from mmdslam_ros.evaluation.ate import ate_rmse, piecewise_ate, read_trajectories

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter('always')
            gt, est = read_trajectories(args.gt, args.est)
            result = ate_rmse(*gt, *est, max_dt=args.max_dt, align=not args.no_align)
            pieces = (piecewise_ate(*gt, *est, args.split_at, max_dt=args.max_dt,
                                    align=not args.no_align) if args.split_at else None)
        for w in caught:
            print(f'mmdslam eval: warning: {w.message}', file=sys.stderr)
    except (OSError, ValueError) as exc:
        print(f'mmdslam eval: error: {exc}', file=sys.stderr)
        return 1
    aligned = 'no alignment' if args.no_align else 'rigid SE(3) alignment, no scale'
    print(f'ATE over {result.n_matched} matched frames ({aligned}, max dt {args.max_dt} s)')
    print(f'  rmse    {result.rmse * 100:9.3f} cm')
    print(f'  mean    {result.mean * 100:9.3f} cm')
    print(f'  median  {result.median * 100:9.3f} cm')
    print(f'  std     {result.std * 100:9.3f} cm')
    print(f'  max     {result.max * 100:9.3f} cm')
    print(f'  matched {result.n_matched} of {result.n_estimated} estimated poses '
          f'({result.n_gt} ground-truth poses)')
    if pieces is not None:
        _print_pieces(*pieces)
    try:
        if args.json:
            from mmdslam_ros.evaluation.report import write_results_json

            write_results_json(args.json, {
                'gt': str(args.gt), 'est': str(args.est), 'max_dt_s': args.max_dt,
                'aligned': not args.no_align, **result.summary(),
                'R': result.R, 't': result.t})
            print(f'wrote {args.json}')
        if args.plot:
            from mmdslam_ros.evaluation.report import plot_trajectory

            plot_trajectory(result.gt_positions, result.aligned_positions, args.plot,
                            title='mmdslam eval', ate_m=result.rmse)
            print(f'wrote {args.plot}')
    except (OSError, ValueError) as exc:
        print(f'mmdslam eval: error: {exc}', file=sys.stderr)
        return 1
    return 0


def _print_pieces(pieces: list, pooled: float) -> None:
    print('ATE per ground-truth piece, each aligned on its own (not the protocol\'s ATE):')
    for i, (lo, hi, r) in enumerate(pieces, 1):
        print(f'  piece {i}  {lo:.3f}-{hi:.3f} s  {r.n_matched:5d} frames  '
              f'rmse {r.rmse * 100:8.3f} cm')
    print(f'  pooled  rmse {pooled * 100:8.3f} cm over '
          f'{sum(r.n_matched for _, _, r in pieces)} frames')

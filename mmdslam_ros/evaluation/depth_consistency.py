"""How well a trajectory agrees with the depth images (`mmdslam bench depth-consistency`).

A check of ground truth that is itself estimated (7-Scenes: KinectFusion; ScanNet:
BundleFusion), which ATE takes on trust. For each pair of consecutive frames, frame i's
depth is back-projected, moved into frame i+1 by the trajectory's relative pose, projected
and compared with frame i+1's depth: the median absolute difference (metres) is small
when the relative pose is right, whatever the colour camera shows. A step where the ground
truth scores far worse than an estimate is a step the ground truth got wrong, and the ATE
of the ground truth against itself with such steps taken from the estimate is a floor
that no tracker can beat on that sequence.

Pairs whose depth images are identical (a driver or dataset that repeated the last depth)
are reported apart: their depth says nothing about the motion.

With `--gaps K ...` the same residual is taken over pairs K frames apart (`gap_report`),
where an estimate's slow drift shows and one noisy ground-truth step does not dominate;
each estimate also gets the ratio of its rotation angles over those pairs to the ground
truth's, which exposes a wrong focal length or an unregistered colour camera (angles
come out short by the ratio of the focal lengths).
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mmdslam_ros.camera import Camera
from mmdslam_ros.geometry import rotation_angle_deg, transform_points


def pair_residual(depth_a: np.ndarray, depth_b: np.ndarray, T_ba: np.ndarray, camera: Camera,
                  stride: int = 4) -> float:
    """Median |depth difference| (metres) of frame a's depth seen from frame b.

    Args:
        depth_a, depth_b: [H, W] metres, 0 = invalid.
        T_ba: [4, 4] transform from camera a to camera b.
        stride: pixel stride of the points taken from frame a.

    Returns:
        The median over the points that land on valid depth in b; NaN if none does.
    """
    h, w = depth_a.shape
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    z = depth_a[v, u]
    ok = z > 0
    q = transform_points(T_ba, camera.backproject(np.stack([u[ok], v[ok]], 1), z[ok]))
    q = q[q[:, 2] > 1e-6]
    ub, vb = np.round(camera.project(q)).astype(np.int64).T
    inside = (ub >= 0) & (ub < w) & (vb >= 0) & (vb < h)
    zb = depth_b[vb[inside], ub[inside]]
    seen = zb > 0
    if not np.any(seen):
        return float('nan')
    return float(np.median(np.abs(zb[seen] - q[inside][seen, 2])))


@dataclass
class Consistency:
    """Per-pair depth residuals (metres) of several trajectories over one sequence."""

    repeated: np.ndarray             # [N-1] bool: depth i+1 is identical to depth i
    residuals: dict[str, np.ndarray]  # name -> [N-1] residual of pair (i, i+1)


def consistency(depths: list[np.ndarray], camera: Camera,
                trajectories: dict[str, np.ndarray], stride: int = 4) -> Consistency:
    """Score every consecutive pair of `depths` under each trajectory.

    Args:
        depths: N depth images [H, W] (metres).
        trajectories: name -> [N, 4, 4] camera-to-world poses of the same N frames.
    """
    n = len(depths)
    for name, poses in trajectories.items():
        if len(poses) != n:
            raise ValueError(f'trajectory {name!r} has {len(poses)} poses for {n} frames')
    repeated = np.array([np.array_equal(depths[i], depths[i + 1]) for i in range(n - 1)],
                        dtype=bool)
    residuals = {}
    for name, poses in trajectories.items():
        r = np.empty(n - 1)
        for i in range(n - 1):
            T_ba = np.linalg.inv(poses[i + 1]) @ poses[i]
            r[i] = pair_residual(depths[i], depths[i + 1], T_ba, camera, stride)
        residuals[name] = r
    return Consistency(repeated, residuals)


@dataclass
class GapReport:
    """Depth residuals of pairs `gap` frames apart, per trajectory, and rotation ratios."""

    gap: int
    pairs: np.ndarray                 # [P] first frame of each pair (i, i + gap)
    residuals: dict[str, np.ndarray]  # name -> [P] median depth residual (m)
    angle_ratio: dict[str, float]     # name -> sum(angle * gt angle) / sum(gt angle^2)


def gap_report(depths: list[np.ndarray], camera: Camera, trajectories: dict[str, np.ndarray],
               gap: int, reference: str, every: int = 5, stride: int = 4) -> GapReport:
    """Score pairs (i, i + gap), i = 0, every, ..., under each trajectory.

    Pairs whose two depth images are identical are left out. `angle_ratio` is the
    least-squares slope of each trajectory's relative rotation angles on `reference`'s
    (1 for the reference itself; 0.9 for a tracker that turns 10 % too little).

    Raises:
        ValueError: no pair fits in the sequence (gap >= number of frames) or gap < 1.
    """
    n = len(depths)
    if gap < 1 or gap >= n:
        raise ValueError(f'gap {gap} needs 1 <= gap < {n} (the number of frames)')
    first = np.array([i for i in range(0, n - gap, max(1, every))
                      if not np.array_equal(depths[i], depths[i + gap])], dtype=np.int64)
    residuals, angles = {}, {}
    for name, poses in trajectories.items():
        rel = [np.linalg.inv(poses[i + gap]) @ poses[i] for i in first]
        residuals[name] = np.array([pair_residual(depths[i], depths[i + gap], T, camera,
                                                  stride) for i, T in zip(first, rel)])
        angles[name] = rotation_angle_deg(np.reshape(rel, (-1, 4, 4))[:, :3, :3])
    ref = angles[reference]
    den = float(np.sum(ref * ref))
    ratio = {name: (float(np.sum(a * ref)) / den if den > 0 else float('nan'))
             for name, a in angles.items()}
    return GapReport(gap, first, residuals, ratio)


def worse_steps(c: Consistency, name: str, than: str, margin: float) -> np.ndarray:
    """Pairs i (not repeated) where `name` scores worse than `than` by more than `margin`."""
    a, b = c.residuals[name], c.residuals[than]
    return np.flatnonzero(~c.repeated & (a - b > margin))


def replace_steps(poses: np.ndarray, other: np.ndarray, steps) -> np.ndarray:
    """Return `poses` [N, 4, 4] with the relative motion of each step i -> i+1 in `steps`
    taken from `other` instead; every later pose moves with it."""
    out = np.array(poses, dtype=np.float64, copy=True)
    for i in sorted(int(s) for s in steps):
        moved = out[i] @ np.linalg.inv(other[i]) @ other[i + 1]
        out[i + 1:] = (moved @ np.linalg.inv(out[i + 1]))[None] @ out[i + 1:]
    return out


# --- the bench ---------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the bench's options."""
    parser.add_argument('folder', help='TUM-layout folder with groundtruth.txt')
    parser.add_argument('--est', nargs='*', default=[],
                        help='estimated TUM trajectories of the same frames to compare')
    parser.add_argument('--stride', type=int, default=4, help='pixel stride of the points')
    parser.add_argument('--margin', type=float, default=0.005,
                        help='metres by which the ground truth must score worse than an '
                             'estimate for a step to be counted as a ground-truth error')
    parser.add_argument('--max-frames', type=int, default=0, help='first N frames (0 = all)')
    parser.add_argument('--gaps', type=int, nargs='*', default=[],
                        help='also score pairs this many frames apart (every 5th frame) '
                             'and print each estimate\'s rotation-angle ratio to the '
                             'ground truth over them, e.g. --gaps 10 40 80')


def _poses_at(stamps: np.ndarray, path: str) -> np.ndarray:
    from mmdslam_ros.datasets.tum import interpolate_poses, read_tum_trajectory
    t, T = read_tum_trajectory(Path(path))
    poses = interpolate_poses(t, T, stamps, 0.02)
    if not np.all(np.isfinite(poses)):
        raise ValueError(f'{path}: no pose within 0.02 s of some frames')
    return poses


def run(args: argparse.Namespace) -> int:
    """Print per-trajectory consistency, the ground truth's worst steps and the floor."""
    from mmdslam_ros.datasets.tum import TUMSequence
    from mmdslam_ros.evaluation.ate import ate_rmse
    try:
        seq = TUMSequence(args.folder)
        n = len(seq) if args.max_frames <= 0 else min(args.max_frames, len(seq))
        if seq.gt_poses is None or not np.all(np.isfinite(seq.gt_poses[:n])):
            raise ValueError(f'{args.folder}: every frame needs a ground-truth pose')
        stamps, depths, gt = [], [], []
        for i in range(n):      # depth only: colour would double the memory
            f = seq[i]
            stamps.append(f.stamp)
            depths.append(f.depth)
            gt.append(f.gt_pose)
        stamps = np.array(stamps)
        trajs = {'ground truth': np.array(gt)}
        for path in args.est:
            trajs[path] = _poses_at(stamps, path)
    except (OSError, ValueError) as exc:
        print(f'bench depth-consistency: {exc}', file=sys.stderr)
        return 2
    c = consistency(depths, seq.camera, trajs, args.stride)
    ok = ~c.repeated
    gt = trajs['ground truth']
    steps = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)
    still = int(np.count_nonzero(c.repeated & (steps < 1e-3)))
    print(f'{seq.name}: {n} frames, {int(c.repeated.sum())} pairs with a repeated depth '
          f'image (excluded below; the ground truth moves < 1 mm at {still} of them)')
    for name, r in c.residuals.items():
        print(f'  {name}: median depth residual {1000 * np.nanmedian(r[ok]):.2f} mm over '
              f'{int(ok.sum())} pairs')
    for path in args.est:
        bad = worse_steps(c, 'ground truth', path, args.margin)
        rg, re = c.residuals['ground truth'], c.residuals[path]
        print(f'  ground truth worse than {path} by > {1000 * args.margin:.0f} mm at '
              f'{len(bad)} steps: ' + (', '.join(
                  f'{i}->{i + 1} ({1000 * rg[i]:.1f} vs {1000 * re[i]:.1f} mm, ground truth '
                  f'moves {100 * steps[i]:.1f} cm)'
                  for i in bad) or 'none'))
        if len(bad):
            fixed = replace_steps(gt, trajs[path], bad)
            floor = ate_rmse(stamps, gt, stamps, fixed).rmse
            print(f'  ATE floor from those steps: {100 * floor:.2f} cm (ground truth with '
                  f'them taken from {path}, against the ground truth)')
    for gap in getattr(args, 'gaps', None) or []:
        if not 1 <= gap < n:
            print(f'bench depth-consistency: --gaps {gap} needs 1 <= gap < {n} frames',
                  file=sys.stderr)
            return 2
        g = gap_report(depths, seq.camera, trajs, gap, 'ground truth', stride=args.stride)
        print(f'pairs {gap} frames apart ({len(g.pairs)} pairs):')
        for name, r in g.residuals.items():
            turn = ('' if name == 'ground truth' else
                    f', turns {g.angle_ratio[name]:.3f} x the ground truth\'s angle')
            print(f'  {name}: median depth residual {1000 * np.nanmedian(r):.2f} mm{turn}')
    return 0

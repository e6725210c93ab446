"""Benchmark the loop-closing optimisers: gtsam against the package's own LM (§III-A).

`mmdslam bench graph` (or `python -m mmdslam_ros.evaluation.bench_graph`) builds two
seeded synthetic problems and solves each with both backends from the same start:

- pose graph: keyframes on a looped path with biased, noisy odometry edges,
  covisibility edges between near neighbours and loop edges at the closure;
- global BA (eq. 7, LM of eq. 8): keyframes on a circle looking at a textured wall,
  RGB-D point observations (eq. 2: u, v and the virtual right coordinate) with 2 %
  outliers under the Huber kernel of local BA, first keyframe fixed. gtsam solves it as
  GenericStereoFactor3D (the same residual) with its Huber m-estimator. Lines (eqs. 3-6)
  have no gtsam factor, so the comparison uses points; the package's global BA adds the
  line terms to the same solver.

Both final costs are evaluated with the package's own cost function, so the columns
compare like with like. Timings vary with machine load: rerun on a quiet machine.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from mmdslam_ros.geometry import se3_exp, se3_inverse
from mmdslam_ros.tracking import factors
from mmdslam_ros.tracking.optimizer import LandmarkGroup, bundle_adjust
from mmdslam_ros.tracking.pose_graph import (
    PoseGraph,
    graph_cost,
    isotropic_info,
    optimize_pose_graph,
)
from mmdslam_ros.tracking.robust import CHI2_95, robust_cost

FX = FY = 400.0
CX, CY = 320.0, 240.0
BF = 40.0


def looped_pose_graph(n: int, seed: int = 0) -> tuple[np.ndarray, PoseGraph]:
    """Return (true T_wc [n, 4, 4], graph) of a drifting loop that is closed at the end."""
    rng = np.random.default_rng(seed)
    a = 2 * np.pi * np.arange(n) / n
    gt = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        gt[k] = se3_exp(np.r_[0, 0, 0, 0, 0, a[k]])
        gt[k, :3, 3] = [3 * np.cos(a[k]), 3 * np.sin(a[k]), 0.2 * np.sin(3 * a[k])]
    bias = se3_exp(np.r_[0.002, 0.0, 0.001, 0.0, 0.0, 0.002])
    ei, ej, Z = [], [], []
    for gap in (1, 2, 3):   # odometry and covisibility with near neighbours, drifting
        for k in range(n - gap):
            noise = se3_exp(rng.normal(0, [0.003] * 3 + [0.002] * 3))
            Z.append(se3_inverse(gt[k]) @ gt[k + gap] @ noise @
                     np.linalg.matrix_power(bias, gap))
            ei.append(k)
            ej.append(k + gap)
    for k in range(0, 10):  # the closure: the last keyframes see the first ones again
        ei.append(n - 1 - k)
        ej.append(k)
        Z.append(se3_inverse(gt[n - 1 - k]) @ gt[k])
    est = [gt[0]]
    for k in range(n - 1):
        est.append(est[-1] @ Z[k])
    fixed = np.zeros(n, bool)
    fixed[0] = True
    return gt, PoseGraph(np.array(est), ei, ej, np.array(Z), isotropic_info(len(ei)), fixed)


def global_ba_problem(n_kf: int, n_points: int, obs_per_point: int = 8, seed: int = 0
                      ) -> dict:
    """Return a seeded RGB-D BA problem: true and start values, observations, indices."""
    rng = np.random.default_rng(seed)
    a = 2 * np.pi * np.arange(n_kf) / n_kf
    T_wc = np.tile(np.eye(4), (n_kf, 1, 1))
    for k in range(n_kf):
        # Optical axis (camera z) points outwards along the radius, y down.
        z = np.array([np.cos(a[k]), np.sin(a[k]), 0.0])
        y = np.array([0.0, 0.0, -1.0])
        T_wc[k, :3, :3] = np.column_stack([np.cross(y, z), y, z])
        T_wc[k, :3, 3] = 1.0 * z
    b = rng.uniform(0, 2 * np.pi, n_points)
    P = np.column_stack([3.5 * np.cos(b), 3.5 * np.sin(b), rng.uniform(-1.0, 1.0, n_points)])
    # Each point is seen by the keyframes nearest to it in heading.
    near = np.rint(b / (2 * np.pi) * n_kf).astype(int)[:, None] + \
        np.arange(obs_per_point)[None] - obs_per_point // 2
    k_idx = (near % n_kf).ravel()
    p_idx = np.repeat(np.arange(n_points), obs_per_point)
    T_cw = np.array([se3_inverse(T) for T in T_wc])
    Xc = np.einsum('nij,nj->ni', T_cw[k_idx, :3, :3], P[p_idx]) + T_cw[k_idx, :3, 3]
    keep = Xc[:, 2] > 0.5
    k_idx, p_idx, Xc = k_idx[keep], p_idx[keep], Xc[keep]
    u = FX * Xc[:, 0] / Xc[:, 2] + CX
    v = FY * Xc[:, 1] / Xc[:, 2] + CY
    obs = np.column_stack([u, v, u - BF / Xc[:, 2]]) + rng.normal(0, 0.7, (len(u), 3))
    outlier = rng.random(len(u)) < 0.02
    obs[outlier] += rng.normal(0, 30.0, (int(outlier.sum()), 3))
    # Start: drifted poses (a random walk) and points off by a few centimetres.
    start = T_wc.copy()
    walk = np.eye(4)
    for k in range(1, n_kf):
        walk = walk @ se3_exp(rng.normal(0, [0.002] * 3 + [0.001] * 3))
        start[k] = walk @ T_wc[k]
    return {'T_wc': T_wc, 'P': P, 'start_T_wc': start,
            'start_P': P + rng.normal(0, 0.02, P.shape), 'obs': obs, 'k': k_idx, 'p': p_idx}


def own_ba_cost(problem: dict, T_wc: np.ndarray, P: np.ndarray) -> float:
    """Return the package's Huber cost of the BA problem at poses T_wc and points P."""
    block = _rgbd_block(problem)
    T_cw = np.array([se3_inverse(T) for T in T_wc])
    r = block.evaluate(T_cw, P)[0]
    chi2 = block.info * np.einsum('nm,nm->n', r, r)
    return float(robust_cost(chi2, block.huber_delta).sum())


def _rgbd_block(problem: dict):
    return factors.point_rgbd_block(problem['obs'], FX, FY, CX, CY, BF, info=1.0,
                                    pose_idx=problem['k'], lm_idx=problem['p'], group=0)


def solve_ba_own(problem: dict, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Solve with `optimizer.bundle_adjust` (LM + Schur); return T_wc, P."""
    T_cw = np.array([se3_inverse(T) for T in problem['start_T_wc']])
    fixed = np.zeros(len(T_cw), bool)
    fixed[0] = True
    res = bundle_adjust(T_cw, fixed, [LandmarkGroup(problem['start_P'])],
                        [_rgbd_block(problem)], iterations=iterations)
    return np.array([se3_inverse(T) for T in res.poses_cw]), res.landmark_groups[0].values


def solve_ba_gtsam(problem: dict, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Solve with gtsam's LM on GenericStereoFactor3D + Huber; return T_wc, P."""
    import gtsam  # noqa: PLC0415 - optional dependency of this benchmark

    K = gtsam.Cal3_S2Stereo(FX, FY, 0.0, CX, CY, BF / FX)
    base = gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
    noise = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(float(np.sqrt(CHI2_95[3]))), base)
    fg = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    n_kf = len(problem['start_T_wc'])
    X = gtsam.symbol_shorthand.X
    L = gtsam.symbol_shorthand.L
    for k, T in enumerate(problem['start_T_wc']):
        values.insert(X(k), gtsam.Pose3(T))
    for i, p in enumerate(problem['start_P']):
        values.insert(L(i), gtsam.Point3(*p))
    for (u, v, ur), k, i in zip(problem['obs'], problem['k'], problem['p']):
        fg.add(gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(u, ur, v), noise, X(int(k)),
                                           L(int(i)), K))
    fg.add(gtsam.NonlinearEqualityPose3(X(0), gtsam.Pose3(problem['start_T_wc'][0])))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)
    result = gtsam.LevenbergMarquardtOptimizer(fg, values, params).optimize()
    T_wc = np.array([result.atPose3(X(k)).matrix() for k in range(n_kf)])
    P = np.array([result.atPoint3(L(i)) for i in range(len(problem['start_P']))])
    return T_wc, P


def _position_rmse(T_wc: np.ndarray, gt: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((T_wc[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1))))


def bench(n_graph: int, n_kf: int, n_points: int, iterations: int, seed: int = 0) -> list:
    """Return table rows (problem, backend, time s, initial cost, final cost, error m)."""
    rows = []
    gt, graph = looped_pose_graph(n_graph, seed)
    for backend in ('gtsam', 'lm'):
        T, rep = optimize_pose_graph(graph, backend, iterations)
        rows.append((f'pose graph, {n_graph} keyframes, {len(graph.edge_i)} edges', backend,
                     rep['time_ms'] / 1e3, graph_cost(graph), rep['final_cost'],
                     _position_rmse(T, gt)))
    problem = global_ba_problem(n_kf, n_points, seed=seed)
    c0 = own_ba_cost(problem, problem['start_T_wc'], problem['start_P'])
    name = f'global BA, {n_kf} keyframes, {n_points} points, {len(problem["k"])} obs'
    for backend, solve in (('gtsam', solve_ba_gtsam), ('lm', solve_ba_own)):
        t0 = time.perf_counter()
        T, P = solve(problem, iterations)
        dt = time.perf_counter() - t0
        rows.append((name, backend, dt, c0, own_ba_cost(problem, T, P),
                     _position_rmse(T, problem['T_wc'])))
    return rows


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the benchmark's options."""
    parser.add_argument('--graph-keyframes', type=int, default=500)
    parser.add_argument('--keyframes', type=int, default=200, help='global BA keyframes')
    parser.add_argument('--points', type=int, default=10000, help='global BA points')
    parser.add_argument('--iterations', type=int, default=10, help='LM iterations')
    parser.add_argument('--seed', type=int, default=0)


def run(args: argparse.Namespace) -> int:
    """Print the table (markdown) of both problems and both backends."""
    for name, value, low in (('--graph-keyframes', args.graph_keyframes, 20),
                             ('--keyframes', args.keyframes, 10),
                             ('--points', args.points, 100), ('--iterations', args.iterations, 1)):
        if value < low:
            print(f'{name} must be >= {low}, got {value}', file=sys.stderr)
            return 2
    try:
        import gtsam  # noqa: F401, PLC0415
    except ImportError:
        print('gtsam is not installed (pip install gtsam): nothing to compare', file=sys.stderr)
        return 2
    rows = bench(args.graph_keyframes, args.keyframes, args.points, args.iterations, args.seed)
    print('| problem | backend | time (s) | initial cost | final cost | position RMSE (m) |')
    print('|---|---|---|---|---|---|')
    for name, backend, dt, c0, c1, err in rows:
        print(f'| {name} | {backend} | {dt:.3f} | {c0:.6g} | {c1:.6g} | {err:.4f} |')
    return 0


def main(argv=None) -> int:
    """Run the benchmark as a script."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())

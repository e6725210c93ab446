"""SE(3) pose-graph optimisation of all keyframes after a loop (paper §III-A, loop step).

A loop constraint disagrees with the accumulated odometry; the pose graph spreads that
disagreement over every keyframe before the global BA of eq. 7 refines the map. Nodes
are keyframe poses T_wc; an edge (i, j, Z_ij, Ω) asks T_wi⁻¹ T_wj = Z_ij with the
error e = Log(Z_ij⁻¹ T_wi⁻¹ T_wj) (twist [ρ, φ], as `geometry.se3_log`) and cost
½ Σ eᵀ Ω e. Two solvers minimise it:

- `lm`: the package's own Levenberg–Marquardt with right perturbations
  T ← T Exp(δ), analytic Jacobians (J_r⁻¹ to first order) and a sparse direct solve
  of the damped normal equations (SuperLU);
- `gtsam`: GTSAM's BetweenFactorPose3 graph with its LM (C++).

`python -m mmdslam_ros.evaluation.bench_graph` measures both on the same problems; the
faster one at equal cost is the default (`BAConfig.pose_graph_backend`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from mmdslam_ros.geometry import skew, so3_log

BACKENDS = ('gtsam', 'lm')


@dataclass
class PoseGraph:
    """Keyframe poses and the relative-pose edges between them."""

    T_wc: np.ndarray      # [K, 4, 4] initial camera-to-world poses
    edge_i: np.ndarray    # [E] int, first pose of each edge
    edge_j: np.ndarray    # [E] int, second pose
    Z: np.ndarray         # [E, 4, 4] measured T_wi⁻¹ T_wj
    info: np.ndarray      # [E, 6, 6] information of the twist error [ρ, φ]
    fixed: np.ndarray     # [K] bool, poses held constant (at least one: the gauge)

    def __post_init__(self):
        self.T_wc = np.asarray(self.T_wc, dtype=np.float64)
        self.edge_i = np.asarray(self.edge_i, dtype=np.int64).reshape(-1)
        self.edge_j = np.asarray(self.edge_j, dtype=np.int64).reshape(-1)
        self.Z = np.asarray(self.Z, dtype=np.float64).reshape(-1, 4, 4)
        self.info = np.asarray(self.info, dtype=np.float64).reshape(-1, 6, 6)
        self.fixed = np.asarray(self.fixed, dtype=bool).reshape(-1)
        K, E = len(self.T_wc), len(self.edge_i)
        if self.T_wc.shape != (K, 4, 4) or self.fixed.shape != (K,):
            raise ValueError(f'pose graph: T_wc must be [K, 4, 4] and fixed [K], got '
                             f'{self.T_wc.shape} and {self.fixed.shape}')
        if not (len(self.edge_j) == len(self.Z) == len(self.info) == E):
            raise ValueError('pose graph: edge_i, edge_j, Z and info differ in length')
        if E and (min(self.edge_i.min(), self.edge_j.min()) < 0
                  or max(self.edge_i.max(), self.edge_j.max()) >= K):
            raise ValueError(f'pose graph: an edge refers to a pose outside [0, {K})')
        if not self.fixed.any():
            raise ValueError('pose graph: fix at least one pose (the gauge)')
        if not (np.isfinite(self.T_wc).all() and np.isfinite(self.Z).all()
                and np.isfinite(self.info).all()):
            raise ValueError('pose graph: poses, measurements and information must be finite')


def isotropic_info(n: int, sigma_t: float = 0.01, sigma_r: float = 0.01,
                   weight: np.ndarray | float = 1.0) -> np.ndarray:
    """Return information matrices [n, 6, 6] diag(1/σ_t² I, 1/σ_r² I) times `weight`."""
    base = np.diag([sigma_t ** -2] * 3 + [sigma_r ** -2] * 3)
    return np.broadcast_to(np.asarray(weight, dtype=np.float64), (n,))[:, None, None] * base


# ---------------------------------------------------------------- batched SE(3) algebra

def _so3_log_batch(R: np.ndarray) -> np.ndarray:
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]],
                 axis=1)
    cos = np.clip((np.einsum('nii->n', R) - 1.0) / 2.0, -1.0, 1.0)
    sin2 = np.linalg.norm(w, axis=1)  # = 2 sin(theta)
    theta = np.arctan2(0.5 * sin2, cos)
    scale = np.where(theta < 1e-8, 0.5, theta / np.maximum(sin2, 1e-300))
    phi = w * scale[:, None]
    near_pi = np.flatnonzero(np.pi - theta < 1e-3)
    for n in near_pi:  # rare: the closed form loses the axis there
        phi[n] = so3_log(R[n])
    return phi


def _left_jacobian_inv_batch(phi: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(phi, axis=1)
    K = skew(phi)
    KK = K @ K
    small = theta < 1e-6
    th = np.where(small, 1.0, theta)
    c = np.where(small, 1.0 / 12.0,
                 (1.0 / th ** 2) - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th)))
    return np.eye(3) - 0.5 * K + c[:, None, None] * KK


def _left_jacobian_batch(phi: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(phi, axis=1)
    K = skew(phi)
    small = theta < 1e-8
    th = np.where(small, 1.0, theta)
    a = np.where(small, 0.5, (1 - np.cos(th)) / th ** 2)
    b = np.where(small, 1.0 / 6.0, (th - np.sin(th)) / th ** 3)
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def se3_log_batch(T: np.ndarray) -> np.ndarray:
    """Return twists [N, 6] ([ρ, φ]) of transforms [N, 4, 4]."""
    phi = _so3_log_batch(T[:, :3, :3])
    rho = np.einsum('nij,nj->ni', _left_jacobian_inv_batch(phi), T[:, :3, 3])
    return np.concatenate([rho, phi], axis=1)


def se3_exp_batch(xi: np.ndarray) -> np.ndarray:
    """Return transforms [N, 4, 4] of twists [N, 6] ([ρ, φ])."""
    phi = xi[:, 3:]
    theta = np.linalg.norm(phi, axis=1)
    K = skew(phi)
    small = theta < 1e-8
    th = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(th) / th)
    b = np.where(small, 0.5, (1 - np.cos(th)) / th ** 2)
    T = np.tile(np.eye(4), (len(xi), 1, 1))
    T[:, :3, :3] = np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)
    T[:, :3, 3] = np.einsum('nij,nj->ni', _left_jacobian_batch(phi), xi[:, :3])
    return T


def _inverse_batch(T: np.ndarray) -> np.ndarray:
    out = np.tile(np.eye(4), (len(T), 1, 1))
    Rt = T[:, :3, :3].transpose(0, 2, 1)
    out[:, :3, :3] = Rt
    out[:, :3, 3] = -np.einsum('nij,nj->ni', Rt, T[:, :3, 3])
    return out


def _adjoint_batch(T: np.ndarray) -> np.ndarray:
    """Return Ad(T) [N, 6, 6] for twists ordered [ρ, φ]."""
    R, t = T[:, :3, :3], T[:, :3, 3]
    A = np.zeros((len(T), 6, 6))
    A[:, :3, :3] = R
    A[:, 3:, 3:] = R
    A[:, :3, 3:] = skew(t) @ R
    return A


def edge_errors(graph: PoseGraph, T_wc: np.ndarray | None = None) -> np.ndarray:
    """Return the twist errors [E, 6] of every edge at poses `T_wc` (default: the graph's)."""
    T = graph.T_wc if T_wc is None else T_wc
    Ti, Tj = T[graph.edge_i], T[graph.edge_j]
    E = _inverse_batch(graph.Z) @ _inverse_batch(Ti) @ Tj
    return se3_log_batch(E)


def graph_cost(graph: PoseGraph, T_wc: np.ndarray | None = None) -> float:
    """Return ½ Σ eᵀ Ω e at poses `T_wc` (the common yardstick of both backends)."""
    e = edge_errors(graph, T_wc)
    return 0.5 * float(np.einsum('ni,nij,nj->', e, graph.info, e))


# ------------------------------------------------------------------------- own LM

def _linear_system(graph: PoseGraph, T: np.ndarray, col: np.ndarray, n_free: int):
    Ti, Tj = T[graph.edge_i], T[graph.edge_j]
    e = se3_log_batch(_inverse_batch(graph.Z) @ _inverse_batch(Ti) @ Tj)
    # J_r⁻¹(e) ≈ I + ½ ad(e): exact to first order in the (small) edge error.
    ad = np.zeros((len(e), 6, 6))
    ad[:, :3, :3] = skew(e[:, 3:])
    ad[:, 3:, 3:] = ad[:, :3, :3]
    ad[:, :3, 3:] = skew(e[:, :3])
    Jr_inv = np.eye(6) + 0.5 * ad
    Jj = Jr_inv
    Ji = -Jr_inv @ _adjoint_batch(_inverse_batch(Tj) @ Ti)
    Om = graph.info
    g = np.zeros(6 * n_free)
    rows, cols, vals = [], [], []
    for a_idx, Ja in ((graph.edge_i, Ji), (graph.edge_j, Jj)):
        ca = col[a_idx]
        ok = ca >= 0
        JaT_Om = Ja.transpose(0, 2, 1) @ Om
        np.add.at(g.reshape(-1, 6), ca[ok], np.einsum('nij,nj->ni', JaT_Om[ok], e[ok]))
        for b_idx, Jb in ((graph.edge_i, Ji), (graph.edge_j, Jj)):
            cb = col[b_idx]
            both = ok & (cb >= 0)
            blk = JaT_Om[both] @ Jb[both]
            r = (6 * ca[both])[:, None, None] + np.arange(6)[None, :, None]
            c = (6 * cb[both])[:, None, None] + np.arange(6)[None, None, :]
            rows.append(np.broadcast_to(r, blk.shape).ravel())
            cols.append(np.broadcast_to(c, blk.shape).ravel())
            vals.append(blk.ravel())
    H = scipy.sparse.coo_matrix((np.concatenate(vals), (np.concatenate(rows),
                                                        np.concatenate(cols))),
                                shape=(6 * n_free, 6 * n_free)).tocsc()
    return H, g


def _optimize_lm(graph: PoseGraph, iterations: int) -> tuple[np.ndarray, int]:
    free = np.flatnonzero(~graph.fixed)
    col = np.full(len(graph.T_wc), -1)
    col[free] = np.arange(len(free))
    T = graph.T_wc.copy()
    cost = graph_cost(graph, T)
    lam, nu, its = 1e-4, 2.0, 0
    H, g = _linear_system(graph, T, col, len(free))
    for _ in range(iterations):
        its += 1
        diag = H.diagonal()
        accepted = False
        for _ in range(10):
            A = H + scipy.sparse.diags(lam * np.maximum(diag, 1e-9))
            step = scipy.sparse.linalg.spsolve(A.tocsc(), -g)
            if not np.isfinite(step).all():
                lam *= nu
                nu *= 2.0
                continue
            T_new = T.copy()
            T_new[free] = T[free] @ se3_exp_batch(step.reshape(-1, 6))
            new_cost = graph_cost(graph, T_new)
            if new_cost < cost:
                decrease = cost - new_cost
                T, cost = T_new, new_cost
                lam, nu, accepted = max(lam / 3.0, 1e-12), 2.0, True
                break
            lam *= nu
            nu *= 2.0
        if not accepted or decrease <= 1e-10 * max(cost, 1e-300) or \
                np.abs(step).max() < 1e-10:
            break
        H, g = _linear_system(graph, T, col, len(free))
    return T, its


# -------------------------------------------------------------------------- gtsam

def _optimize_gtsam(graph: PoseGraph, iterations: int) -> tuple[np.ndarray, int]:
    import gtsam  # noqa: PLC0415 - optional backend, imported where used

    fg = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, T in enumerate(graph.T_wc):
        values.insert(k, gtsam.Pose3(T))
    # GTSAM orders Pose3 tangents [φ, ρ]; ours are [ρ, φ].
    perm = np.r_[3:6, 0:3]
    for i, j, Z, Om in zip(graph.edge_i, graph.edge_j, graph.Z, graph.info):
        noise = gtsam.noiseModel.Gaussian.Information(Om[np.ix_(perm, perm)])
        fg.add(gtsam.BetweenFactorPose3(int(i), int(j), gtsam.Pose3(Z), noise))
    for k in np.flatnonzero(graph.fixed):
        fg.add(gtsam.NonlinearEqualityPose3(int(k), gtsam.Pose3(graph.T_wc[k])))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(int(iterations))
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    opt = gtsam.LevenbergMarquardtOptimizer(fg, values, params)
    result = opt.optimize()
    T = np.array([result.atPose3(k).matrix() for k in range(len(graph.T_wc))])
    return T, int(opt.iterations())


def optimize_pose_graph(graph: PoseGraph, backend: str = 'gtsam', iterations: int = 20
                        ) -> tuple[np.ndarray, dict]:
    """Minimise the pose-graph cost; fixed poses stay where they are.

    Args:
        graph: poses, edges and the fixed mask.
        backend: 'gtsam' or 'lm' (see the module docstring).
        iterations: maximum LM iterations.

    Returns:
        (T_wc [K, 4, 4], report {backend, initial_cost, final_cost, iterations, time_ms}).
    """
    if backend not in BACKENDS:
        raise ValueError(f'unknown pose-graph backend {backend!r}; choose one of {BACKENDS}')
    t0 = time.perf_counter()
    initial = graph_cost(graph)
    if len(graph.edge_i) == 0 or graph.fixed.all():
        T, its = graph.T_wc.copy(), 0
    elif backend == 'gtsam':
        T, its = _optimize_gtsam(graph, iterations)
    else:
        T, its = _optimize_lm(graph, iterations)
    ms = 1e3 * (time.perf_counter() - t0)
    final = graph_cost(graph, T)
    if not np.isfinite(T).all() or final > initial:
        T, final = graph.T_wc.copy(), initial  # never hand back a worse graph
    return T, {'backend': backend, 'initial_cost': initial, 'final_cost': final,
               'iterations': its, 'time_ms': ms}

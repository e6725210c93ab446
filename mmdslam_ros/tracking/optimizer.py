"""Levenberg–Marquardt pose optimisation and bundle adjustment (paper §III-A, eqs. 7–8).

The solver is generic: it sees parameter blocks (SE(3) poses T_cw, groups of landmarks of
dimension d) and residual blocks that return residuals and analytic Jacobians; it knows
nothing of points or lines (those live in `factors`). Each step solves the augmented
normal equations (J^T Σ^-1 J + λI) Δ = −J^T Σ^-1 ε (eq. 8) with the Huber kernel applied by
iteratively reweighted least squares. Poses move by a left perturbation
T_cw <- se3_exp(δ) @ T_cw, δ = [ρ, φ].

Bundle adjustment eliminates the landmarks with a Schur complement: every residual ties
one pose to at most one landmark, so the landmark block of the Hessian is block-diagonal
and is inverted as a stack of d×d matrices; the reduced camera system is dense (local BA
has a few tens of keyframes) and is solved by Cholesky. The landmarks' terms of it are
summed over pairs of observations that share a landmark (`_Coupling`), and the
per-observation blocks come from C++ kernels where they build (`native`; numpy otherwise).
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.linalg
import scipy.sparse

from mmdslam_ros.geometry import se3_exp
from mmdslam_ros.tracking import native
from mmdslam_ros.tracking.robust import huber_weights, robust_cost

# The evaluate callable of a residual block:
# (poses_cw [K, 4, 4], landmarks [L, d] or None) -> (r [N, m], J_pose [N, m, 6], J_lm [N, m, d]
# or None), one row per observation of the block, in the order of pose_idx / lm_idx.
Evaluate = Callable[[np.ndarray, 'np.ndarray | None'], tuple]

_MAX_TRIES = 10  # damping increases tried per iteration before declaring convergence
_STEP_TOL = 1e-10  # stop when the update's largest entry is below this (m or rad)
_COST_TOL = 1e-12  # stop when an accepted step lowers the cost by less than this fraction
# Pose-only fits stop earlier: a step of 10 um / 10 urad, or a relative cost
# decrease of 1e-5, is far below the pose noise and another linearisation buys nothing.
_POSE_STEP_TOL = 1e-5
_POSE_COST_TOL = 1e-5
_DENSE_W_MAX = 3_000_000  # entries of W above which the sparse form is faster (measured)
# Landmark-sharing observation pairs up to which the Schur complement is summed pair by pair
# (`_Coupling`); beyond (global BA: landmarks seen by tens of keyframes) the pair products
# would take hundreds of MB, and the sparse products of W are used instead.
_MAX_PAIRS = 400_000


@dataclass
class LandmarkGroup:
    """Landmarks of one kind optimised together: points [L, 3], lines as [P, Q] [L, 6]."""

    values: np.ndarray  # [L, d] landmark parameters
    fixed: np.ndarray | None = None  # [L] bool, True keeps that landmark constant

    def __post_init__(self):
        self.values = np.array(self.values, dtype=np.float64)
        if self.values.ndim != 2:
            raise ValueError(f'LandmarkGroup.values must be [L, d], got {self.values.shape}')
        n = len(self.values)
        self.fixed = (np.zeros(n, bool) if self.fixed is None
                      else np.asarray(self.fixed, dtype=bool).copy())
        if self.fixed.shape != (n,):
            raise ValueError(f'LandmarkGroup.fixed must be [{n}], got {self.fixed.shape}')


@dataclass
class ResidualBlock:
    """N observations of one residual type, each tying one pose to at most one landmark."""

    evaluate: Evaluate  # see `Evaluate` above
    pose_idx: np.ndarray  # [N] int, the pose each observation constrains
    info: np.ndarray  # [N] scalar information 1/σ² of each observation
    chi2_threshold: float  # an observation with info·‖r‖² above this is an outlier
    huber_delta: float | None = None  # Huber threshold on √χ²; None: √chi2_threshold
    lm_idx: np.ndarray | None = None  # [N] int into the landmark group; None: pose only
    group: int = 0  # index of the landmark group lm_idx refers to (bundle_adjust)
    active: np.ndarray | None = None  # [N] bool, observations to use; None: all
    name: str = 'block'  # used in messages

    def __post_init__(self):
        self.pose_idx = np.asarray(self.pose_idx, dtype=np.int64).reshape(-1)
        n = len(self.pose_idx)
        self.info = np.broadcast_to(np.asarray(self.info, dtype=np.float64), (n,)).copy()
        if self.huber_delta is None:
            self.huber_delta = float(np.sqrt(self.chi2_threshold))
        if self.lm_idx is not None:
            self.lm_idx = np.asarray(self.lm_idx, dtype=np.int64).reshape(-1)
            if len(self.lm_idx) != n:
                raise ValueError(f'{self.name}: lm_idx has {len(self.lm_idx)} entries, '
                                 f'pose_idx {n}')
        self.active = (np.ones(n, bool) if self.active is None
                       else np.asarray(self.active, dtype=bool).copy())
        if self.active.shape != (n,):
            raise ValueError(f'{self.name}: active must be [{n}], got {self.active.shape}')
        if np.any(~np.isfinite(self.info)) or np.any(self.info < 0):
            raise ValueError(f'{self.name}: info must be finite and non-negative')

    def __len__(self) -> int:
        return len(self.pose_idx)


@dataclass
class PoseResult:
    """Outcome of `optimize_pose`."""

    T_cw: np.ndarray  # [4, 4] optimised world-to-camera pose
    inliers: list  # per block, [N] bool: active and χ² within threshold at T_cw
    chi2: list  # per block, [N] float: info·‖r‖² at T_cw (inf where not finite)
    n_iterations: int  # LM iterations over all rounds
    final_cost: float  # cost of the last round's observations at T_cw


@dataclass
class BAResult:
    """Outcome of `bundle_adjust`."""

    poses_cw: np.ndarray  # [K, 4, 4] optimised world-to-camera poses
    landmark_groups: list  # updated copies of the input LandmarkGroups
    inliers: list  # per block, [N] bool: active and χ² within threshold after the run
    chi2: list  # per block, [N] float after the run
    cost_history: list  # cost at the start and after every accepted step (non-increasing)
    n_iterations: int  # LM iterations run
    time_s: float  # wall time of the optimisation
    names: list = field(default_factory=list)  # per block, its name


@dataclass
class NormalEquations:
    """Normal equations of a BA problem in block form (only free parameters appear).

    H = [[Hpp, W], [Wᵀ, Hll]] with Hpp block-diagonal over poses and Hll block-diagonal
    over landmarks of each group; g = Jᵀ Σ^-1 ε.
    """

    Hpp: np.ndarray  # [Kf, 6, 6] pose blocks
    gp: np.ndarray  # [Kf, 6]
    Hll: list = field(default_factory=list)  # per group [Lf, d, d]
    gl: list = field(default_factory=list)  # per group [Lf, d]
    # per group [6·Kf, d·Lf] pose-landmark block row (row 6k+i, column d·l+j), or None
    # where `coupling` holds that block row as per-observation blocks instead
    W: list = field(default_factory=list)
    # per group None or (_Coupling, B [n, 6, d]): W as the sum of one 6×d block per
    # observation, B_o = J_pose,oᵀ Σ⁻¹ J_lm,o, at pose kp_o and landmark kl_o
    coupling: list = field(default_factory=list)

    def w_matrix(self, group: int):
        """Return the pose-landmark block row W of a group as a matrix (sparse or dense)."""
        if self.W[group] is not None:
            return self.W[group]
        structure, B = self.coupling[group]
        return _sparse_w(([structure.kp], [structure.kl], [B]), len(self.Hpp),
                         len(self.gl[group]), B.shape[2])

    def max_diagonal(self) -> float:
        """Return the largest diagonal entry of H (sets the scale of the damping)."""
        diags = [np.einsum('kii->ki', self.Hpp).ravel()]
        diags += [np.einsum('lii->li', h).ravel() for h in self.Hll]
        values = np.concatenate(diags)
        return float(values.max()) if values.size else 0.0


def _summing_operator(rows: np.ndarray, cols: np.ndarray, shape) -> scipy.sparse.csr_matrix:
    """Return the 0/1 matrix that adds observation cols into parameter rows.

    Multiplying it with per-observation blocks [N, ...] sums them per parameter without a
    Python loop or np.add.at; it is built once per problem and reused every iteration.
    """
    return scipy.sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=shape)


class _LazySum:
    """A `_summing_operator` built at its first product: the C++ kernels never use most of
    them, and building them all cost a sixth of a local BA."""

    def __init__(self, rows: np.ndarray, cols: np.ndarray, shape):
        self._args = (rows, cols, shape)
        self._op = None

    def __matmul__(self, x):
        if self._op is None:
            self._op = _summing_operator(*self._args)
        return self._op @ x


class _Coupling:
    """The observations tying free poses to free landmarks of one group, as Schur needs them.

    Eliminating landmark l adds −B_o H_ll⁻¹ B_o'ᵀ to the reduced camera system at poses
    (kp_o, kp_o') for every pair of its observations o, o' (W sums one B_o per
    observation, and the product is bilinear). A landmark is seen by a few keyframes, so
    summing over these pairs costs far less than building the dense [6·Kf, d·Lf] W (mostly
    zeros) and multiplying with it. The C++ kernel walks the pairs landmark by landmark;
    the numpy reference lists them all, so it serves problems up to _MAX_PAIRS pairs.
    """

    def __init__(self, kp: np.ndarray, kl: np.ndarray, Kf: int, Lf: int):
        n = len(kp)
        self.kp, self.kl, self.Kf = kp, kl, Kf
        obs = np.arange(n)
        self.to_pose = _LazySum(kp, obs, (Kf, n))
        self.to_lm = _LazySum(kl, obs, (Lf, n))
        # Observations grouped by landmark: those of l are order[start[l]:start[l + 1]].
        self.order = np.argsort(kl, kind='stable')
        self.start = np.searchsorted(kl[self.order], np.arange(Lf + 1))
        self.counts = np.diff(self.start)
        self._pairs = None

    def n_pairs(self) -> int:
        """Return how many ordered observation pairs share a landmark."""
        return int(np.sum(self.counts.astype(np.int64) ** 2))

    def pairs(self) -> tuple:
        """Return (first [P], second [P], summing operator [Kf², P]) of all ordered pairs."""
        if self._pairs is None:
            counts = self.counts[self.counts > 0]
            starts = self.start[:-1][self.counts > 0]
            run_len = np.repeat(counts, counts)              # per grouped observation
            first = np.repeat(np.arange(len(self.kp)), run_len)
            within = np.arange(len(first)) - np.repeat(np.cumsum(run_len) - run_len, run_len)
            second = np.repeat(np.repeat(starts, counts), run_len) + within
            first, second = self.order[first], self.order[second]
            Kf = self.Kf
            op = _summing_operator(self.kp[first] * Kf + self.kp[second],
                                   np.arange(len(first)), (Kf * Kf, len(first)))
            self._pairs = (first, second, op)
        return self._pairs

    def schur_update(self, S: np.ndarray, b: np.ndarray, B: np.ndarray, Hinv: np.ndarray,
                     gl: np.ndarray) -> None:
        """S [6·Kf, 6·Kf] −= Σ_pairs B_o H⁻¹ B_o'ᵀ and b [6·Kf] += Σ_o B_o H⁻¹ g_l."""
        if native.is_available():
            native.schur_update(S, b, B, self.kp, self.start, self.order, Hinv, gl)
            return
        first, second, op = self.pairs()
        Kf = self.Kf
        Y = np.matmul(B, Hinv[self.kl])                      # [n, 6, d]
        prods = np.matmul(Y[first], B[second].transpose(0, 2, 1))
        S -= ((op @ prods.reshape(-1, 36)).reshape(Kf, Kf, 6, 6).transpose(0, 2, 1, 3)
              .reshape(6 * Kf, 6 * Kf))
        b += (self.to_pose @ np.matmul(Y, gl[self.kl][:, :, None])[:, :, 0]).reshape(-1)

    def wt_times(self, B: np.ndarray, dp: np.ndarray) -> np.ndarray:
        """Return Wᵀ Δ_poses [Lf, d]."""
        return self.to_lm @ np.matmul(B.transpose(0, 2, 1), dp[self.kp][:, :, None])[:, :, 0]


@dataclass
class _Linearization:
    r: np.ndarray  # [N, m]
    J_pose: np.ndarray  # [N, m, 6]
    J_lm: np.ndarray | None  # [N, m, d]
    chi2: np.ndarray  # [N], inf where the block returned non-finite values


def _linearize(block: ResidualBlock, poses: np.ndarray, landmarks) -> _Linearization:
    """Evaluate one block, checking shapes and zeroing non-finite rows (χ² = inf)."""
    out = block.evaluate(poses, landmarks)
    r, J_pose, J_lm = (np.asarray(a, dtype=np.float64) if a is not None else None
                       for a in out)
    n = len(block)
    if r.ndim == 1:
        r = r[:, None]
        J_pose = J_pose.reshape(n, 1, 6)
        J_lm = None if J_lm is None else J_lm.reshape(n, 1, -1)
    m = r.shape[1]
    if r.shape[0] != n or J_pose.shape != (n, m, 6):
        raise ValueError(f'{block.name}: evaluate returned r {r.shape}, J_pose {J_pose.shape}'
                         f' for {n} observations (expected [N, m], [N, m, 6])')
    if block.lm_idx is not None and (J_lm is None or J_lm.shape[:2] != (n, m)):
        raise ValueError(f'{block.name}: has landmarks but evaluate returned J_lm '
                         f'{None if J_lm is None else J_lm.shape}')
    chi2 = block.info * np.einsum('nm,nm->n', r, r)
    # The whole-array test is cheap; rows are only inspected when it fails.
    if np.isfinite(r).all() and np.isfinite(J_pose).all() and (
            J_lm is None or np.isfinite(J_lm).all()):
        return _Linearization(r, J_pose, J_lm if block.lm_idx is not None else None, chi2)
    finite = np.isfinite(r).all(1) & np.isfinite(J_pose).all((1, 2))
    if J_lm is not None:
        finite &= np.isfinite(J_lm).all((1, 2))
    if not finite.all():
        bad = ~finite
        r, J_pose = r.copy(), J_pose.copy()
        r[bad], J_pose[bad] = 0.0, 0.0
        if J_lm is not None:
            J_lm = J_lm.copy()
            J_lm[bad] = 0.0
        chi2[bad] = np.inf
    return _Linearization(r, J_pose, J_lm if block.lm_idx is not None else None, chi2)


def _weights(block: ResidualBlock, lin: _Linearization, use: np.ndarray, robust: bool):
    """Return the per-observation weight info·ρ'(χ²) [N], zero where not used."""
    w = np.where(use, block.info, 0.0)
    if robust:
        w = w * huber_weights(np.where(use, lin.chi2, 0.0), block.huber_delta)
    return w


def _cost(blocks, lins, uses, robust: bool) -> float:
    total = 0.0
    for block, lin, use in zip(blocks, lins, uses):
        if use.any():
            total += float(robust_cost(lin.chi2[use], block.huber_delta if robust else None)
                           .sum())
    return total


def _next_damping(lam: float, gain: float) -> float:
    """Shrink λ after an accepted step by Nielsen's rule (between /3 and ×1)."""
    return lam * max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3)


# ----------------------------------------------------------------------------- pose only


def _pose_system(blocks, lins, uses, robust):
    H = np.zeros((6, 6))
    g = np.zeros(6)
    for block, lin, use in zip(blocks, lins, uses):
        w = _weights(block, lin, use, robust)
        Jw = (lin.J_pose * w[:, None, None]).reshape(-1, 6)
        H += Jw.T @ lin.J_pose.reshape(-1, 6)
        g += Jw.T @ lin.r.reshape(-1)
    return H, g


def _lm_pose(T, lins, blocks, uses, robust, iterations):
    """Run LM on one pose from its linearisation lins with fixed observation sets.

    Returns:
        (T, linearisations at T, iterations, cost, converged).
    """
    cost = _cost(blocks, lins, uses, robust)
    converged = False
    H, g = _pose_system(blocks, lins, uses, robust)
    lam = None
    nu = 2.0
    its = 0
    for _ in range(iterations):
        its += 1
        if lam is None:
            lam = 1e-5 * max(float(np.diag(H).max()), 1e-12)
        accepted = False
        for _ in range(_MAX_TRIES):
            delta = np.linalg.solve(H + lam * np.eye(6), -g)
            T_new = se3_exp(delta) @ T
            lins_new = [_linearize(b, T_new[None], None) for b in blocks]
            cost_new = _cost(blocks, lins_new, uses, robust)
            if cost_new < cost:
                predicted = float(delta @ (lam * delta - g))
                gain = (cost - cost_new) / max(predicted, 1e-300)
                lam = _next_damping(lam, gain)
                nu = 2.0
                decrease = cost - cost_new
                T, lins, cost = T_new, lins_new, cost_new
                accepted = True
                break
            lam *= nu
            nu *= 2.0
        if not accepted:
            converged = True
            break
        if (np.abs(delta).max() < _POSE_STEP_TOL
                or decrease <= _POSE_COST_TOL * max(cost, 1e-300)):
            converged = True
            break
        H, g = _pose_system(blocks, lins, uses, robust)
    return T, lins, its, cost, converged


def optimize_pose(T_cw0: np.ndarray, blocks: list, iterations: int = 10,
                  rounds: int = 4) -> PoseResult:
    """Optimise one camera pose against fixed landmarks (motion-only BA, ORB-SLAM style).

    Runs `rounds` rounds of at most `iterations` LM iterations. After each round every
    active observation is re-tested: χ² above its block's threshold makes it an outlier
    for the next round (an outlier may come back). The Huber kernel is dropped in the last
    round (kept when rounds == 1).

    Args:
        T_cw0: initial world-to-camera pose [4, 4].
        blocks: ResidualBlocks; evaluate is called with poses [1, 4, 4] and landmarks None
            (pose_idx should be all zeros).
        iterations: LM iterations per round.
        rounds: outlier-classification rounds.

    Returns:
        PoseResult with the pose, per-block inlier masks and χ² at the final pose.
    """
    T = np.array(T_cw0, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f'optimize_pose needs a finite [4, 4] initial pose, got {T.shape}')
    lins = [_linearize(b, T[None], None) for b in blocks]
    _warn_non_finite('optimize_pose', blocks, lins)
    inliers = [b.active & np.isfinite(lin.chi2) for b, lin in zip(blocks, lins)]
    total_its = 0
    cost = 0.0
    last = None  # (inlier sets, robust) of a round that converged
    for rnd in range(rounds):
        robust = rnd < rounds - 1 or rounds == 1
        if last is not None and last[1] == robust and all(
                np.array_equal(a, b) for a, b in zip(last[0], inliers)):
            continue  # same problem from the same converged pose: nothing would move
        T, lins, its, cost, converged = _lm_pose(T, lins, blocks, inliers, robust, iterations)
        total_its += its
        used = inliers
        inliers = [b.active & (lin.chi2 <= b.chi2_threshold) for b, lin in zip(blocks, lins)]
        last = (used, robust) if converged else None
    return PoseResult(T, inliers, [lin.chi2 for lin in lins], total_its, cost)


def _warn_non_finite(where, blocks, lins):
    for block, lin in zip(blocks, lins):
        bad = np.count_nonzero(block.active & ~np.isfinite(lin.chi2))
        if bad:
            warnings.warn(f'{where}: {bad} of {len(block)} observations of {block.name!r} '
                          'gave non-finite residuals (NaN input, or a point behind the '
                          'camera) and are treated as outliers',
                          RuntimeWarning, stacklevel=3)


# ----------------------------------------------------------------------- bundle adjustment


class _BAProblem:
    """Index bookkeeping of a BA problem: which poses and landmarks are free."""

    def __init__(self, poses_cw, fixed_poses, groups, blocks):
        self.K = len(poses_cw)
        fixed_poses = np.asarray(fixed_poses, dtype=bool)
        if fixed_poses.shape != (self.K,):
            raise ValueError(f'fixed_poses must be [{self.K}] bool, got {fixed_poses.shape}')
        self.free_poses = np.flatnonzero(~fixed_poses)
        self.pose_map = np.full(self.K, -1)
        self.pose_map[self.free_poses] = np.arange(len(self.free_poses))
        self.blocks = blocks
        observed = [np.zeros(len(g.values), bool) for g in groups]
        for b in blocks:
            if len(b) and (b.pose_idx.min() < 0 or b.pose_idx.max() >= self.K):
                raise ValueError(f'{b.name}: pose_idx outside [0, {self.K})')
            if b.lm_idx is None:
                continue
            if not 0 <= b.group < len(groups):
                raise ValueError(f'{b.name}: landmark group {b.group} does not exist')
            L = len(groups[b.group].values)
            if len(b) and (b.lm_idx.min() < 0 or b.lm_idx.max() >= L):
                raise ValueError(f'{b.name}: lm_idx outside [0, {L}) of group {b.group}')
            observed[b.group][b.lm_idx[b.active]] = True
        # Only free landmarks that some active observation sees get unknowns.
        self.free_lms = [np.flatnonzero(obs & ~g.fixed) for obs, g in zip(observed, groups)]
        self.lm_maps = []
        for g, free in zip(groups, self.free_lms):
            m = np.full(len(g.values), -1)
            m[free] = np.arange(len(free))
            self.lm_maps.append(m)
        self.dims = [g.values.shape[1] for g in groups]

    def linearize(self, poses, groups):
        lins = [_linearize(b, poses, None if b.lm_idx is None else groups[b.group].values)
                for b in self.blocks]
        for b, lin in zip(self.blocks, lins):
            if lin.J_lm is not None and lin.J_lm.shape[2] != self.dims[b.group]:
                raise ValueError(f'{b.name}: J_lm has {lin.J_lm.shape[2]} columns but landmark '
                                 f'group {b.group} has dimension {self.dims[b.group]}')
        return lins

    def prepare(self, uses):
        """Build the summing operators for the observations in uses (per block, [N] bool)."""
        self.uses = uses
        self.ops = []
        Kf = len(self.free_poses)
        for block, use in zip(self.blocks, uses):
            n = len(block)
            kp = self.pose_map[block.pose_idx]
            sel_p = np.flatnonzero(use & (kp >= 0))
            ops = {'pose': _LazySum(kp[sel_p], sel_p, (Kf, n)), 'kp': kp}
            if block.lm_idx is not None:
                Lf = len(self.free_lms[block.group])
                kl = self.lm_maps[block.group][block.lm_idx]
                ops['kl'] = kl
                sel_l = np.flatnonzero(use & (kl >= 0))
                sel_b = np.flatnonzero(use & (kl >= 0) & (kp >= 0))
                ops['lm'] = _LazySum(kl[sel_l], sel_l, (Lf, n))
                pair = kp[sel_b] * Lf + kl[sel_b]
                ops['pair'] = (sel_b, kp[sel_b], kl[sel_b], len(np.unique(pair)) == len(pair))
            self.ops.append(ops)
        # Per group, the coupling observations of all its blocks in block order (the order
        # normal_equations concatenates their B in), paired by landmark when few enough.
        self.couplings = []
        for gi, Lf in enumerate(len(f) for f in self.free_lms):
            parts = [ops['pair'] for b, ops in zip(self.blocks, self.ops)
                     if b.lm_idx is not None and b.group == gi]
            kp = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0, np.int64)
            kl = np.concatenate([p[2] for p in parts]) if parts else np.zeros(0, np.int64)
            coupling = _Coupling(kp, kl, Kf, Lf) if Kf and Lf else None
            if coupling is not None and not native.is_available() and \
                    coupling.n_pairs() > _MAX_PAIRS:
                coupling = None
            self.couplings.append(coupling)

    def normal_equations(self, lins, robust) -> NormalEquations:
        """Assemble the block normal equations at a linearisation (after `prepare`)."""
        Kf = len(self.free_poses)
        Hpp = np.zeros((Kf, 6, 6))
        gp = np.zeros((Kf, 6))
        Hll = [np.zeros((len(f), d, d)) for f, d in zip(self.free_lms, self.dims)]
        gl = [np.zeros((len(f), d)) for f, d in zip(self.free_lms, self.dims)]
        # Global BA (hundreds of keyframes, tens of thousands of landmarks) would need a
        # dense W of gigabytes (and is slower to build and multiply from a few million entries
        # on); above _DENSE_W_MAX entries W is assembled sparse instead.
        sparse_w = [Kf * len(f) * 6 * d > _DENSE_W_MAX for f, d in zip(self.free_lms, self.dims)]
        # Dense W is filled as [Kf, 6, Lf, d]: its [6·Kf, d·Lf] form is then a free view.
        # Groups with a _Coupling collect their B blocks alone (the same list form).
        W = [([], [], []) if sp or c is not None else np.zeros((Kf, 6, len(f), d))
             for sp, c, f, d in zip(sparse_w, self.couplings, self.free_lms, self.dims)]
        for block, lin, use, ops in zip(self.blocks, lins, self.uses, self.ops):
            n = len(block)
            if n == 0:
                continue
            w = _weights(block, lin, use, robust)
            gi = block.group
            has_lm = lin.J_lm is not None
            if native.is_available() and native.accumulates(lin.r.shape[1], lin.J_lm):
                B = native.accumulate_block(
                    lin.r, lin.J_pose, lin.J_lm, w, ops['kp'], ops.get('kl'), Hpp, gp,
                    Hll[gi] if has_lm else None, gl[gi] if has_lm else None)
                if not has_lm:
                    continue
                sel_b, kp_b, kl_b, unique = ops['pair']
                B = B[sel_b]
            else:
                B = self._accumulate_numpy(block, lin, w, ops, Hpp, gp, Hll, gl)
                if B is None:
                    continue
                sel_b, kp_b, kl_b, unique = ops['pair']
            if sparse_w[gi] or self.couplings[gi] is not None:
                W[gi][0].append(kp_b)
                W[gi][1].append(kl_b)
                W[gi][2].append(B)
            elif unique:  # the usual case: a block sees each landmark once per keyframe
                W[gi][kp_b, :, kl_b] += B
            else:
                np.add.at(W[gi], (kp_b, slice(None), kl_b), B)
        coupling = [None if c is None else
                    (c, np.concatenate(w[2]) if w[2] else np.zeros((0, 6, d)))
                    for c, w, d in zip(self.couplings, W, self.dims)]
        W = [None if c is not None else
             _sparse_w(w, Kf, len(f), d) if sp else w.reshape(6 * Kf, len(f) * d)
             for c, sp, w, f, d in zip(self.couplings, sparse_w, W, self.free_lms, self.dims)]
        return NormalEquations(Hpp, gp, Hll, gl, W, coupling)


    def _accumulate_numpy(self, block, lin, w, ops, Hpp, gp, Hll, gl):
        """Add one block's terms to Hpp, gp, Hll, gl; return its B [n_b, 6, d] or None.

        The reference of `native.accumulate_block` (same sums, same observation order).
        """
        n, Kf = len(block), len(Hpp)
        Jp = lin.J_pose
        JpW = np.multiply(Jp.transpose(0, 2, 1), w[:, None, None],
                          out=np.empty((n, 6, Jp.shape[1])))
        # Per-observation blocks [[A, B], [Bᵀ, C]] as separate contiguous products: the
        # summing operators then read them without copies.
        Hpp += (ops['pose'] @ np.matmul(JpW, Jp).reshape(n, 36)).reshape(Kf, 6, 6)
        gp += ops['pose'] @ np.matmul(JpW, lin.r[:, :, None])[:, :, 0]
        if lin.J_lm is None:
            return None
        gi = block.group
        d = self.dims[gi]
        Lf = len(self.free_lms[gi])
        Jl = lin.J_lm
        JlW = np.multiply(Jl.transpose(0, 2, 1), w[:, None, None],
                          out=np.empty((n, d, Jl.shape[1])))
        Hll[gi] += (ops['lm'] @ np.matmul(JlW, Jl).reshape(n, d * d)).reshape(Lf, d, d)
        gl[gi] += ops['lm'] @ np.matmul(JlW, lin.r[:, :, None])[:, :, 0]
        sel_b = ops['pair'][0]
        return np.matmul(JpW[sel_b], Jl[sel_b])


def _sparse_w(parts, Kf: int, Lf: int, d: int) -> scipy.sparse.csr_matrix:
    """Return the [6·Kf, d·Lf] pose-landmark block row from (kp, kl, [n, 6, d]) parts."""
    if not parts[0]:
        return scipy.sparse.csr_matrix((6 * Kf, d * Lf))
    kp, kl, vals = (np.concatenate(p) for p in parts)
    rows = (6 * kp[:, None, None] + np.arange(6)[None, :, None]).repeat(d, axis=2)
    cols = (d * kl[:, None, None] + np.arange(d)[None, None, :]).repeat(6, axis=1)
    # coo -> csr sums duplicated (pose, landmark) pairs, as np.add.at does densely.
    return scipy.sparse.coo_matrix((vals.ravel(), (rows.ravel(), cols.ravel())),
                                   shape=(6 * Kf, d * Lf)).tocsr()


def build_normal_equations(poses_cw, fixed_poses, landmark_groups, blocks,
                           robust: bool = True) -> NormalEquations:
    """Return the block normal equations of a BA problem at its current values.

    Args:
        poses_cw: world-to-camera poses [K, 4, 4].
        fixed_poses: [K] bool, poses kept constant.
        landmark_groups: list of LandmarkGroup.
        blocks: list of ResidualBlock (all observations active are used).
        robust: apply the Huber weights of each block.
    """
    groups = list(landmark_groups)
    problem = _BAProblem(np.asarray(poses_cw), fixed_poses, groups, blocks)
    lins = problem.linearize(np.asarray(poses_cw, dtype=np.float64), groups)
    problem.prepare([b.active & np.isfinite(lin.chi2) for b, lin in zip(blocks, lins)])
    return problem.normal_equations(lins, robust)


def _inverse_blocks(A: np.ndarray) -> np.ndarray:
    """Invert a stack of symmetric positive-definite d×d blocks [L, d, d]."""
    if A.shape[1] == 3:
        # Closed-form adjugate: a LAPACK call per 3×3 block costs more than the arithmetic.
        a, b, c = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2]
        e, f, i = A[:, 1, 1], A[:, 1, 2], A[:, 2, 2]
        co = np.stack([e * i - f * f, c * f - b * i, b * f - c * e,
                       a * i - c * c, b * c - a * f, a * e - b * b], axis=1)
        det = a * co[:, 0] + b * co[:, 1] + c * co[:, 2]
        scale = np.abs(A).max(axis=(1, 2)) ** 3
        if np.all(np.abs(det) > 1e-12 * scale):
            inv = co[:, [0, 1, 2, 1, 3, 4, 2, 4, 5]] / det[:, None]
            return inv.reshape(-1, 3, 3)
    try:
        return np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(A)


def _block_diagonal(blocks: np.ndarray) -> scipy.sparse.bsr_matrix:
    """Return the sparse block-diagonal matrix of blocks [L, d, d]."""
    L, d, _ = blocks.shape
    return scipy.sparse.bsr_matrix((blocks, np.arange(L), np.arange(L + 1)),
                                   shape=(L * d, L * d))


def solve_schur(eq: NormalEquations, lam: float):
    """Solve (H + λI) Δ = −g by eliminating the landmarks (Schur complement).

    Returns:
        (Δ_poses [Kf, 6], [Δ_landmarks [Lf, d] per group]).
    """
    Kf = len(eq.Hpp)
    n = 6 * Kf
    S = np.zeros((Kf, 6, Kf, 6))
    ar = np.arange(Kf)
    S[ar, :, ar, :] = eq.Hpp + lam * np.eye(6)
    S = S.reshape(n, n)
    b = -eq.gp.reshape(n)
    inverses = []
    couplings = eq.coupling or [None] * len(eq.gl)
    for Hll, gl, W, coupling in zip(eq.Hll, eq.gl, eq.W, couplings):
        Lf, d = gl.shape
        Hinv = _inverse_blocks(Hll + lam * np.eye(d)) if Lf else Hll
        inverses.append(Hinv)
        if Kf == 0 or Lf == 0:
            continue
        if coupling is not None:
            coupling[0].schur_update(S, b, coupling[1], Hinv, gl)
            continue
        # Y = W·Hll⁻¹, computed as (Hll⁻¹·Wᵀ)ᵀ since the blocks are symmetric.
        Y = (_block_diagonal(Hinv) @ W.T).T
        YW = Y @ W.T
        S -= YW.toarray() if scipy.sparse.issparse(YW) else YW
        b += Y @ gl.reshape(-1)
    if Kf:
        try:
            dp = scipy.linalg.cho_solve(scipy.linalg.cho_factor(S), b)
        except np.linalg.LinAlgError:
            dp = np.linalg.lstsq(S, b, rcond=None)[0]
    else:
        dp = np.zeros(0)
    dp = dp.reshape(Kf, 6)
    dls = []
    for Hinv, gl, W, coupling in zip(inverses, eq.gl, eq.W, couplings):
        Lf, d = gl.shape
        if Lf == 0:
            dls.append(np.zeros((0, d)))
            continue
        if coupling is not None:
            rhs = -gl - coupling[0].wt_times(coupling[1], dp)
        else:
            rhs = -gl - np.asarray(W.T @ dp.reshape(-1)).reshape(Lf, d)
        dls.append(np.matmul(Hinv, rhs[:, :, None])[:, :, 0])
    return dp, dls


def solve_dense(eq: NormalEquations, lam: float):
    """Solve the same system as `solve_schur` with one dense matrix (a reference for tests)."""
    Kf = len(eq.Hpp)
    sizes = [6 * Kf] + [g.size for g in eq.gl]
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    H = np.zeros((offsets[-1], offsets[-1]))
    H[:6 * Kf, :6 * Kf] = scipy.linalg.block_diag(*eq.Hpp) if Kf else 0.0
    g = np.concatenate([eq.gp.reshape(-1)] + [gl.reshape(-1) for gl in eq.gl])
    for i, Hll in enumerate(eq.Hll):
        W = eq.w_matrix(i)
        W = W.toarray() if scipy.sparse.issparse(W) else W
        a, z = offsets[i + 1], offsets[i + 2]
        if z > a:
            H[a:z, a:z] = scipy.linalg.block_diag(*Hll)
            H[:6 * Kf, a:z] = W
            H[a:z, :6 * Kf] = W.T
    x = np.linalg.solve(H + lam * np.eye(len(H)), -g)
    dp = x[:6 * Kf].reshape(Kf, 6)
    dls = [x[offsets[i + 1]:offsets[i + 2]].reshape(gl.shape) for i, gl in enumerate(eq.gl)]
    return dp, dls


def _apply_update(problem, poses, groups, dp, dls):
    poses = poses.copy()
    for k, delta in zip(problem.free_poses, dp):
        poses[k] = se3_exp(delta) @ poses[k]
    new_groups = []
    for g, free, dl in zip(groups, problem.free_lms, dls):
        values = g.values.copy()
        values[free] += dl
        new_groups.append(LandmarkGroup(values, g.fixed))
    return poses, new_groups


def bundle_adjust(poses_cw: np.ndarray, fixed_poses: np.ndarray, landmark_groups: list,
                  blocks: list, iterations: int = 10, lambda0: float = 1e-3,
                  robust: bool = True) -> BAResult:
    """Jointly optimise poses and landmarks with LM and a Schur complement (eqs. 7–8).

    Args:
        poses_cw: world-to-camera poses [K, 4, 4]; at least one should be fixed to remove
            the gauge freedom.
        fixed_poses: [K] bool, poses kept constant.
        landmark_groups: list of LandmarkGroup (their `fixed` masks are honoured).
        blocks: ResidualBlocks; evaluate is called with all K poses and the values [L, d]
            of the block's landmark group (None for a block without landmarks).
        iterations: maximum LM iterations (each may retry with larger damping).
        lambda0: initial damping relative to the largest diagonal entry of the Hessian.
        robust: use each block's Huber kernel.

    Returns:
        BAResult; its inlier masks flag observations with χ² above their block's threshold
        after the run (the run itself uses every active observation).
    """
    start = time.perf_counter()
    poses = np.array(poses_cw, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or not np.isfinite(poses).all():
        raise ValueError(f'bundle_adjust needs finite poses [K, 4, 4], got {poses.shape}')
    groups = [LandmarkGroup(g.values, g.fixed) for g in landmark_groups]
    for i, g in enumerate(groups):
        if not np.isfinite(g.values).all():
            raise ValueError(f'bundle_adjust: landmark group {i} has non-finite values')
    problem = _BAProblem(poses, fixed_poses, groups, blocks)
    lins = problem.linearize(poses, groups)
    _warn_non_finite('bundle_adjust', blocks, lins)
    uses = [b.active & np.isfinite(lin.chi2) for b, lin in zip(blocks, lins)]
    problem.prepare(uses)
    cost = _cost(blocks, lins, uses, robust)
    history = [cost]
    eq = problem.normal_equations(lins, robust)
    lam = lambda0 * max(eq.max_diagonal(), 1e-12)
    nu = 2.0
    its = 0
    for _ in range(iterations):
        its += 1
        accepted = False
        for _ in range(_MAX_TRIES):
            dp, dls = solve_schur(eq, lam)
            new_poses, new_groups = _apply_update(problem, poses, groups, dp, dls)
            new_lins = problem.linearize(new_poses, new_groups)
            new_cost = _cost(blocks, new_lins, uses, robust)
            if new_cost < cost:
                step = np.concatenate([dp.ravel()] + [d.ravel() for d in dls])
                grad = np.concatenate([eq.gp.ravel()] + [g.ravel() for g in eq.gl])
                predicted = float(step @ (lam * step - grad))
                lam = _next_damping(lam, (cost - new_cost) / max(predicted, 1e-300))
                nu = 2.0
                decrease = cost - new_cost
                poses, groups, lins, cost = new_poses, new_groups, new_lins, new_cost
                history.append(cost)
                accepted = True
                break
            lam *= nu
            nu *= 2.0
        if not accepted:
            break
        eq = problem.normal_equations(lins, robust)
        if np.abs(step).max() < _STEP_TOL or decrease <= _COST_TOL * max(cost, 1e-300):
            break
    chi2 = [lin.chi2 for lin in lins]
    inliers = [b.active & (c <= b.chi2_threshold) for b, c in zip(blocks, chi2)]
    return BAResult(poses, groups, inliers, chi2, history, its, time.perf_counter() - start,
                    [b.name for b in blocks])

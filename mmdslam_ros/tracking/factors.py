"""Point and line residuals with analytic Jacobians (paper §III-A, eqs. 1–6).

Every factor is a pure, vectorised function of N observations. Conventions:

- the pose is T_cw (world to camera), either one [4, 4] for all observations or a stack
  [N, 4, 4], one per observation;
- Jacobians with respect to the pose are for the LEFT perturbation
  T_cw <- se3_exp(δ) @ T_cw with δ = [ρ, φ], so ∂X_c/∂δ = [I | −[X_c]×];
- pixels are u = fx·x/z + cx, v = fy·y/z + cy;
- residuals are unweighted: the per-observation information (1/σ²) is the solver's;
- a projected point behind the camera (z <= 0) gets NaN residuals and Jacobians, which
  the optimiser counts as an outlier.

The `*_block` helpers at the end wrap a factor as an `optimizer.ResidualBlock`.
"""
from __future__ import annotations

import numpy as np

from mmdslam_ros.tracking.optimizer import ResidualBlock
from mmdslam_ros.tracking.robust import CHI2_95

# Keeps norms and depths away from zero, where their gradients are undefined.
_EPS = 1e-12
# Scale (m) below which the norms of the 3D line error are rounded off (see _smooth_norm).
LINE_3D_EPS = 1e-3


def _to_camera(T_cw: np.ndarray, P_w: np.ndarray):
    """Return X_c = R P + t [N, 3] and R ([3, 3] or [N, 3, 3])."""
    T_cw = np.asarray(T_cw, dtype=np.float64)
    P_w = np.asarray(P_w, dtype=np.float64)
    R = T_cw[..., :3, :3]
    if T_cw.ndim == 2:
        return P_w @ R.T + T_cw[:3, 3], R
    return np.matmul(R, P_w[:, :, None])[:, :, 0] + T_cw[:, :3, 3], R


def _chain_rotation(J_X: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Return ∂r/∂P_w = ∂r/∂X_c · R for J_X [N, m, 3]."""
    if R.ndim == 2:
        return J_X @ R
    return np.matmul(J_X, R)


def _pose_jacobian(J_X: np.ndarray, X_c: np.ndarray) -> np.ndarray:
    """Return ∂r/∂δ [N, m, 6] from ∂r/∂X_c [N, m, 3] for the left perturbation.

    Each row j of J_X times −[X_c]× equals X_c × j, which avoids forming skew matrices.
    """
    x, y, z = (X_c[:, None, k] for k in range(3))
    a, b, c = J_X[..., 0], J_X[..., 1], J_X[..., 2]
    J = np.empty(J_X.shape[:2] + (6,))
    J[..., :3] = J_X
    J[..., 3] = y * c - z * b
    J[..., 4] = z * a - x * c
    J[..., 5] = x * b - y * a
    return J


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return the cross products a × b [N, 3] of vectors a, b [N, 3] (np.cross is slower)."""
    out = np.empty(a.shape)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _inverse_depth(z: np.ndarray) -> np.ndarray:
    """Return 1/z, NaN where z <= 0: a point behind the camera has no projection.

    The NaN rows make the optimiser treat those observations as outliers (χ² = inf) and
    reject any step that moves a point behind its camera.
    """
    # divide(where=) instead of errstate: the pose fit calls this every LM step, and
    # entering an errstate context costs more than the division.
    return np.divide(1.0, z, out=np.full(np.shape(z), np.nan), where=z > 0)


def _projection(X_c: np.ndarray, fx: float, fy: float, cx: float, cy: float):
    """Return pixels π(X_c) [N, 2] and ∂π/∂X_c [N, 2, 3]."""
    x, y = X_c[:, 0], X_c[:, 1]
    inv_z = _inverse_depth(X_c[:, 2])
    uv = np.stack([fx * x * inv_z + cx, fy * y * inv_z + cy], axis=1)
    J = np.zeros((len(X_c), 2, 3))
    J[:, 0, 0] = fx * inv_z
    J[:, 0, 2] = -fx * x * inv_z * inv_z
    J[:, 1, 1] = fy * inv_z
    J[:, 1, 2] = -fy * y * inv_z * inv_z
    return uv, J


def point_2d(T_cw, P_w, uv, fx, fy, cx, cy):
    """Evaluate the reprojection error of map points (eq. 1): r = uv − π(R P + t).

    Args:
        T_cw: world-to-camera pose [4, 4] or [N, 4, 4].
        P_w: map points [N, 3].
        uv: observed keypoints [N, 2].
        fx, fy, cx, cy: pinhole intrinsics.

    Returns:
        (r [N, 2], J_pose [N, 2, 6], J_P [N, 2, 3]).
    """
    X_c, R = _to_camera(T_cw, P_w)
    proj, J_pi = _projection(X_c, fx, fy, cx, cy)
    r = np.asarray(uv, dtype=np.float64) - proj
    J_X = -J_pi
    return r, _pose_jacobian(J_X, X_c), _chain_rotation(J_X, R)


def point_rgbd(T_cw, P_w, uvr, fx, fy, cx, cy, bf):
    """Evaluate the RGB-D point error with a virtual right coordinate (eq. 2).

    The observed right coordinate is u_r = u − bf/d with d the measured depth; the predicted
    one is fx·(x − b)/z + cx = u − bf/z with b = bf/fx.

    Args:
        T_cw: world-to-camera pose [4, 4] or [N, 4, 4].
        P_w: map points [N, 3].
        uvr: observations [N, 3] as [u, v, u − bf/d] (see `virtual_right`).
        fx, fy, cx, cy: pinhole intrinsics.
        bf: baseline times focal length (px·m); ORB-SLAM's RGB-D configs use about 40.

    Returns:
        (r [N, 3], J_pose [N, 3, 6], J_P [N, 3, 3]).
    """
    X_c, R = _to_camera(T_cw, P_w)
    proj, J_pi = _projection(X_c, fx, fy, cx, cy)
    inv_z = _inverse_depth(X_c[:, 2])
    uvr = np.asarray(uvr, dtype=np.float64)
    r = np.empty((len(X_c), 3))
    r[:, :2] = uvr[:, :2] - proj
    r[:, 2] = uvr[:, 2] - (proj[:, 0] - bf * inv_z)
    J_X = np.empty((len(X_c), 3, 3))
    J_X[:, :2] = -J_pi
    J_X[:, 2] = -J_pi[:, 0]
    J_X[:, 2, 2] -= bf * inv_z * inv_z
    return r, _pose_jacobian(J_X, X_c), _chain_rotation(J_X, R)


def virtual_right(uv: np.ndarray, depth: np.ndarray, bf: float) -> np.ndarray:
    """Return RGB-D observations [N, 3] = [u, v, u − bf/d] from keypoints [N, 2], depth [N]."""
    uv = np.asarray(uv, dtype=np.float64)
    depth = np.asarray(depth, dtype=np.float64)
    if np.any(~np.isfinite(depth)) or np.any(depth <= 0):
        raise ValueError('virtual_right needs finite, positive depths; filter invalid ones '
                         f'first ({np.count_nonzero(~(depth > 0))} of {len(depth)} invalid)')
    return np.column_stack([uv, uv[:, 0] - bf / depth])


def line_coefficients(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Return the image line l = p̄ × q̄ [N, 3] through segments p [N, 2] – q [N, 2].

    l is scaled so that (l0, l1) has unit norm: l · [u, v, 1] is then the signed pixel
    distance of (u, v) from the line.
    """
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    ones = np.ones((len(p), 1))
    coeffs = np.cross(np.hstack([p, ones]), np.hstack([q, ones]))
    norm = np.linalg.norm(coeffs[:, :2], axis=1, keepdims=True)
    if np.any(norm < _EPS):
        raise ValueError('line_coefficients got degenerate segments (p == q)')
    return coeffs / norm


def line_2d(T_cw, P_w, Q_w, lines, fx, fy, cx, cy):
    """Evaluate the endpoint-to-line reprojection error of map lines (eq. 3).

    Args:
        T_cw: world-to-camera pose [4, 4] or [N, 4, 4].
        P_w, Q_w: endpoints of the map lines [N, 3].
        lines: observed image lines l [N, 3] from `line_coefficients`.
        fx, fy, cx, cy: pinhole intrinsics.

    Returns:
        (r [N, 2], J_pose [N, 2, 6], J_P [N, 2, 3], J_Q [N, 2, 3]); r = [l·π̄(P), l·π̄(Q)],
        so row 0 depends only on P and row 1 only on Q.
    """
    l = np.asarray(lines, dtype=np.float64)  # noqa: E741 - the paper's name
    n = len(l)
    r = np.empty((n, 2))
    J_pose = np.empty((n, 2, 6))
    J_P = np.zeros((n, 2, 3))
    J_Q = np.zeros((n, 2, 3))
    for row, (X_w, J_X_w) in enumerate(((P_w, J_P), (Q_w, J_Q))):
        X_c, R = _to_camera(T_cw, X_w)
        proj, J_pi = _projection(X_c, fx, fy, cx, cy)
        r[:, row] = l[:, 0] * proj[:, 0] + l[:, 1] * proj[:, 1] + l[:, 2]
        J_X = (l[:, 0, None] * J_pi[:, 0] + l[:, 1, None] * J_pi[:, 1])[:, None, :]
        J_pose[:, row] = _pose_jacobian(J_X, X_c)[:, 0]
        J_X_w[:, row] = _chain_rotation(J_X, R)[:, 0]
    return r, J_pose, J_P, J_Q


def _smooth_norm(v: np.ndarray, eps: float):
    """Return √(‖v‖² + eps²) − eps [N] and its gradient [N, 3] for vectors v [N, 3].

    A norm has a kink at zero where Gauss–Newton stalls (its gradient flips direction as
    the point crosses the line); eps rounds the kink off below that scale and is exact,
    to within eps, above it. eps = 0 gives the plain norm.
    """
    root = np.sqrt(np.einsum('ni,ni->n', v, v) + eps * eps)
    return root - eps, v / np.maximum(root, _EPS)[:, None]


def line_3d(T_cw, P_w, Q_w, Bp, Bq, omega, eps=LINE_3D_EPS):
    """Evaluate the 3D back-projection error of map lines (eqs. 4–6).

    For an endpoint X ∈ {P, Q} with X_c = R X + t, the error is
    d_3D(X) + ω·d_P(X): d_3D is the distance of X_c from the back-projected observed line
    through Bp, Bq and d_P = ‖X_c − B_X‖ keeps the endpoint near its own back-projection.

    Eq. 5 as printed divides by ‖β(p) × β(q)‖; the point-to-line distance divides by the
    segment length ‖β(p) − β(q)‖, which is what is used here.

    Args:
        T_cw: world-to-camera pose [4, 4] or [N, 4, 4].
        P_w, Q_w: endpoints of the map lines [N, 3].
        Bp, Bq: back-projected observed endpoints in the camera frame [N, 3].
        omega: weight ω ∈ [0, 1] of the endpoint term.
        eps: both distances are √(d² + eps²) − eps, which rounds off the kink of a norm at
            zero (where LM stalls) and differs from d by less than eps.

    Returns:
        (r [N, 2], J_pose [N, 2, 6], J_P [N, 2, 3], J_Q [N, 2, 3]); row 0 depends only on
        P and row 1 only on Q.
    """
    Bp = np.asarray(Bp, dtype=np.float64)
    Bq = np.asarray(Bq, dtype=np.float64)
    seg = Bq - Bp
    seg_len = np.linalg.norm(seg, axis=1)
    if np.any(seg_len < _EPS):
        raise ValueError('line_3d got degenerate back-projected segments (Bp == Bq)')
    n = len(Bp)
    r = np.empty((n, 2))
    J_pose = np.empty((n, 2, 6))
    J_P = np.zeros((n, 2, 3))
    J_Q = np.zeros((n, 2, 3))
    # ∂[(X − Bp) × (X − Bq)]/∂X = [Bq − Bp]×, so a gradient g of the cross product's norm
    # pulls back to g × (Bq − Bp).
    for row, (X_w, B_X, J_X_w) in enumerate(((P_w, Bp, J_P), (Q_w, Bq, J_Q))):
        X_c, R = _to_camera(T_cw, X_w)
        c = _cross(X_c - Bp, X_c - Bq) / seg_len[:, None]
        d_line, grad_line = _smooth_norm(c, eps)
        d_end, grad_end = _smooth_norm(X_c - B_X, eps)
        r[:, row] = d_line + omega * d_end
        J_X = (_cross(grad_line, seg) / seg_len[:, None] + omega * grad_end)[:, None, :]
        J_pose[:, row] = _pose_jacobian(J_X, X_c)[:, 0]
        J_X_w[:, row] = _chain_rotation(J_X, R)[:, 0]
    return r, J_pose, J_P, J_Q


# ------------------------------------------------------- residual blocks for the optimiser


def _block(kind, m, fn, info, fixed_lms, pose_idx, lm_idx, group, active, chi2_threshold,
           huber_delta, name):
    """Wrap fn(T_cw, landmarks [N, d]) as a ResidualBlock of N observations.

    Pose-only use (optimize_pose) passes landmarks None: the block then uses fixed_lms, the
    landmark of each observation [N, d]. In bundle_adjust the group's values are indexed by
    lm_idx.
    """
    n = len(info)
    pose_idx = np.zeros(n, np.int64) if pose_idx is None else np.asarray(pose_idx)
    lm_idx_arr = None if lm_idx is None else np.asarray(lm_idx)
    if fixed_lms is None and lm_idx_arr is None:
        raise ValueError(f'{kind}_block needs the landmarks (pose-only) or lm_idx (BA)')

    def evaluate(poses_cw, landmarks):
        T = poses_cw[0] if len(poses_cw) == 1 else poses_cw[pose_idx]
        if landmarks is None:
            if fixed_lms is None:
                raise ValueError(f'{name}: no landmark values given for pose-only use')
            X = fixed_lms
        else:
            X = landmarks[lm_idx_arr]
        return fn(T, X)

    return ResidualBlock(
        evaluate=evaluate, pose_idx=pose_idx, info=info,
        chi2_threshold=CHI2_95[m] if chi2_threshold is None else chi2_threshold,
        huber_delta=huber_delta, lm_idx=lm_idx_arr, group=group, active=active, name=name)


def _as_rows(values, n, d, what):
    if values is None:
        return None
    values = np.asarray(values, dtype=np.float64).reshape(n, d) if np.size(values) == n * d \
        else None
    if values is None:
        raise ValueError(f'{what} must hold {n} rows of {d} values')
    return values


def point_2d_block(uv, fx, fy, cx, cy, info=1.0, points_w=None, pose_idx=None, lm_idx=None,
                   group=0, active=None, chi2_threshold=None, huber_delta=None,
                   name='point_2d') -> ResidualBlock:
    """Make a ResidualBlock of `point_2d` observations uv [N, 2] (landmarks: points [L, 3]).

    Args:
        uv: keypoints [N, 2]; fx, fy, cx, cy: intrinsics.
        info: 1/σ² per observation [N] (or a scalar).
        points_w: map point of each observation [N, 3], for optimize_pose.
        pose_idx, lm_idx: [N] pose and landmark of each observation, for bundle_adjust.
        group, active, chi2_threshold (default CHI2_95[2]), huber_delta, name: as in
            ResidualBlock.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    n = len(uv)
    info = np.broadcast_to(np.asarray(info, dtype=np.float64), (n,))
    return _block('point_2d', 2, lambda T, X: point_2d(T, X, uv, fx, fy, cx, cy), info,
                  _as_rows(points_w, n, 3, 'points_w'), pose_idx, lm_idx, group, active,
                  chi2_threshold, huber_delta, name)


def point_rgbd_block(uvr, fx, fy, cx, cy, bf, info=1.0, points_w=None, pose_idx=None,
                     lm_idx=None, group=0, active=None, chi2_threshold=None,
                     huber_delta=None, name='point_rgbd') -> ResidualBlock:
    """Make a ResidualBlock of `point_rgbd` observations uvr [N, 3] (see `virtual_right`).

    Arguments as `point_2d_block`, plus bf (px·m); chi2_threshold defaults to CHI2_95[3].
    """
    uvr = np.asarray(uvr, dtype=np.float64).reshape(-1, 3)
    n = len(uvr)
    info = np.broadcast_to(np.asarray(info, dtype=np.float64), (n,))
    return _block('point_rgbd', 3, lambda T, X: point_rgbd(T, X, uvr, fx, fy, cx, cy, bf),
                  info, _as_rows(points_w, n, 3, 'points_w'), pose_idx, lm_idx, group,
                  active, chi2_threshold, huber_delta, name)


def _line_fn(factor):
    def fn(T, X):
        r, J_pose, J_P, J_Q = factor(T, X[:, :3], X[:, 3:])
        return r, J_pose, np.concatenate([J_P, J_Q], axis=2)
    return fn


def line_2d_block(lines, fx, fy, cx, cy, info=1.0, lines_w=None, pose_idx=None, lm_idx=None,
                  group=0, active=None, chi2_threshold=None, huber_delta=None,
                  name='line_2d') -> ResidualBlock:
    """Make a ResidualBlock of `line_2d` observations l [N, 3] (landmarks: [P, Q] [L, 6]).

    Args:
        lines: observed image lines [N, 3] from `line_coefficients`.
        lines_w: map line of each observation [N, 6] or [N, 2, 3], for optimize_pose.
        Others as `point_2d_block`; chi2_threshold defaults to CHI2_95[2].
    """
    lines = np.asarray(lines, dtype=np.float64).reshape(-1, 3)
    n = len(lines)
    info = np.broadcast_to(np.asarray(info, dtype=np.float64), (n,))
    factor = _line_fn(lambda T, P, Q: line_2d(T, P, Q, lines, fx, fy, cx, cy))
    return _block('line_2d', 2, factor, info, _as_rows(lines_w, n, 6, 'lines_w'), pose_idx,
                  lm_idx, group, active, chi2_threshold, huber_delta, name)


def line_3d_block(Bp, Bq, omega, info=1.0, lines_w=None, pose_idx=None, lm_idx=None,
                  group=0, active=None, chi2_threshold=None, huber_delta=None,
                  name='line_3d', eps=LINE_3D_EPS) -> ResidualBlock:
    """Make a ResidualBlock of `line_3d` observations (back-projected endpoints Bp, Bq [N, 3]).

    info is 1/σ² in 1/m² (the residuals are metres); chi2_threshold defaults to
    CHI2_95[2]; eps as in `line_3d`. Others as `line_2d_block`.
    """
    Bp = np.asarray(Bp, dtype=np.float64).reshape(-1, 3)
    Bq = np.asarray(Bq, dtype=np.float64).reshape(-1, 3)
    if Bp.shape != Bq.shape:
        raise ValueError(f'line_3d_block: Bp {Bp.shape} and Bq {Bq.shape} differ')
    n = len(Bp)
    info = np.broadcast_to(np.asarray(info, dtype=np.float64), (n,))
    factor = _line_fn(lambda T, P, Q: line_3d(T, P, Q, Bp, Bq, omega, eps))
    return _block('line_3d', 2, factor, info, _as_rows(lines_w, n, 6, 'lines_w'), pose_idx,
                  lm_idx, group, active, chi2_threshold, huber_delta, name)

"""Build the tracker's optimisation problems for the generic LM solver (paper eqs. 1-8).

Turns matched observations into `optimizer.ResidualBlock`s of the four error terms:
point 2D (eq. 1) for keypoints without depth, point RGB-D (eq. 2) for keypoints with
depth, line 2D (eq. 3) and line 3D (eqs. 4-6). Information is 1/sigma^2 of the pyramid
level for the image terms and 1/(sigma_3d z)^2 for the metric line term, whose depth
noise grows with range. The same blocks serve the pose-only fit (`refine_pose`) and the
local BA of eq. 7 (`local_bundle_adjust`).
"""
from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass

import numpy as np

from mmdslam_ros.camera import Camera
from mmdslam_ros.geometry import se3_inverse, transform_points
from mmdslam_ros.tracking import factors, native
from mmdslam_ros.tracking.config import BAConfig
from mmdslam_ros.tracking.features import LineFeatures, PointFeatures
from mmdslam_ros.tracking.optimizer import (
    LandmarkGroup,
    ResidualBlock,
    bundle_adjust,
    optimize_pose,
)
from mmdslam_ros.tracking.robust import CHI2_95


@dataclass
class PoseObservations:
    """Matched observations of one frame: map landmarks and what the frame measured."""

    P_w: np.ndarray        # [N, 3] matched map points
    uv: np.ndarray         # [N, 2] keypoints
    depth: np.ndarray      # [N] measured depth, 0 where none (eq. 1 instead of eq. 2)
    sigma2: np.ndarray     # [N] level variance
    L_P: np.ndarray        # [M, 3] matched map line endpoints P
    L_Q: np.ndarray        # [M, 3] matched map line endpoints Q
    seg: np.ndarray        # [M, 4] observed segments, ordered like P -> Q
    Bp: np.ndarray         # [M, 3] back-projected observed endpoints (camera frame)
    Bq: np.ndarray         # [M, 3]
    prior: tuple | None = None        # (predicted T_cw [4, 4], stds [6]) or None: no prior
    occluding: np.ndarray | None = None  # [M] bool: no 3D line term (LineFeatures.occluding)
    line_scale: np.ndarray | None = None  # [M, 2] information multipliers (line_reliability)

    @staticmethod
    def from_points(P_w: np.ndarray, points: PointFeatures, idx: np.ndarray
                    ) -> PoseObservations:
        """Pair map points [N, 3] with the keypoints `idx` [N] of a frame."""
        z3 = np.zeros((0, 3))
        return PoseObservations(P_w, points.uv[idx], points.depth[idx], points.sigma2[idx],
                                z3, z3, np.zeros((0, 4)), z3, z3)

    def with_lines(self, L_P: np.ndarray, L_Q: np.ndarray, lines: LineFeatures,
                   idx: np.ndarray, T_cw: np.ndarray, scale: np.ndarray | None = None
                   ) -> PoseObservations:
        """Add matched map lines [M, 3]x2 and the frame's segments `idx` [M]; `scale`
        [M, 2] multiplies their 2D / 3D information (None: 1)."""
        seg, Bp, Bq = orient_observations(L_P, L_Q, lines.seg[idx], lines.P_c[idx],
                                          lines.Q_c[idx], T_cw)
        return PoseObservations(self.P_w, self.uv, self.depth, self.sigma2, L_P, L_Q, seg,
                                Bp, Bq, self.prior, lines.occluding[idx], scale)

    def with_prior(self, T_cw_pred: np.ndarray, sigma_m: float, sigma_deg: float
                   ) -> PoseObservations:
        """Add the motion prior: the predicted pose, with these stds (0 or less: none)."""
        if sigma_m <= 0 or sigma_deg <= 0:
            return self
        stds = np.array([sigma_m] * 3 + [np.radians(sigma_deg)] * 3)
        return dataclasses.replace(self, prior=(np.asarray(T_cw_pred, np.float64), stds))


def orient_observations(L_P, L_Q, seg, Bp, Bq, T_cw) -> tuple:
    """Swap observed endpoints so that Bp is the one nearer map endpoint P (eq. 6 pairs them).

    Args:
        L_P, L_Q: [M, 3] world endpoints; seg: [M, 4]; Bp, Bq: [M, 3] camera frame;
        T_cw: [4, 4] pose used to compare them.
    """
    if len(L_P) == 0:
        return seg, Bp, Bq
    Pc, Qc = transform_points(T_cw, L_P), transform_points(T_cw, L_Q)
    straight = np.linalg.norm(Pc - Bp, axis=1) + np.linalg.norm(Qc - Bq, axis=1)
    crossed = np.linalg.norm(Pc - Bq, axis=1) + np.linalg.norm(Qc - Bp, axis=1)
    swap = crossed < straight
    seg, Bp, Bq = seg.copy(), Bp.copy(), Bq.copy()
    seg[swap] = seg[swap][:, [2, 3, 0, 1]]
    Bp[swap], Bq[swap] = Bq[swap], Bp[swap].copy()
    return seg, Bp, Bq


def _line_info(Bp: np.ndarray, Bq: np.ndarray, sigma: float,
               occluding: np.ndarray | None = None, scale: np.ndarray | None = None
               ) -> np.ndarray:
    """Information of the 3D line term: 1/(sigma z)^2 (times `scale` [M]), none for an
    occluding contour."""
    z = np.maximum(0.5 * (Bp[:, 2] + Bq[:, 2]), 0.1)
    info = 1.0 / (sigma * z) ** 2
    if scale is not None:
        info = info * scale
    return info if occluding is None else np.where(occluding, 0.0, info)


def _line_2d_info(n: int, sigma: float, scale: np.ndarray | None = None) -> np.ndarray:
    """Information of the endpoint-to-line term: 1/sigma^2 (times `scale` [M])."""
    info = np.full(n, 1.0 / sigma ** 2)
    return info if scale is None else info * scale


def point_blocks(cam: Camera, bf: float, depth_sigma: float, pose_idx, uv, depth, sigma2,
                 lm_idx=None, P_w=None) -> list[ResidualBlock]:
    """Return the RGB-D (eq. 2) and 2D (eq. 1) point blocks; order: [rgbd, 2d].

    With `lm_idx` the blocks read landmarks from group 0 (BA); with `P_w` [N, 3] they
    use fixed points (pose-only). Blocks may be empty.
    """
    blocks = []
    for name, sel, obs, row_scale, info, chi2 in _point_terms(bf, depth_sigma, uv, depth,
                                                               sigma2):
        pi = np.asarray(pose_idx)[sel] if np.ndim(pose_idx) else np.zeros(len(sel), np.int64)
        li = None if lm_idx is None else np.asarray(lm_idx)[sel]
        Pf = None if P_w is None else P_w[sel]
        if name == 'point_rgbd':
            evaluate = _point_eval(factors.point_rgbd, cam, obs, pi, li, Pf, bf, row_scale)
        else:
            evaluate = _point_eval(factors.point_2d, cam, obs, pi, li, Pf, None)
        blocks.append(ResidualBlock(evaluate, pi, info, chi2, lm_idx=li, group=0, name=name))
    return blocks


def _point_terms(bf, depth_sigma, uv, depth, sigma2):
    """Yield (name, rows, observations, row scale or None, info, chi2 threshold) of the
    RGB-D (eq. 2) and the 2D (eq. 1) point terms."""
    has_d = depth > 0
    sel = np.flatnonzero(has_d)
    obs = np.column_stack([uv[sel], uv[sel, 0] - bf / np.maximum(depth[sel], 1e-9)])
    # With depth noise sigma_z = k z^2, bf/z has the constant std bf k.
    row_scale = np.sqrt(sigma2[sel]) / max(bf * depth_sigma, 1e-9)
    yield 'point_rgbd', sel, obs, row_scale, 1.0 / sigma2[sel], CHI2_95[3]
    sel = np.flatnonzero(~has_d)
    yield 'point_2d', sel, uv[sel], None, 1.0 / sigma2[sel], CHI2_95[2]


def _pose_rows(poses: np.ndarray, pose_idx: np.ndarray) -> np.ndarray:
    """Return the pose of each observation: [N, 4, 4], or one [4, 4] when there is one pose.

    The factors transform by a single pose with one matrix product; a stack of N copies
    of it (the pose-only fit) would cost N small products and N copies.
    """
    return poses[0] if len(poses) == 1 else poses[pose_idx]


def _point_eval(fn, cam, obs, pose_idx, lm_idx, P_fixed, bf, row_scale=None):
    extra = () if bf is None else (bf,)

    def evaluate(poses, landmarks):
        if len(obs) == 0:
            m = obs.shape[1] if obs.ndim == 2 else 2
            return np.zeros((0, m)), np.zeros((0, m, 6)), np.zeros((0, m, 3))
        if native.is_available():
            return native.point_factor(poses, pose_idx, P_fixed if lm_idx is None else
                                       landmarks, lm_idx, obs, cam.fx, cam.fy, cam.cx, cam.cy,
                                       bf or 0.0, row_scale, with_landmarks=lm_idx is not None)
        T = _pose_rows(poses, pose_idx)
        P = P_fixed if lm_idx is None else landmarks[lm_idx]
        r, J_pose, J_P = fn(T, P, obs, cam.fx, cam.fy, cam.cx, cam.cy, *extra)
        if row_scale is not None:
            # Whiten eq. 2 under its full covariance: u_r shares the keypoint error of u,
            # so (u_r - u) = bf (1/z - 1/d) carries the depth error alone.
            r[:, 2] = (r[:, 2] - r[:, 0]) * row_scale
            J_pose[:, 2] = (J_pose[:, 2] - J_pose[:, 0]) * row_scale[:, None]
            J_P[:, 2] = (J_P[:, 2] - J_P[:, 0]) * row_scale[:, None]
        return r, J_pose, (None if lm_idx is None else J_P)
    return evaluate


def line_blocks(cam: Camera, cfg: BAConfig, pose_idx, seg, Bp, Bq, lm_idx=None,
                L_P=None, L_Q=None, occluding=None, scale=None) -> list[ResidualBlock]:
    """Return the line 2D (eq. 3) and line 3D (eqs. 4-6) blocks; order: [2d, 3d].

    Landmarks of group 1 are [P, Q] rows of 6 values (BA); `L_P`, `L_Q` fix them instead.
    `occluding` [M] bool: observations without the 3D term (zero information).
    `scale` [M, 2]: multipliers of the 2D / 3D information (`line_reliability`).
    """
    n = len(seg)
    pi = np.asarray(pose_idx) if np.ndim(pose_idx) else np.zeros(n, np.int64)
    coeffs = factors.line_coefficients(seg[:, :2], seg[:, 2:]) if n else np.zeros((0, 3))

    def endpoints(landmarks):
        if lm_idx is None:
            return L_P, L_Q
        rows = landmarks[lm_idx]
        return rows[:, :3], rows[:, 3:]

    def wrap(r, J_pose, J_P, J_Q):
        return r, J_pose, (None if lm_idx is None else np.concatenate([J_P, J_Q], axis=2))

    # Pose-only: the fixed endpoints as the [P, Q] rows the C++ factors read.
    fixed_PQ = np.hstack([L_P, L_Q]) if lm_idx is None and n else None

    def eval_2d(poses, landmarks):
        if n == 0:
            return np.zeros((0, 2)), np.zeros((0, 2, 6)), np.zeros((0, 2, 6))
        if native.is_available():
            return native.line_2d_factor(poses, pi, fixed_PQ if lm_idx is None else landmarks,
                                         lm_idx, coeffs, cam.fx, cam.fy, cam.cx, cam.cy,
                                         with_landmarks=lm_idx is not None)
        P, Q = endpoints(landmarks)
        return wrap(*factors.line_2d(_pose_rows(poses, pi), P, Q, coeffs, cam.fx, cam.fy,
                                     cam.cx, cam.cy))

    def eval_3d(poses, landmarks):
        if n == 0:
            return np.zeros((0, 2)), np.zeros((0, 2, 6)), np.zeros((0, 2, 6))
        if native.is_available():
            return native.line_3d_factor(poses, pi, fixed_PQ if lm_idx is None else landmarks,
                                         lm_idx, Bp, Bq, cfg.line_omega, factors.LINE_3D_EPS,
                                         with_landmarks=lm_idx is not None)
        P, Q = endpoints(landmarks)
        return wrap(*factors.line_3d(_pose_rows(poses, pi), P, Q, Bp, Bq, cfg.line_omega))

    li = None if lm_idx is None else np.asarray(lm_idx)
    s2, s3 = (None, None) if scale is None else (scale[:, 0], scale[:, 1])
    return [ResidualBlock(eval_2d, pi, _line_2d_info(n, cfg.line_2d_sigma, s2), CHI2_95[2],
                          lm_idx=li, group=1, name='line_2d'),
            ResidualBlock(eval_3d, pi, _line_info(Bp, Bq, cfg.line_3d_sigma, occluding, s3),
                          CHI2_95[2], lm_idx=li, group=1, name='line_3d')]


def refine_pose(T_cw0: np.ndarray, obs: PoseObservations, cam: Camera, cfg: BAConfig,
                coarse: bool = False) -> tuple:
    """Fit one pose to its matched points and lines (motion-only BA with outlier rounds).

    `coarse` runs fewer rounds and iterations: enough to re-project the map for a second,
    tighter search, whose fit is the one that counts.

    Returns:
        (T_cw [4, 4], point inliers [N] bool, line inliers [M] bool).
    """
    iterations, rounds = ((max(2, cfg.pose_iterations // 2), 2) if coarse
                          else (cfg.pose_iterations, cfg.pose_rounds))
    fit = _refine_pose_native(T_cw0, obs, cam, cfg, iterations, rounds) \
        if native.is_available() else None
    if fit is None:
        pblocks = point_blocks(cam, cfg.bf, cfg.depth_sigma, 0, obs.uv, obs.depth,
                               obs.sigma2, P_w=obs.P_w)
        lblocks = (line_blocks(cam, cfg, 0, obs.seg, obs.Bp, obs.Bq, L_P=obs.L_P,
                               L_Q=obs.L_Q, occluding=obs.occluding, scale=obs.line_scale)
                   if len(obs.seg) else [])
        blocks = [b for b in pblocks + lblocks if len(b)]
        if obs.prior is not None:
            blocks.append(_prior_block(obs.prior))
        res = optimize_pose(T_cw0, blocks, iterations, rounds)
        fit = res.T_cw, {b.name: m for b, m in zip(blocks, res.inliers)}
    T_cw, inl = fit
    has_d = obs.depth > 0
    p_in = np.zeros(len(obs.uv), bool)
    p_in[has_d] = inl.get('point_rgbd', np.zeros(0, bool))
    p_in[~has_d] = inl.get('point_2d', np.zeros(0, bool))
    n_l = len(obs.seg)
    l_in = (inl['line_2d'] & inl['line_3d']) if n_l else np.zeros(0, bool)
    return T_cw, p_in, l_in


def _refine_pose_native(T_cw0, obs: PoseObservations, cam: Camera, cfg: BAConfig,
                        iterations: int, rounds: int) -> tuple | None:
    """Run `refine_pose`'s fit in C++ (`native.pose_fit`): (T_cw, {block name: inliers}).

    The same blocks as the numpy path (`point_blocks`, `line_blocks`), handed over as
    arrays; None if the kernel gave up (the numpy path then runs).
    """
    T = np.asarray(T_cw0, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f'optimize_pose needs a finite [4, 4] initial pose, got {T.shape}')
    specs = pose_fit_blocks(obs, cfg)
    out = native.pose_fit(T, specs, (cam.fx, cam.fy, cam.cx, cam.cy, cfg.bf, cfg.line_omega,
                                     factors.LINE_3D_EPS), iterations, rounds)
    if out is None:
        return None
    T_cw, inliers, _, _, _, nonfinite = out
    for spec, bad in zip(specs, nonfinite):
        if bad:
            warnings.warn(f'optimize_pose: {bad} of {len(spec[4])} observations of '
                          f'{spec[0]!r} gave non-finite residuals (NaN input, or a point '
                          'behind the camera) and are treated as outliers',
                          RuntimeWarning, stacklevel=3)
    return T_cw, {spec[0]: m for spec, m in zip(specs, inliers)}


# The prior is never an outlier and never down-weighted: a chi2 threshold whose square
# root (the Huber threshold) is finite, so the robust weight stays exactly 1.
_PRIOR_CHI2 = 1e60


def motion_prior(T_cw_pred: np.ndarray, stds: np.ndarray, T_cw: np.ndarray) -> tuple:
    """Return (r [6], J [6, 6]) of the motion prior at T_cw (w.r.t. T <- exp(d) T).

    With D = T_cw T_pred^-1, r = [t_D, vee(R_D - R_D^T) / 2] / stds: the translation and
    the (small-angle) rotation by which the fit leaves the prediction, and J = diag(1 /
    stds), exact at the prediction. csrc/pose_fit.cpp (kind 4) computes the same.
    """
    D = T_cw @ se3_inverse(T_cw_pred)
    R = D[:3, :3]
    r = np.concatenate([D[:3, 3], 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0],
                                                   R[1, 0] - R[0, 1]])]) / stds
    return r, np.diag(1.0 / stds)


def _prior_block(prior) -> ResidualBlock:
    T_pred, stds = prior

    def evaluate(poses, landmarks):
        r, J = motion_prior(T_pred, stds, poses[0])
        return r[None], J[None], None
    return ResidualBlock(evaluate, np.zeros(1, np.int64), np.ones(1), _PRIOR_CHI2,
                         name='motion_prior')


def pose_fit_blocks(obs: PoseObservations, cfg: BAConfig) -> list:
    """Return the non-empty blocks of `refine_pose` as `native.pose_fit` takes them.

    The same terms, in the same order, as `point_blocks` + `line_blocks` build.
    """
    specs = []
    for name, sel, o, row_scale, info, chi2 in _point_terms(cfg.bf, cfg.depth_sigma, obs.uv,
                                                             obs.depth, obs.sigma2):
        specs.append((name, obs.P_w[sel], o, row_scale, info, np.ones(len(sel), bool), chi2))
    n = len(obs.seg)
    if n:
        PQ = np.hstack([obs.L_P, obs.L_Q])
        coeffs = factors.line_coefficients(obs.seg[:, :2], obs.seg[:, 2:])
        s2, s3 = ((None, None) if obs.line_scale is None
                  else (obs.line_scale[:, 0], obs.line_scale[:, 1]))
        specs.append(('line_2d', PQ, coeffs, None, _line_2d_info(n, cfg.line_2d_sigma, s2),
                      np.ones(n, bool), CHI2_95[2]))
        specs.append(('line_3d', PQ, obs.Bp, obs.Bq,
                      _line_info(obs.Bp, obs.Bq, cfg.line_3d_sigma, obs.occluding, s3),
                      np.ones(n, bool), CHI2_95[2]))
    if obs.prior is not None:
        T_pred, stds = obs.prior
        specs.append(('motion_prior', T_pred.reshape(1, 16), (1.0 / stds)[None], None,
                      np.ones(1), np.ones(1, bool), _PRIOR_CHI2))
    return [s + (float(np.sqrt(s[6])),) for s in specs if len(s[4])]


@dataclass
class BAObservations:
    """All observations of a local BA window, one row per (keyframe, landmark) pair."""

    pt_pose: np.ndarray    # [N] pose index
    pt_lm: np.ndarray      # [N] point index into the point group
    pt_uv: np.ndarray      # [N, 2]
    pt_depth: np.ndarray   # [N] (0 = no depth)
    pt_sigma2: np.ndarray  # [N]
    ln_pose: np.ndarray    # [M] pose index
    ln_lm: np.ndarray      # [M] line index into the line group
    ln_seg: np.ndarray     # [M, 4] observed segments ordered like P -> Q
    ln_Bp: np.ndarray      # [M, 3]
    ln_Bq: np.ndarray      # [M, 3]
    ln_occluding: np.ndarray | None = None   # [M] bool: no 3D term (occluding contour)
    ln_scale: np.ndarray | None = None       # [M, 2] 2D / 3D information multipliers


def local_bundle_adjust(poses_cw: np.ndarray, fixed: np.ndarray, points: np.ndarray,
                        lines: np.ndarray, obs: BAObservations, cam: Camera,
                        cfg: BAConfig, iterations: int | None = None) -> tuple:
    """Jointly refine keyframe poses, points and lines (eq. 7) with LM + Schur.

    Args:
        poses_cw: [K, 4, 4] world-to-camera poses; fixed: [K] bool.
        points: [L, 3] world points; lines: [M, 6] world endpoints [P, Q].
        iterations: LM iterations; None uses `cfg.ba_iterations` (local BA).

    Returns:
        (poses_cw [K, 4, 4], points [L, 3], lines [M, 6], point inliers [N] bool,
        line inliers [M_obs] bool, BAResult).
    """
    pblocks = point_blocks(cam, cfg.bf, cfg.depth_sigma, obs.pt_pose, obs.pt_uv,
                           obs.pt_depth, obs.pt_sigma2, lm_idx=obs.pt_lm)
    lblocks = (line_blocks(cam, cfg, obs.ln_pose, obs.ln_seg, obs.ln_Bp, obs.ln_Bq,
                           lm_idx=obs.ln_lm, occluding=obs.ln_occluding, scale=obs.ln_scale)
               if len(obs.ln_seg) else [])
    blocks = [b for b in pblocks + lblocks if len(b)]
    groups = [LandmarkGroup(points.reshape(-1, 3)), LandmarkGroup(lines.reshape(-1, 6))]
    res = bundle_adjust(poses_cw, fixed, groups, blocks,
                        iterations=cfg.ba_iterations if iterations is None else iterations)
    inl = {b.name: m for b, m in zip(blocks, res.inliers)}
    has_d = obs.pt_depth > 0
    p_in = np.zeros(len(obs.pt_uv), bool)
    p_in[has_d] = inl.get('point_rgbd', np.zeros(0, bool))
    p_in[~has_d] = inl.get('point_2d', np.zeros(0, bool))
    l_in = (inl['line_2d'] & inl['line_3d']) if len(obs.ln_seg) else np.zeros(0, bool)
    return (res.poses_cw, res.landmark_groups[0].values, res.landmark_groups[1].values,
            p_in, l_in, res)

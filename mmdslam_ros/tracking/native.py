"""Compiled hot loops of the tracker (paper eqs. 1-8): C++ kernels loaded with ctypes.

The kernels in `csrc/` are plain C ABIs over raw float64 / int64 arrays, compiled once with
g++ (-O3, -march=native) by `cpp_build` (as the rasteriser's) into a cache directory keyed
by the sources, the flags and the CPU; no Python headers are needed and the build takes a
few seconds at first use. Every kernel has a numpy reference in the
module that calls it (the reference always works, and tests hold the two to each other):

- `normal_equations.cpp`: the per-observation normal-equation blocks of BA and the Schur
  complement of the landmarks (reference: `optimizer._BAProblem`, `optimizer._Coupling`);
- `factors.cpp`: the point and line residuals with their Jacobians (eqs. 1-6; reference:
  the functions of `factors`);
- `pose_fit.cpp`: the motion-only fit of one pose to points and lines (reference:
  `optimizer.optimize_pose` over the blocks of `ba_problem.refine_pose`);
- `match_lines.cpp`: predicted map-line segments matched to detected segments (reference:
  `matching.line_candidates` and `matching.match_lines`);
- `line_ransac.cpp`: the RANSAC scoring of 3D lines through a segment's depth samples
  (reference: `features._ransac_inliers`);
- `robust_depth.cpp`: keypoint depths from their windows (reference:
  `features.robust_depth`);
- `match_projection.cpp`: map points matched to keypoints around their projections, from
  a grid of keypoint cells (reference: the k-d tree of `matching.match_by_projection`);
- `line_descriptor.cpp`: the band statistics of the line descriptor (reference:
  `line_descriptor.band_statistics_reference`).

Set MMDSLAM_TRACKING_CPP=0 to use the references, MMDSLAM_CACHE_DIR to move the build
cache; without g++ or when the build fails, `is_available()` is False, `why()` says why,
and the tracker runs on the references after one warning.
"""
from __future__ import annotations

import ctypes
import functools
from pathlib import Path

import numpy as np

from mmdslam_ros import cpp_build

SOURCES = tuple(Path(__file__).with_name('csrc') / name
                for name in ('normal_equations.cpp', 'match_projection.cpp', 'factors.cpp',
                             'robust_depth.cpp', 'match_lines.cpp', 'line_ransac.cpp',
                             'pose_fit.cpp', 'line_descriptor.cpp'))
HEADERS = (Path(__file__).with_name('csrc') / 'binary_match.h',)
# No FMA contraction: the kernels then round like the numpy references, term by term.
FLAGS = ('-O3', '-march=native', '-ffp-contract=off', '-shared', '-fPIC', '-std=c++17')
_status = {'why': ''}
_P = ctypes.c_void_p
_I = ctypes.c_int64


@functools.lru_cache(maxsize=1)
def _library():
    lib = cpp_build.load('tracking_cpp', SOURCES, FLAGS, 'MMDSLAM_TRACKING_CPP',
                         'C++ tracking kernels', 'numpy', _status, HEADERS)
    if lib is None:
        return None
    lib.ne_accumulate.restype = ctypes.c_int
    lib.ne_accumulate.argtypes = [_I, _I, _I] + [_P] * 11
    lib.match_projection.restype = _I
    lib.match_projection.argtypes = [_I, _P, _P, _P, _I, _P, _P, _I, _I, ctypes.c_double,
                                     _P, _P, _P]
    lib.factor_point.restype = None
    lib.factor_point.argtypes = [_I, ctypes.c_int, _P, _P, _P, _P, _P] + \
        [ctypes.c_double] * 5 + [_P] * 4
    lib.factor_line_2d.restype = None
    lib.factor_line_2d.argtypes = [_I, _P, _P, _P, _P, _P] + [ctypes.c_double] * 4 + [_P] * 3
    lib.factor_line_3d.restype = _I
    lib.factor_line_3d.argtypes = [_I, _P, _P, _P, _P, _P, _P, ctypes.c_double,
                                   ctypes.c_double, _P, _P, _P]
    lib.robust_depth.restype = None
    lib.robust_depth.argtypes = [_I, _I, _P, _I, _P, _I, ctypes.c_double, _P]
    lib.match_lines.restype = _I
    lib.match_lines.argtypes = [_I, _P, _P, _I, _P, _P, ctypes.c_double, ctypes.c_double, _I,
                                ctypes.c_double, _P, _P, _P]
    lib.line_ransac.restype = None
    lib.line_ransac.argtypes = [_I, _I, _I, _P, _P, _P, _P, _P, ctypes.c_double, _P]
    lib.pose_fit.restype = ctypes.c_int
    lib.pose_fit.argtypes = [_I] + [_P] * 10 + [_I, _I] + [_P] * 5
    lib.lbd_band_statistics.restype = None
    lib.lbd_band_statistics.argtypes = [_I, _I, _P, _I, _P, _I, _P]
    lib.ne_schur.restype = ctypes.c_int
    lib.ne_schur.argtypes = [_I, _I, _I] + [_P] * 9
    return lib


def is_available() -> bool:
    """Return True when the C++ kernels are built (compiling them on the first call)."""
    return _library() is not None


def why() -> str:
    """Return why the C++ kernels are unavailable ('' when they are available)."""
    _library()
    return _status['why']


def _ptr(a: np.ndarray | None):
    return None if a is None else a.ctypes.data


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _i64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.int64)


def accumulates(m: int, J_lm) -> bool:
    """Return whether `accumulate_block` takes m residual rows and these landmark columns."""
    return 1 <= m <= 3 and (J_lm is None or J_lm.shape[2] in (3, 6))


def accumulate_block(r, J_pose, J_lm, w, kp, kl, Hpp, gp, Hll, gl) -> np.ndarray:
    """Add one block's normal-equation terms in place; return its coupling blocks B.

    Args:
        r: [n, m] residuals; J_pose: [n, m, 6]; J_lm: [n, m, d] or None.
        w: [n] weights (0 = not used); kp: [n] free pose index or -1; kl: [n] free
            landmark index or -1 (ignored without J_lm).
        Hpp [Kf, 6, 6], gp [Kf, 6], Hll [Lf, d, d], gl [Lf, d]: C-contiguous float64,
            added to.

    Returns:
        B [n, 6, d] = J_poseᵀ w J_lm where both are free (zeros elsewhere; [n, 6, 0] without
        landmarks).
    """
    n, m = r.shape
    d = 0 if J_lm is None else J_lm.shape[2]
    B = np.zeros((n, 6, d))
    r, J_pose, w = _f64(r), _f64(J_pose), _f64(w)
    J_lm = None if J_lm is None else _f64(J_lm)
    kp = _i64(kp)
    kl = _i64(kl) if d else None
    if _library().ne_accumulate(n, m, d, _ptr(r), _ptr(J_pose), _ptr(J_lm), _ptr(w), _ptr(kp),
                                _ptr(kl), _ptr(Hpp), _ptr(gp), _ptr(Hll), _ptr(gl), _ptr(B)):
        raise ValueError(f'accumulate_block takes 1-3 residual rows and landmarks of '
                         f'dimension 0, 3 or 6, got {m} and {d}')
    return B


def schur_update(S, b, B, kp, start, obs, Hinv, gl) -> None:
    """Subtract the landmarks' Schur terms from S and add theirs to b, in place.

    S [6·Kf, 6·Kf] -= Σ_l Σ_(o,o') B_o H_l⁻¹ B_o'ᵀ and b [6·Kf] += Σ_o B_o H_l⁻¹ g_l.

    Args:
        S, b: C-contiguous float64 reduced camera system and right-hand side.
        B: [n, 6, d] coupling blocks at free poses kp [n].
        start, obs: the observations of landmark l are obs[start[l]:start[l + 1]].
        Hinv: [Lf, d, d] inverted damped landmark blocks; gl: [Lf, d].
    """
    Lf, d = gl.shape
    if not (S.flags.c_contiguous and b.flags.c_contiguous and S.dtype == b.dtype == np.float64):
        raise ValueError('schur_update needs C-contiguous float64 S and b')
    B, Hinv, gl = _f64(B), _f64(Hinv), _f64(gl)
    kp, start, obs = _i64(kp), _i64(start), _i64(obs)
    Y = np.empty_like(B)
    if _library().ne_schur(Lf, d, len(S) // 6, _ptr(B), _ptr(kp), _ptr(start), _ptr(obs),
                           _ptr(Hinv), _ptr(gl), _ptr(S), _ptr(b), _ptr(Y)):
        raise ValueError(f'schur_update takes landmarks of dimension 3 or 6, got {d}')


def match_projection(uv_pred, desc_map, radius, uv_feat, desc_feat, k: int, max_dist: int,
                     ratio: float) -> tuple:
    """Return (map indices [K], keypoint indices [K], Hamming distances [K]) before conflicts.

    The accepted matches of `matching.match_by_projection` before `resolve_conflicts`: per
    map point the best of its k nearest keypoints inside its radius, by descriptor
    distance, if it is within max_dist and below ratio x the second best.
    """
    L = len(uv_pred)
    uv_pred, radius, uv_feat = _f64(uv_pred), _f64(radius), _f64(uv_feat)
    desc_map = np.ascontiguousarray(desc_map, dtype=np.uint8)
    desc_feat = np.ascontiguousarray(desc_feat, dtype=np.uint8)
    if desc_map.shape[1:] != (32,) or desc_feat.shape[1:] != (32,):
        raise ValueError('match_projection takes 32-byte descriptors')
    q, t, d = (np.empty(L, np.int64) for _ in range(3))
    n = _library().match_projection(L, _ptr(uv_pred), _ptr(desc_map), _ptr(radius),
                                    len(uv_feat), _ptr(uv_feat), _ptr(desc_feat), k,
                                    max_dist, float(ratio), _ptr(q), _ptr(t), _ptr(d))
    if n < 0:
        raise ValueError(f'match_projection takes 1 <= k <= 64 candidates, got {k}')
    return q[:n], t[:n], d[:n]


def lbd_band_statistics(grad, seg, max_samples: int) -> np.ndarray:
    """Return the [M, 72] band statistics of segments [M, 4] on int16 gradients [H, W, 2]."""
    grad = np.ascontiguousarray(grad, dtype=np.int16)
    if grad.ndim != 3 or grad.shape[2] != 2:
        raise ValueError(f'lbd_band_statistics takes [H, W, 2] gradients, got {grad.shape}')
    seg = _f64(seg).reshape(-1, 4)
    out = np.empty((len(seg), 72))
    _library().lbd_band_statistics(grad.shape[0], grad.shape[1], _ptr(grad), len(seg),
                                   _ptr(seg), int(max_samples), _ptr(out))
    return out


def _factor_inputs(poses, pose_idx, landmarks, lm_idx, n):
    poses = _f64(poses).reshape(-1, 4, 4)
    pose_idx = np.zeros(n, np.int64) if len(poses) == 1 and pose_idx is None else \
        _i64(pose_idx)
    return poses, pose_idx, _f64(landmarks), None if lm_idx is None else _i64(lm_idx)


def point_factor(poses, pose_idx, P, lm_idx, obs, fx, fy, cx, cy, bf=0.0, row_scale=None,
                 with_landmarks=True) -> tuple:
    """Evaluate eq. 1 (obs [n, 2]) or eq. 2 (obs [n, 3] = [u, v, u - bf/d]).

    Args:
        poses: [K, 4, 4] T_cw; pose_idx: [n] pose of each observation (None with one pose).
        P: [L, 3] points, row lm_idx[i] for observation i (lm_idx None: row i).
        row_scale: [n] or None; eq. 2's third row becomes (r2 - r0) * row_scale, the
            whitening of `ba_problem.point_blocks`.

    Returns:
        (r [n, m], J_pose [n, m, 6], J_P [n, m, 3] or None); as `factors.point_2d` /
        `factors.point_rgbd`.
    """
    obs = _f64(obs)
    n, m = obs.shape
    poses, pose_idx, P, lm_idx = _factor_inputs(poses, pose_idx, P, lm_idx, n)
    rs = None if row_scale is None else _f64(row_scale)
    r, J_pose = np.empty((n, m)), np.empty((n, m, 6))
    J_P = np.empty((n, m, 3)) if with_landmarks else None
    _library().factor_point(n, int(m == 3), _ptr(poses), _ptr(pose_idx), _ptr(P), _ptr(lm_idx),
                            _ptr(obs), fx, fy, cx, cy, bf, _ptr(rs), _ptr(r), _ptr(J_pose),
                            _ptr(J_P))
    return r, J_pose, J_P


def line_2d_factor(poses, pose_idx, L, lm_idx, lines, fx, fy, cx, cy,
                   with_landmarks=True) -> tuple:
    """Evaluate eq. 3 for lines L [., 6] = [P, Q] observed as image lines [n, 3].

    Returns:
        (r [n, 2], J_pose [n, 2, 6], J_L [n, 2, 6] or None); J_L = [J_P, J_Q] of
        `factors.line_2d`.
    """
    lines = _f64(lines)
    n = len(lines)
    poses, pose_idx, L, lm_idx = _factor_inputs(poses, pose_idx, L, lm_idx, n)
    r, J_pose = np.empty((n, 2)), np.empty((n, 2, 6))
    J_L = np.empty((n, 2, 6)) if with_landmarks else None
    _library().factor_line_2d(n, _ptr(poses), _ptr(pose_idx), _ptr(L), _ptr(lm_idx),
                              _ptr(lines), fx, fy, cx, cy, _ptr(r), _ptr(J_pose), _ptr(J_L))
    return r, J_pose, J_L


def line_3d_factor(poses, pose_idx, L, lm_idx, Bp, Bq, omega, eps,
                   with_landmarks=True) -> tuple:
    """Evaluate eqs. 4-6 for lines L [., 6] = [P, Q] against back-projections Bp, Bq [n, 3].

    Returns:
        (r [n, 2], J_pose [n, 2, 6], J_L [n, 2, 6] or None), as `factors.line_3d`.

    Raises:
        ValueError: a degenerate back-projected segment (Bp == Bq), as `factors.line_3d`.
    """
    Bp, Bq = _f64(Bp), _f64(Bq)
    n = len(Bp)
    poses, pose_idx, L, lm_idx = _factor_inputs(poses, pose_idx, L, lm_idx, n)
    r, J_pose = np.empty((n, 2)), np.empty((n, 2, 6))
    J_L = np.empty((n, 2, 6)) if with_landmarks else None
    bad = _library().factor_line_3d(n, _ptr(poses), _ptr(pose_idx), _ptr(L), _ptr(lm_idx),
                                    _ptr(Bp), _ptr(Bq), omega, eps, _ptr(r), _ptr(J_pose),
                                    _ptr(J_L))
    if bad:
        raise ValueError('line_3d got degenerate back-projected segments (Bp == Bq)')
    return r, J_pose, J_L


def robust_depth(depth: np.ndarray, uv: np.ndarray, radius: int, max_jump: float) -> np.ndarray:
    """Return `features.robust_depth(depth, uv, radius, max_jump)` [N] for float32 depth."""
    if depth.dtype != np.float32 or depth.ndim != 2:
        raise ValueError(f'robust_depth takes [H, W] float32 depth, got {depth.dtype}')
    depth = np.ascontiguousarray(depth)
    uv = _f64(uv)
    out = np.empty(len(uv))
    _library().robust_depth(depth.shape[0], depth.shape[1], _ptr(depth), len(uv), _ptr(uv),
                            int(radius), float(max_jump), _ptr(out))
    return out


def match_lines(seg_pred, desc_map, seg_feat, desc_feat, max_angle_deg: float,
                max_dist: float, max_hamming: int, ratio: float) -> tuple:
    """Return `matching.match_lines`' matches (map, segment, distance) before conflicts."""
    L = len(seg_pred)
    seg_pred, seg_feat = _f64(seg_pred), _f64(seg_feat)
    desc_map = np.ascontiguousarray(desc_map, dtype=np.uint8)
    desc_feat = np.ascontiguousarray(desc_feat, dtype=np.uint8)
    if desc_map.shape[1:] != (32,) or desc_feat.shape[1:] != (32,):
        raise ValueError('match_lines takes 32-byte descriptors')
    q, t, d = (np.empty(L, np.int64) for _ in range(3))
    n = _library().match_lines(L, _ptr(seg_pred), _ptr(desc_map), len(seg_feat), _ptr(seg_feat),
                               _ptr(desc_feat), float(np.deg2rad(max_angle_deg)),
                               float(max_dist), int(max_hamming), float(ratio), _ptr(q),
                               _ptr(t), _ptr(d))
    return q[:n], t[:n], d[:n]


def line_ransac(X, valid, z, i, j, tol: float) -> np.ndarray:
    """Return `features._ransac_inliers(X, valid, z, i, j, tol)` [M, S] bool."""
    X, z = _f64(X), _f64(z)
    M, S = z.shape
    valid = np.ascontiguousarray(valid, dtype=np.uint8)
    i, j = _i64(i), _i64(j)
    out = np.empty((M, S), np.uint8)
    _library().line_ransac(M, S, i.shape[1], _ptr(X), _ptr(valid), _ptr(z), _ptr(i), _ptr(j),
                           float(tol), _ptr(out))
    return out.view(bool)


POSE_BLOCK_KINDS = {'point_rgbd': 0, 'point_2d': 1, 'line_2d': 2, 'line_3d': 3,
                    'motion_prior': 4}


def pose_fit(T_cw0: np.ndarray, blocks: list, params, iterations: int, rounds: int):
    """Run `optimizer.optimize_pose` for the tracking blocks (and the motion prior) in C++.

    Args:
        T_cw0: [4, 4] initial pose.
        blocks: per block (name, landmarks, a, b, info, active, chi2_threshold,
            huber_delta), name a key of POSE_BLOCK_KINDS; landmarks [n, 3] points,
            [n, 6] line endpoints or [n, 16] predicted poses; a, b the observations
            (see csrc/pose_fit.cpp).
        params: (fx, fy, cx, cy, bf, omega, eps).

    Returns:
        (T_cw, inliers per block, chi2 per block, iterations, cost, non-finite counts per
        block), or None when a damped system was not positive definite.
    """
    nb = len(blocks)
    keep = []                                      # the arrays the pointers point into

    def ptrs(arrays):
        arrays = [a if a is None else np.ascontiguousarray(a) for a in arrays]
        keep.extend(arrays)
        return np.array([0 if a is None else a.ctypes.data for a in arrays], np.uint64)
    kind = np.array([POSE_BLOCK_KINDS[b[0]] for b in blocks], np.int64)
    n = np.array([len(b[4]) for b in blocks], np.int64)
    lm = ptrs([_f64(b[1]) for b in blocks])
    a = ptrs([_f64(b[2]) for b in blocks])
    bb = ptrs([None if b[3] is None else _f64(b[3]) for b in blocks])
    info = ptrs([_f64(b[4]) for b in blocks])
    active = ptrs([np.asarray(b[5], dtype=np.uint8) for b in blocks])
    thr = np.array([b[6] for b in blocks], np.float64)
    delta = np.array([b[7] for b in blocks], np.float64)
    inl = [np.empty(k, np.uint8) for k in n]
    chi2 = [np.empty(k) for k in n]
    inl_p, chi2_p = ptrs(inl), ptrs(chi2)
    T = np.array(T_cw0, dtype=np.float64, order='C')
    stats = np.zeros(3)
    nonfinite = np.zeros(nb, np.int64)
    prm = np.asarray(params, dtype=np.float64)
    bad = _library().pose_fit(nb, _ptr(kind), _ptr(n), _ptr(lm), _ptr(a), _ptr(bb), _ptr(info),
                              _ptr(active), _ptr(thr), _ptr(delta), _ptr(prm), int(iterations),
                              int(rounds), _ptr(T), _ptr(inl_p), _ptr(chi2_p), _ptr(stats),
                              _ptr(nonfinite))
    if bad:
        return None
    return T, [m.view(bool) for m in inl], chi2, int(stats[0]), float(stats[1]), nonfinite

"""The tracker's C++ kernels against their numpy references (tracking/native.py)."""
import os
import subprocess
import sys

import numpy as np
import pytest

from mmdslam_ros.tracking import native, optimizer

needs_cpp = pytest.mark.skipif(not native.is_available(),
                               reason=f'C++ kernels unavailable: {native.why()}')


class _Block:
    def __init__(self, n, group):
        self.group = group
        self.n = n

    def __len__(self):
        return self.n


def _random_block(rng, n, m, d, Kf, Lf):
    r = rng.normal(size=(n, m))
    Jp = rng.normal(size=(n, m, 6))
    Jl = None if d == 0 else rng.normal(size=(n, m, d))
    w = rng.uniform(0.1, 2.0, n)
    use = rng.random(n) < 0.8
    w[~use] = 0.0
    kp = rng.integers(-1, Kf, n)          # -1: a fixed pose
    kl = rng.integers(-1, Lf, n)          # -1: a fixed landmark
    return r, Jp, Jl, w, use, kp, kl


@needs_cpp
@pytest.mark.parametrize('m, d', [(2, 3), (3, 3), (2, 6), (3, 0)])
def test_accumulate_block_matches_numpy(m, d):
    rng = np.random.default_rng(m * 10 + d)
    n, Kf, Lf = 300, 4, 50
    r, Jp, Jl, w, use, kp, kl = _random_block(rng, n, m, d, Kf, Lf)
    # The numpy reference reads the problem's summing operators, built as `prepare` does.
    problem = optimizer._BAProblem.__new__(optimizer._BAProblem)
    problem.dims = [max(d, 1)]
    problem.free_lms = [np.arange(Lf)]
    sel_p = np.flatnonzero(use & (kp >= 0))
    sel_l = np.flatnonzero(use & (kl >= 0))
    sel_b = np.flatnonzero(use & (kl >= 0) & (kp >= 0))
    ops = {'pose': optimizer._summing_operator(kp[sel_p], sel_p, (Kf, n)),
           'lm': optimizer._summing_operator(kl[sel_l], sel_l, (Lf, n)),
           'pair': (sel_b,)}
    lin = optimizer._Linearization(r, Jp, Jl, np.zeros(n))
    ref = [np.zeros((Kf, 6, 6)), np.zeros((Kf, 6)), [np.zeros((Lf, max(d, 1), max(d, 1)))],
           [np.zeros((Lf, max(d, 1)))]]
    B_ref = problem._accumulate_numpy(_Block(n, 0), lin, w, ops, *ref)
    out = [np.zeros_like(ref[0]), np.zeros_like(ref[1]), np.zeros_like(ref[2][0]),
           np.zeros_like(ref[3][0])]
    B = native.accumulate_block(r, Jp, Jl, w, kp, kl if d else None, *out)
    np.testing.assert_allclose(out[0], ref[0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out[1], ref[1], rtol=1e-12, atol=1e-12)
    if d == 0:
        assert B_ref is None and B.shape == (n, 6, 0)
        return
    np.testing.assert_allclose(out[2], ref[2][0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out[3], ref[3][0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(B[sel_b], B_ref, rtol=1e-12, atol=1e-12)


@needs_cpp
@pytest.mark.parametrize('d', [3, 6])
def test_schur_update_matches_numpy_pairs(monkeypatch, d):
    rng = np.random.default_rng(d)
    n, Kf, Lf = 400, 5, 60
    kp = rng.integers(0, Kf, n)
    kl = rng.integers(0, Lf, n)
    kl[:3] = 7                            # one landmark seen three times from one pose
    kp[:3] = 2
    B = rng.normal(size=(n, 6, d))
    A = rng.normal(size=(Lf, d, d))
    Hinv = A @ A.transpose(0, 2, 1) + np.eye(d)
    gl = rng.normal(size=(Lf, d))
    coupling = optimizer._Coupling(kp, kl, Kf, Lf)
    S0 = rng.normal(size=(6 * Kf, 6 * Kf))
    b0 = rng.normal(size=6 * Kf)
    S, b = S0.copy(), b0.copy()
    coupling.schur_update(S, b, B, Hinv, gl)
    monkeypatch.setattr(native, 'is_available', lambda: False)
    S_ref, b_ref = S0.copy(), b0.copy()
    coupling.schur_update(S_ref, b_ref, B, Hinv, gl)
    # Both against the definition, landmark by landmark.
    S_def, b_def = S0.copy(), b0.copy()
    for o in range(n):
        Y = B[o] @ Hinv[kl[o]]
        b_def[6 * kp[o]:6 * kp[o] + 6] += Y @ gl[kl[o]]
        for o2 in np.flatnonzero(kl == kl[o]):
            S_def[6 * kp[o]:6 * kp[o] + 6, 6 * kp[o2]:6 * kp[o2] + 6] -= Y @ B[o2].T
    for got in ((S, b), (S_ref, b_ref)):
        np.testing.assert_allclose(got[0], S_def, rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(got[1], b_def, rtol=1e-10, atol=1e-9)


def test_switched_off_and_missing_compiler_fall_back_to_numpy(tmp_path):
    code = ('import warnings, numpy as np\n'
            'from mmdslam_ros.tracking import native\n'
            'with warnings.catch_warnings(record=True) as w:\n'
            '    warnings.simplefilter("always")\n'
            '    print(native.is_available(), repr(native.why()), len(w))\n')
    env = dict(os.environ, MMDSLAM_CACHE_DIR=str(tmp_path), MMDSLAM_TRACKING_CPP='0')
    out = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True,
                         text=True, check=True).stdout
    assert out.startswith('False') and 'MMDSLAM_TRACKING_CPP=0' in out
    env.update(MMDSLAM_TRACKING_CPP='1', CXX=str(tmp_path / 'no-such-g++'))
    out = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True,
                         text=True, check=True).stdout
    assert out.startswith('False') and 'failed' in out and out.strip().endswith('1')


@needs_cpp
@pytest.mark.parametrize('radius', [4.0, 15.0, 'per-point'])
def test_match_by_projection_grid_kernel_matches_the_kd_tree(monkeypatch, radius):
    from mmdslam_ros.tracking import matching
    rng = np.random.default_rng(3)
    N, L = 600, 900
    uv_feat = rng.uniform([0, 0], [640, 480], (N, 2))
    uv_feat[:40] = uv_feat[0] + rng.normal(0, 2.0, (40, 2))   # > k keypoints in one radius
    desc_feat = rng.integers(0, 256, (N, 32), dtype=np.uint8)
    desc_feat[1:6] = desc_feat[0]                               # equal distances: ties
    src = rng.integers(0, N, L)
    uv_pred = uv_feat[src] + rng.normal(0, 3.0, (L, 2))
    desc_map = desc_feat[src].copy()
    flip = rng.integers(0, 32, (L, 6))                          # a few changed bytes each
    desc_map[np.arange(L)[:, None], flip] ^= rng.integers(0, 256, (L, 6), dtype=np.uint8)
    r = rng.uniform(2.0, 20.0, L) if radius == 'per-point' else radius
    got = matching.match_by_projection(uv_pred, desc_map, uv_feat, desc_feat, r, 60, 0.9)
    monkeypatch.setattr(native, 'is_available', lambda: False)
    ref = matching.match_by_projection(uv_pred, desc_map, uv_feat, desc_feat, r, 60, 0.9)
    assert len(ref[0]) > 100
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(a, b)


def _factor_case(rng, n=200, K=3):
    from mmdslam_ros.geometry import se3_exp
    poses = np.stack([se3_exp(rng.normal(0, 0.1, 6)) for _ in range(K)])
    pose_idx = rng.integers(0, K, n)
    L = 150
    lm_idx = rng.integers(0, L, n)
    P = rng.uniform([-1, -1, 1], [1, 1, 4], (L, 3))
    P[:5] = [0.0, 0.0, -2.0]                  # behind every camera: NaN rows
    Q = P + rng.normal(0, 0.3, (L, 3))
    return poses, pose_idx, P, np.hstack([P, Q]), lm_idx


def _assert_same(got, ref):
    for a, b in zip(got, ref):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12, equal_nan=True)


@needs_cpp
@pytest.mark.parametrize('kind', ['point_2d', 'point_rgbd', 'point_rgbd_whitened',
                                  'line_2d', 'line_3d'])
def test_factor_kernels_match_the_numpy_factors(kind):
    from mmdslam_ros.tracking import factors
    rng = np.random.default_rng(len(kind))
    poses, pose_idx, P, L, lm_idx = _factor_case(rng)
    n, cam = len(pose_idx), (500.0, 510.0, 320.0, 240.0)
    T = poses[pose_idx]
    if kind.startswith('point'):
        obs = rng.uniform(0, 600, (n, 3 if 'rgbd' in kind else 2))
        scale = rng.uniform(0.5, 2.0, n) if 'whitened' in kind else None
        fn = factors.point_rgbd if 'rgbd' in kind else factors.point_2d
        ref = list(fn(T, P[lm_idx], obs, *cam, *((40.0,) if 'rgbd' in kind else ())))
        if scale is not None:
            for a in ref:
                a[:, 2] = (a[:, 2] - a[:, 0]) * (scale if a.ndim == 2 else scale[:, None])
        got = native.point_factor(poses, pose_idx, P, lm_idx, obs, *cam, 40.0, scale)
        # Pose-only form: one pose, landmarks given row by row.
        one = native.point_factor(poses[:1], None, P[lm_idx], None, obs, *cam, 40.0, scale,
                                  with_landmarks=False)
        ref_one = list(fn(poses[0], P[lm_idx], obs, *cam, *((40.0,) if 'rgbd' in kind else ())))
        if scale is not None:
            for a in ref_one:
                a[:, 2] = (a[:, 2] - a[:, 0]) * (scale if a.ndim == 2 else scale[:, None])
        _assert_same(one[:2], ref_one[:2])
        assert one[2] is None
    elif kind == 'line_2d':
        seg = rng.uniform(0, 600, (n, 4))
        coeffs = factors.line_coefficients(seg[:, :2], seg[:, 2:])
        r, Jp, JP, JQ = factors.line_2d(T, L[lm_idx, :3], L[lm_idx, 3:], coeffs, *cam)
        ref = (r, Jp, np.concatenate([JP, JQ], axis=2))
        got = native.line_2d_factor(poses, pose_idx, L, lm_idx, coeffs, *cam)
    else:
        Bp = rng.uniform([-1, -1, 1], [1, 1, 4], (n, 3))
        Bq = Bp + rng.normal(0, 0.3, (n, 3))
        r, Jp, JP, JQ = factors.line_3d(T, L[lm_idx, :3], L[lm_idx, 3:], Bp, Bq, 0.5)
        ref = (r, Jp, np.concatenate([JP, JQ], axis=2))
        got = native.line_3d_factor(poses, pose_idx, L, lm_idx, Bp, Bq, 0.5, factors.LINE_3D_EPS)
        Bq[7] = Bp[7]
        with pytest.raises(ValueError, match='degenerate'):
            native.line_3d_factor(poses, pose_idx, L, lm_idx, Bp, Bq, 0.5, 1e-3)
    assert np.isnan(got[0]).any() == np.isnan(ref[0]).any()
    _assert_same(got, ref)


@needs_cpp
def test_robust_depth_kernel_matches_numpy(monkeypatch):
    from mmdslam_ros.tracking import features
    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[:120, :160]
    depth = (1.5 + 0.004 * xx + 0.002 * yy + rng.normal(0, 0.002, xx.shape)).astype(np.float32)
    depth[:, 80:] += 1.0                                     # an edge: refused near it
    depth[rng.random(depth.shape) < 0.2] = 0.0               # holes
    depth[:30, :30] = 0.0                                    # no depth at all
    depth[60:64, 100:104] = 2.0                              # flat: accepted
    # Half-pixel positions too: the window's centre rounds half to even, as np.rint.
    halves = np.floor(rng.uniform(10, 110, (50, 2))) + 0.5
    uv = np.vstack([rng.uniform(-5, 165, (400, 2)) * [1, 0.75], halves,
                    [[101.5, 61.5], [102.5, 62.5], [0.0, 0.0], [159.0, 119.0]]])
    for radius, jump in ((4, 0.04), (2, 0.5), (1, 10.0)):
        got = features.robust_depth(depth, uv, radius, jump)
        with monkeypatch.context() as m:
            m.setattr(native, 'is_available', lambda: False)
            ref = features.robust_depth(depth, uv, radius, jump)
        assert np.count_nonzero(ref) > 20 and np.count_nonzero(ref == 0) > 20
        np.testing.assert_array_equal(got, ref)


@needs_cpp
def test_match_lines_kernel_matches_numpy(monkeypatch):
    from mmdslam_ros.tracking import matching
    rng = np.random.default_rng(6)
    M, L = 90, 120
    p = rng.uniform(0, 640, (M, 2))
    ang = rng.uniform(-np.pi, np.pi, M)
    ang[:10] = ang[0] + rng.normal(0, 0.02, 10)          # near-parallel neighbours
    p[:10] = p[0] + rng.normal(0, 5.0, (10, 2))
    q = p + rng.uniform(30, 200, M)[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    seg_feat = np.hstack([p, q])
    desc_feat = rng.integers(0, 256, (M, 32), dtype=np.uint8)
    src = rng.integers(0, M, L)
    seg_pred = seg_feat[src] + rng.normal(0, 4.0, (L, 4))
    # Predictions shifted along their line: overlapping, or not, past an end.
    shift = rng.uniform(0.0, 1.5, L)[:, None] * (seg_pred[:, 2:] - seg_pred[:, :2])
    seg_pred[:40] += np.hstack([shift, shift])[:40]
    flipped = rng.random(L) < 0.5                         # the prediction runs q -> p
    seg_pred[flipped] = seg_pred[flipped][:, [2, 3, 0, 1]]
    desc_map = desc_feat[src].copy()
    flip = rng.integers(0, 32, (L, 5))
    desc_map[np.arange(L)[:, None], flip] ^= rng.integers(0, 256, (L, 5), dtype=np.uint8)
    args = (seg_pred, desc_map, seg_feat, desc_feat, 10.0, 15.0, 80, 0.9)
    got = matching.match_lines(*args)
    monkeypatch.setattr(native, 'is_available', lambda: False)
    ref = matching.match_lines(*args)
    assert len(ref[0]) > 30
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(a, b)


@needs_cpp
def test_line_ransac_kernel_matches_numpy():
    from mmdslam_ros.tracking import features
    rng = np.random.default_rng(8)
    M, S, H = 60, 48, 16
    # Samples near a 3D line per segment, a quarter of them off it, some without depth.
    a = rng.uniform([-1, -1, 1], [1, 1, 3], (M, 1, 3))
    b = a + rng.normal(0, 0.5, (M, 1, 3))
    t = rng.random((M, S, 1))
    X = a + t * (b - a) + rng.normal(0, 0.004, (M, S, 3))
    off = rng.random((M, S)) < 0.25
    X[off] += rng.normal(0, 0.2, (np.count_nonzero(off), 3))
    z = X[..., 2].copy()
    valid = rng.random((M, S)) < 0.85
    X[~valid], z[~valid] = 0.0, 0.0
    valid[:3] = False                                   # segments without any depth
    i, j = rng.integers(0, S, (M, H)), rng.integers(0, S, (M, H))
    i[5], j[5] = 7, 7                                   # only degenerate hypotheses
    # Two parallel lines with equally many samples: the first of equal counts wins.
    X[6, 24:] = a[6] + np.linspace(0, 1, 24)[:, None] * (b[6] - a[6])
    X[6, :24] = X[6, 24:] + [0.3, 0.0, 0.0]
    valid[6], z[6] = True, X[6, :, 2]
    i[6], j[6] = np.resize([30, 0], H), np.resize([40, 10], H)
    got = native.line_ransac(X, valid, z, i, j, 0.02)
    ref = features._ransac_inliers(X, valid, z, i, j, 0.02)
    assert ref.sum() > M * S // 3 and not ref[:3].any() and not ref[5].any()
    assert ref[6, 24:].all() and not ref[6, :24].any()
    np.testing.assert_array_equal(got, ref)


def _pose_problem(rng):
    from mmdslam_ros.camera import Camera
    from mmdslam_ros.geometry import se3_exp, transform_points
    from mmdslam_ros.tracking.ba_problem import PoseObservations
    cam = Camera(525.0, 525.0, 319.5, 239.5, 640, 480)
    T = se3_exp(rng.normal(0, 0.2, 6))
    n, m = 400, 40
    Pc = rng.uniform([-2, -1.5, 1.0], [2, 1.5, 5.0], (n, 3))
    P_w = transform_points(np.linalg.inv(T), Pc)
    uv = cam.project(Pc) + rng.normal(0, 0.7, (n, 2))
    depth = Pc[:, 2] * (1 + rng.normal(0, 0.003, n))
    depth[rng.random(n) < 0.3] = 0.0                     # 2D rows (eq. 1)
    uv[:30] += rng.uniform(-40, 40, (30, 2))             # outliers
    P_w[30:33] = transform_points(np.linalg.inv(T), -Pc[30:33])   # behind the camera
    sigma2 = 1.2 ** (2.0 * rng.integers(0, 4, n))
    Lp = rng.uniform([-2, -1.5, 1.5], [2, 1.5, 4.0], (m, 3))
    Lq = Lp + rng.normal(0, 0.6, (m, 3))
    seg = np.hstack([cam.project(Lp), cam.project(Lq)]) + rng.normal(0, 0.5, (m, 4))
    Bp = Lp + rng.normal(0, 0.01, (m, 3))
    Bq = Lq + rng.normal(0, 0.01, (m, 3))
    Bp[:4] += 0.5                                        # line outliers
    inv = np.linalg.inv(T)
    obs = PoseObservations(P_w, uv, depth, sigma2, transform_points(inv, Lp),
                           transform_points(inv, Lq), seg, Bp, Bq)
    start = se3_exp(rng.normal(0, 0.01, 6)) @ T
    return cam, obs, start


@needs_cpp
@pytest.mark.parametrize('coarse', [False, True])
@pytest.mark.parametrize('extras', [False, True])
def test_pose_fit_kernel_matches_optimize_pose(monkeypatch, coarse, extras):
    from mmdslam_ros.geometry import se3_exp
    from mmdslam_ros.tracking.ba_problem import refine_pose
    from mmdslam_ros.tracking.config import BAConfig
    cfg = BAConfig()
    for seed in range(4):
        rng = np.random.default_rng(seed)
        cam, obs, start = _pose_problem(rng)
        if extras:   # the motion prior (kind 4)
            obs = obs.with_prior(se3_exp(rng.normal(0, 0.01, 6)) @ start, 0.01, 1.0)
        with pytest.warns(RuntimeWarning, match='behind the camera'):
            got = refine_pose(start, obs, cam, cfg, coarse)
        with monkeypatch.context() as m:
            m.setattr(native, 'is_available', lambda: False)
            with pytest.warns(RuntimeWarning, match='behind the camera'):
                ref = refine_pose(start, obs, cam, cfg, coarse)
        assert not ref[1][:33].all() and ref[1][33:].mean() > 0.9 and not ref[2][:4].any()
        np.testing.assert_allclose(got[0], ref[0], atol=1e-12)
        np.testing.assert_array_equal(got[1], ref[1])
        np.testing.assert_array_equal(got[2], ref[2])


@needs_cpp
def test_pose_fit_kernel_takes_the_same_lm_steps(monkeypatch):
    from mmdslam_ros.tracking import ba_problem as bp
    from mmdslam_ros.tracking.config import BAConfig
    from mmdslam_ros.tracking.optimizer import optimize_pose
    cfg = BAConfig(line_omega=0.5)        # the endpoint term d_P in play (default 0)
    cam, obs, start = _pose_problem(np.random.default_rng(11))
    params = (cam.fx, cam.fy, cam.cx, cam.cy, cfg.bf, cfg.line_omega, 1e-3)
    monkeypatch.setattr(native, 'is_available', lambda: False)
    blocks = [b for b in bp.point_blocks(cam, cfg.bf, cfg.depth_sigma, 0, obs.uv, obs.depth,
                                         obs.sigma2, P_w=obs.P_w)
              + bp.line_blocks(cam, cfg, 0, obs.seg, obs.Bp, obs.Bq, L_P=obs.L_P,
                               L_Q=obs.L_Q) if len(b)]
    specs = bp.pose_fit_blocks(obs, cfg)
    assert [s[0] for s in specs] == [b.name for b in blocks]
    for iterations, rounds in ((10, 4), (3, 3), (2, 2), (5, 1)):
        with pytest.warns(RuntimeWarning):
            ref = optimize_pose(start, blocks, iterations, rounds)
        T, inl, chi2, its, cost, bad = native.pose_fit(start, specs, params, iterations, rounds)
        # Same steps; the rounding of the sums may move the stopping point within the stop
        # rule's 1e-5 step, which here stays below 1e-8.
        assert its == ref.n_iterations and cost == pytest.approx(ref.final_cost, rel=1e-6)
        np.testing.assert_allclose(T, ref.T_cw, atol=1e-8)
        assert sum(bad) == 3                             # the points behind the camera
        for a, b, c, d in zip(inl, ref.inliers, chi2, ref.chi2):
            np.testing.assert_array_equal(a, b)
            np.testing.assert_allclose(c, d, rtol=1e-5)


def test_bundle_adjust_takes_blocks_the_kernels_do_not(monkeypatch):
    # A 4-row residual (no kernel size) goes through the numpy path of the same solve.
    from mmdslam_ros.tracking.optimizer import LandmarkGroup, ResidualBlock, bundle_adjust
    rng = np.random.default_rng(9)
    target = rng.normal(size=(20, 4))

    def evaluate(poses, landmarks):
        X = landmarks[np.arange(20) % 5]
        r = np.column_stack([X, X.sum(1)]) - target
        J_lm = np.zeros((20, 4, 3))
        J_lm[:, :3] = np.eye(3)
        J_lm[:, 3] = 1.0
        return r, np.zeros((20, 4, 6)), J_lm
    block = ResidualBlock(evaluate, np.zeros(20, np.int64), np.ones(20), 1e9,
                          lm_idx=np.arange(20) % 5)
    res = bundle_adjust(np.eye(4)[None], np.array([True]), [LandmarkGroup(np.zeros((5, 3)))],
                        [block], iterations=20, robust=False)
    monkeypatch.setattr(native, 'is_available', lambda: False)
    ref = bundle_adjust(np.eye(4)[None], np.array([True]), [LandmarkGroup(np.zeros((5, 3)))],
                        [block], iterations=20, robust=False)
    np.testing.assert_allclose(res.landmark_groups[0].values, ref.landmark_groups[0].values,
                               atol=1e-12)
    assert res.cost_history[-1] < res.cost_history[0]


@needs_cpp
def test_match_by_projection_kernel_with_odd_input(monkeypatch):
    from mmdslam_ros.tracking import matching
    rng = np.random.default_rng(12)
    # Keypoints spread over 1e7 px (a grid of radius-wide cells would not fit in memory)
    # and predictions that are not finite (the k-d tree refuses them): no match for those,
    # the rest as the k-d tree matches them.
    uv_feat = np.vstack([rng.uniform(0, 640, (300, 2)), [[1e7, -1e7], [-3e6, 5e6]]])
    desc_feat = rng.integers(0, 256, (len(uv_feat), 32), dtype=np.uint8)
    src = rng.integers(0, len(uv_feat), 200)
    uv_pred = uv_feat[src] + rng.normal(0, 1.0, (200, 2))
    uv_pred[:10] = np.nan
    uv_pred[10:12] = np.inf
    got = matching.match_by_projection(uv_pred, desc_feat[src], uv_feat, desc_feat, 2.0)
    monkeypatch.setattr(native, 'is_available', lambda: False)
    ref = matching.match_by_projection(uv_pred[12:], desc_feat[src[12:]], uv_feat, desc_feat,
                                       2.0)
    assert len(ref[0]) > 100
    np.testing.assert_array_equal(got[0], ref[0] + 12)
    for a, b in zip(got[1:], ref[1:]):
        np.testing.assert_array_equal(a, b)
    depth = np.ones((48, 64), np.float32)
    uv = np.array([[np.nan, 3.0], [5.0, np.inf], [10.0, 10.0]])
    monkeypatch.undo()
    np.testing.assert_array_equal(native.robust_depth(depth, uv, 2, 0.04), [0.0, 0.0, 1.0])

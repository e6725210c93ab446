"""Residuals and analytic Jacobians of tracking/factors.py against finite differences."""
import numpy as np
import pytest

from mmdslam_ros.geometry import se3_exp, se3_inverse, transform_points
from mmdslam_ros.tracking import factors
from mmdslam_ros.tracking.optimizer import optimize_pose

FX, FY, CX, CY, BF = 525.0, 520.0, 319.5, 239.5, 40.0


def random_pose(rng):
    """Return a random T_cw [4, 4]."""
    return se3_exp(np.concatenate([rng.normal(0, 1.0, 3), rng.normal(0, 0.8, 3)]))


def points_in_front(rng, T_cw, n):
    """Return world points [n, 3] that lie 1–5 m in front of camera T_cw."""
    z = rng.uniform(1.0, 5.0, n)
    X_c = np.column_stack([rng.uniform(-0.5, 0.5, n) * z, rng.uniform(-0.4, 0.4, n) * z, z])
    return transform_points(se3_inverse(T_cw), X_c)


def numeric_pose_jacobian(f, T_cw, eps=1e-6):
    """Return ∂f/∂δ [N, m, 6] of f(T_cw) -> [N, m] by central differences on the left."""
    cols = []
    for i in range(6):
        d = np.zeros(6)
        d[i] = eps
        cols.append((f(se3_exp(d) @ T_cw) - f(se3_exp(-d) @ T_cw)) / (2 * eps))
    return np.stack(cols, axis=-1)


def numeric_point_jacobian(f, X, eps=1e-6):
    """Return ∂f/∂X [N, m, 3] of f(X [N, 3]) -> [N, m] by central differences."""
    cols = []
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        cols.append((f(X + d) - f(X - d)) / (2 * eps))
    return np.stack(cols, axis=-1)


def assert_jacobian(analytic, numeric):
    scale = max(1.0, np.abs(numeric).max())
    np.testing.assert_allclose(analytic, numeric, atol=1e-5 * scale, rtol=1e-5)


def test_point_2d_jacobians_and_zero_residual():
    rng = np.random.default_rng(0)
    for _ in range(3):
        T = random_pose(rng)
        P = points_in_front(rng, T, 50)
        uv_true = (transform_points(T, P) @ np.diag([FX, FY, 1.0]).T)
        uv_true = uv_true[:, :2] / uv_true[:, 2:] + [CX, CY]
        r, _, _ = factors.point_2d(T, P, uv_true, FX, FY, CX, CY)
        np.testing.assert_allclose(r, 0.0, atol=1e-9)
        uv = uv_true + rng.normal(0, 3.0, uv_true.shape)
        r, J_pose, J_P = factors.point_2d(T, P, uv, FX, FY, CX, CY)
        assert r.shape == (50, 2) and J_pose.shape == (50, 2, 6) and J_P.shape == (50, 2, 3)
        assert_jacobian(J_pose, numeric_pose_jacobian(
            lambda Tp: factors.point_2d(Tp, P, uv, FX, FY, CX, CY)[0], T))
        assert_jacobian(J_P, numeric_point_jacobian(
            lambda X: factors.point_2d(T, X, uv, FX, FY, CX, CY)[0], P))


def test_point_rgbd_jacobians_and_zero_residual():
    rng = np.random.default_rng(1)
    for _ in range(3):
        T = random_pose(rng)
        P = points_in_front(rng, T, 50)
        X_c = transform_points(T, P)
        uv = np.column_stack([FX * X_c[:, 0] / X_c[:, 2] + CX, FY * X_c[:, 1] / X_c[:, 2] + CY])
        uvr = factors.virtual_right(uv, X_c[:, 2], BF)
        r, _, _ = factors.point_rgbd(T, P, uvr, FX, FY, CX, CY, BF)
        np.testing.assert_allclose(r, 0.0, atol=1e-9)
        # The third row is fx·(x − b)/z + cx with b = bf/fx, as eq. 2 writes it.
        b = BF / FX
        np.testing.assert_allclose(uvr[:, 2], FX * (X_c[:, 0] - b) / X_c[:, 2] + CX)
        obs = uvr + rng.normal(0, 2.0, uvr.shape)
        r, J_pose, J_P = factors.point_rgbd(T, P, obs, FX, FY, CX, CY, BF)
        assert r.shape == (50, 3)
        assert_jacobian(J_pose, numeric_pose_jacobian(
            lambda Tp: factors.point_rgbd(Tp, P, obs, FX, FY, CX, CY, BF)[0], T))
        assert_jacobian(J_P, numeric_point_jacobian(
            lambda X: factors.point_rgbd(T, X, obs, FX, FY, CX, CY, BF)[0], P))


def test_point_factors_accept_a_pose_per_observation():
    rng = np.random.default_rng(2)
    Ts = np.stack([random_pose(rng) for _ in range(6)])
    P = np.vstack([points_in_front(rng, T, 1) for T in Ts])
    uv = rng.uniform(0, 640, (6, 2))
    r, J_pose, J_P = factors.point_2d(Ts, P, uv, FX, FY, CX, CY)
    for i, T in enumerate(Ts):
        ri, Jpi, JPi = factors.point_2d(T, P[i:i + 1], uv[i:i + 1], FX, FY, CX, CY)
        np.testing.assert_allclose(r[i], ri[0])
        np.testing.assert_allclose(J_pose[i], Jpi[0])
        np.testing.assert_allclose(J_P[i], JPi[0])


def project(T, X):
    X_c = transform_points(T, X)
    return np.column_stack([FX * X_c[:, 0] / X_c[:, 2] + CX, FY * X_c[:, 1] / X_c[:, 2] + CY])


def test_line_coefficients_normalised_and_zero_on_the_line():
    rng = np.random.default_rng(3)
    p = rng.uniform(0, 640, (40, 2))
    q = rng.uniform(0, 640, (40, 2))
    lc = factors.line_coefficients(p, q)
    np.testing.assert_allclose(np.linalg.norm(lc[:, :2], axis=1), 1.0)
    s = rng.uniform(-1.0, 2.0, (40, 1))
    on_line = p + s * (q - p)
    np.testing.assert_allclose(np.einsum('nk,nk->n', lc[:, :2], on_line) + lc[:, 2], 0.0,
                               atol=1e-9)
    # A point moved by 3 px along the normal is 3 px away.
    off = on_line + 3.0 * lc[:, :2]
    np.testing.assert_allclose(np.einsum('nk,nk->n', lc[:, :2], off) + lc[:, 2], 3.0)
    with pytest.raises(ValueError, match='degenerate'):
        factors.line_coefficients(p[:1], p[:1])


def test_line_2d_jacobians_and_zero_residual():
    rng = np.random.default_rng(4)
    for _ in range(3):
        T = random_pose(rng)
        P = points_in_front(rng, T, 30)
        Q = points_in_front(rng, T, 30)
        # Observed endpoints anywhere along the projected line: eq. 3 is zero for all.
        p, q = project(T, P), project(T, Q)
        s = rng.uniform(-0.3, 0.3, (30, 1))
        lc = factors.line_coefficients(p + s * (q - p), q + s * (q - p))
        r, _, _, _ = factors.line_2d(T, P, Q, lc, FX, FY, CX, CY)
        np.testing.assert_allclose(r, 0.0, atol=1e-7)
        lc = factors.line_coefficients(p + rng.normal(0, 4, p.shape),
                                       q + rng.normal(0, 4, q.shape))
        r, J_pose, J_P, J_Q = factors.line_2d(T, P, Q, lc, FX, FY, CX, CY)
        assert r.shape == (30, 2) and J_P.shape == (30, 2, 3)
        assert_jacobian(J_pose, numeric_pose_jacobian(
            lambda Tp: factors.line_2d(Tp, P, Q, lc, FX, FY, CX, CY)[0], T))
        assert_jacobian(J_P, numeric_point_jacobian(
            lambda X: factors.line_2d(T, X, Q, lc, FX, FY, CX, CY)[0], P))
        assert_jacobian(J_Q, numeric_point_jacobian(
            lambda X: factors.line_2d(T, P, X, lc, FX, FY, CX, CY)[0], Q))
        assert np.all(J_P[:, 1] == 0) and np.all(J_Q[:, 0] == 0)


def test_line_3d_jacobians_and_zero_residual():
    rng = np.random.default_rng(5)
    omega = 0.5
    for _ in range(3):
        T = random_pose(rng)
        P = points_in_front(rng, T, 30)
        Q = points_in_front(rng, T, 30)
        Bp, Bq = transform_points(T, P), transform_points(T, Q)
        r, _, _, _ = factors.line_3d(T, P, Q, Bp, Bq, omega)
        np.testing.assert_allclose(r, 0.0, atol=1e-12)
        # Endpoints slid along the observed line have d_3D = 0, so r = ω·d_P exactly.
        shift = rng.uniform(-0.2, 0.2, (30, 1)) * (Bq - Bp)
        moved = transform_points(se3_inverse(T), Bp + shift)
        r, _, _, _ = factors.line_3d(T, moved, Q, Bp, Bq, omega, eps=0.0)
        np.testing.assert_allclose(r[:, 0], omega * np.linalg.norm(shift, axis=1), atol=1e-9)
        # The default rounding of the norms' kink changes each distance by less than eps.
        r_eps, _, _, _ = factors.line_3d(T, moved, Q, Bp, Bq, omega)
        assert np.all(np.abs(r_eps - r) <= (1 + omega) * factors.LINE_3D_EPS)
        Bp_obs = Bp + rng.normal(0, 0.05, Bp.shape)
        Bq_obs = Bq + rng.normal(0, 0.05, Bq.shape)
        for eps in (0.0, factors.LINE_3D_EPS, 0.02):
            r, J_pose, J_P, J_Q = factors.line_3d(T, P, Q, Bp_obs, Bq_obs, omega, eps)
            assert np.all(r > 0)
            assert_jacobian(J_pose, numeric_pose_jacobian(
                lambda Tp: factors.line_3d(Tp, P, Q, Bp_obs, Bq_obs, omega, eps)[0], T))
            assert_jacobian(J_P, numeric_point_jacobian(
                lambda X: factors.line_3d(T, X, Q, Bp_obs, Bq_obs, omega, eps)[0], P))
            assert_jacobian(J_Q, numeric_point_jacobian(
                lambda X: factors.line_3d(T, P, X, Bp_obs, Bq_obs, omega, eps)[0], Q))


def test_line_3d_distance_is_the_point_to_line_distance():
    # X at height h above the segment's line: d_3D = h whatever the segment's length.
    T = np.eye(4)
    Bp = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 2.0]])
    Bq = np.array([[1.0, 0.0, 2.0], [5.0, 0.0, 2.0]])
    X = np.array([[0.5, 0.3, 2.0], [0.5, 0.3, 2.0]])
    r, _, _, _ = factors.line_3d(T, X, X, Bp, Bq, 0.0, eps=0.0)
    np.testing.assert_allclose(r, 0.3)


def test_blocks_wrap_factors_for_the_optimiser():
    rng = np.random.default_rng(6)
    T = random_pose(rng)
    P = points_in_front(rng, T, 40)
    uv = project(T, P) + rng.normal(0, 1.0, (40, 2))
    block = factors.point_2d_block(uv, FX, FY, CX, CY, info=np.full(40, 2.0), points_w=P)
    r, J_pose, J_lm = block.evaluate(T[None], None)
    expected = factors.point_2d(T, P, uv, FX, FY, CX, CY)
    np.testing.assert_allclose(r, expected[0])
    np.testing.assert_allclose(J_pose, expected[1])
    assert block.chi2_threshold == pytest.approx(5.991)
    assert block.huber_delta == pytest.approx(np.sqrt(5.991))
    # Bundle-adjustment form: poses [K] and landmarks [L] indexed per observation.
    poses = np.stack([np.eye(4), T])
    ba = factors.point_2d_block(uv, FX, FY, CX, CY, pose_idx=np.ones(40, int),
                                lm_idx=np.arange(40)[::-1])
    r, _, J_lm = ba.evaluate(poses, P[::-1])
    np.testing.assert_allclose(r, expected[0], atol=1e-9)
    np.testing.assert_allclose(J_lm, expected[2], atol=1e-9)
    with pytest.raises(ValueError, match='landmarks'):
        factors.point_2d_block(uv, FX, FY, CX, CY)
    with pytest.raises(ValueError, match='positive depths'):
        factors.virtual_right(uv, np.r_[np.full(39, 2.0), np.nan], BF)


def test_line_blocks_pose_only_recover_pose():
    rng = np.random.default_rng(7)
    T = random_pose(rng)
    P = points_in_front(rng, T, 40)
    Q = points_in_front(rng, T, 40)
    lines_w = np.hstack([P, Q])
    lc = factors.line_coefficients(project(T, P), project(T, Q))
    b2 = factors.line_2d_block(lc, FX, FY, CX, CY, lines_w=lines_w)
    b3 = factors.line_3d_block(transform_points(T, P), transform_points(T, Q), 0.3,
                               info=1e4, lines_w=lines_w)
    T0 = se3_exp(np.array([0.03, -0.02, 0.04, 0.02, -0.03, 0.01])) @ T
    result = optimize_pose(T0, [b2, b3])
    np.testing.assert_allclose(result.T_cw, T, atol=1e-6)


def test_points_behind_the_camera_give_nan_rows():
    T = np.eye(4)
    P = np.array([[0.1, 0.2, 2.0], [0.1, 0.2, -2.0], [0.0, 0.0, 0.0]])
    uv = np.full((3, 2), 300.0)
    for r, J_pose, J_P in (factors.point_2d(T, P, uv, FX, FY, CX, CY),
                           factors.point_rgbd(T, P, np.full((3, 3), 300.0), FX, FY, CX, CY,
                                              BF)):
        assert np.isfinite(r[0]).all() and np.isfinite(J_pose[0]).all()
        assert np.isnan(r[1:]).all() and np.isnan(J_P[1:]).all()
    lc = factors.line_coefficients(np.array([[0.0, 0.0]] * 3), np.array([[5.0, 1.0]] * 3))
    r, _, _, _ = factors.line_2d(T, P, P[[0, 0, 0]], lc, FX, FY, CX, CY)
    assert np.isfinite(r[0]).all() and np.isnan(r[1:, 0]).all() and np.isfinite(r[:, 1]).all()

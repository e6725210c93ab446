"""LM pose optimisation, bundle adjustment and the Huber kernel (tracking/optimizer.py)."""
import numpy as np
import pytest

from mmdslam_ros.geometry import se3_exp, se3_inverse, se3_log, transform_points
from mmdslam_ros.tracking import factors
from mmdslam_ros.tracking.optimizer import (
    LandmarkGroup,
    ResidualBlock,
    build_normal_equations,
    bundle_adjust,
    optimize_pose,
    solve_dense,
    solve_schur,
)
from mmdslam_ros.tracking.robust import CHI2_95, huber_weights, robust_cost

FX, FY, CX, CY, BF = 525.0, 525.0, 319.5, 239.5, 40.0
W, H = 640, 480


def look_pose(rng, centre=np.array([0.0, 0.0, 4.0])):
    """Return a T_cw near the origin, looking roughly at `centre`."""
    return se3_exp(np.concatenate([rng.normal(0, 0.3, 3), rng.normal(0, 0.08, 3)]))


def scene_points(rng, n):
    return np.column_stack([rng.uniform(-2.5, 2.5, n), rng.uniform(-2, 2, n),
                            rng.uniform(3, 7, n)])


def scene_lines(rng, n):
    P = scene_points(rng, n)
    return P, P + rng.normal(0, 0.6, (n, 3))


def project(T, X):
    X_c = transform_points(T, X)
    return np.column_stack([FX * X_c[:, 0] / X_c[:, 2] + CX, FY * X_c[:, 1] / X_c[:, 2] + CY])


def pose_error(T, T_ref):
    """Return (translation error m, rotation error deg) of T against T_ref."""
    xi = se3_log(T @ se3_inverse(T_ref))
    return np.linalg.norm(se3_inverse(T)[:3, 3] - se3_inverse(T_ref)[:3, 3]), \
        np.degrees(np.linalg.norm(xi[3:]))


def perturb(T, trans=0.05, deg=3.0, seed=0):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    direction = rng.normal(size=3)
    xi = np.concatenate([trans * direction / np.linalg.norm(direction),
                         np.radians(deg) * axis / np.linalg.norm(axis)])
    return se3_exp(xi) @ T


def pose_blocks(rng, T, n_points=300, n_lines=40, noise_px=0.0, noise_m=0.0):
    """Observations of a random scene from T as pose-only blocks (2D, RGB-D, 2D/3D lines)."""
    P = scene_points(rng, n_points)
    uv = project(T, P) + rng.normal(0, 1, (n_points, 2)) * noise_px
    depth = transform_points(T, P)[:, 2]
    half = n_points // 2
    uvr = factors.virtual_right(project(T, P[half:]), depth[half:], BF)
    uvr += rng.normal(0, 1, uvr.shape) * noise_px
    Lp, Lq = scene_lines(rng, n_lines)
    lp = project(T, Lp) + rng.normal(0, 1, (n_lines, 2)) * noise_px
    lq = project(T, Lq) + rng.normal(0, 1, (n_lines, 2)) * noise_px
    Bp = transform_points(T, Lp) + rng.normal(0, 1, (n_lines, 3)) * noise_m
    Bq = transform_points(T, Lq) + rng.normal(0, 1, (n_lines, 3)) * noise_m
    lines_w = np.hstack([Lp, Lq])
    return [
        factors.point_2d_block(uv[:half], FX, FY, CX, CY, points_w=P[:half]),
        factors.point_rgbd_block(uvr, FX, FY, CX, CY, BF, points_w=P[half:]),
        factors.line_2d_block(factors.line_coefficients(lp, lq), FX, FY, CX, CY,
                              lines_w=lines_w),
        factors.line_3d_block(Bp, Bq, 0.3, info=1.0 / max(noise_m, 0.01) ** 2,
                              lines_w=lines_w),
    ]


def test_huber_weights_and_cost():
    delta = np.sqrt(CHI2_95[2])
    chi2 = np.array([0.0, 1.0, 5.0, 5.991, 6.5, 100.0, 1e6])
    w = huber_weights(chi2, delta)
    inside = np.sqrt(chi2) <= delta
    np.testing.assert_array_equal(w[inside], 1.0)
    np.testing.assert_allclose(w[~inside], delta / np.sqrt(chi2[~inside]))
    cost = robust_cost(chi2, delta)
    np.testing.assert_allclose(cost[inside], chi2[inside])
    np.testing.assert_allclose(cost[~inside], 2 * delta * np.sqrt(chi2[~inside]) - delta ** 2)
    # ρ'(s) is the IRLS weight: check by differentiating the cost numerically.
    s = np.array([2.0, 30.0])
    num = (robust_cost(s + 1e-6, delta) - robust_cost(s - 1e-6, delta)) / 2e-6
    np.testing.assert_allclose(num, huber_weights(s, delta), rtol=1e-6)
    assert CHI2_95 == {1: 3.841, 2: 5.991, 3: 7.815}


@pytest.mark.parametrize('which', ['point_2d', 'point_rgbd', 'lines', 'all'])
def test_optimize_pose_recovers_perturbed_pose_noise_free(which):
    rng = np.random.default_rng(10)
    T = look_pose(rng)
    blocks = pose_blocks(rng, T)
    chosen = {'point_2d': blocks[:1], 'point_rgbd': blocks[1:2], 'lines': blocks[2:],
              'all': blocks}[which]
    result = optimize_pose(perturb(T), chosen)
    dt, dr = pose_error(result.T_cw, T)
    assert dt < 1e-7 and dr < 1e-6
    assert all(m.all() for m in result.inliers)
    assert result.final_cost < 1e-8


def test_optimize_pose_with_noise_is_accurate():
    rng = np.random.default_rng(11)
    errors = []
    for seed in range(3):
        T = look_pose(rng)
        blocks = pose_blocks(rng, T, noise_px=1.0, noise_m=0.01)
        result = optimize_pose(perturb(T, seed=seed), blocks)
        errors.append(pose_error(result.T_cw, T))
        # Unit-variance pixel noise: about 5 % of point observations exceed the 95 %
        # threshold. (The 3D line error is a sum of norms, not chi-square distributed.)
        for inliers in result.inliers[:2]:
            assert 0.88 < inliers.mean() <= 1.0
    errors = np.array(errors)
    assert errors[:, 0].max() < 0.01 and errors[:, 1].max() < 0.15


def test_optimize_pose_flags_planted_outliers():
    rng = np.random.default_rng(12)
    T = look_pose(rng)
    n = 600
    P = scene_points(rng, n)
    uv = project(T, P) + rng.normal(0, 1, (n, 2))
    bad = rng.random(n) < 0.2
    # Gross outliers: 15–60 px away, in random directions.
    angle = rng.uniform(0, 2 * np.pi, n)
    mag = rng.uniform(15, 60, n)
    uv[bad] += np.column_stack([np.cos(angle), np.sin(angle)])[bad] * mag[bad, None]
    block = factors.point_2d_block(uv, FX, FY, CX, CY, points_w=P)
    result = optimize_pose(perturb(T), [block])
    dt, dr = pose_error(result.T_cw, T)
    assert dt < 0.01 and dr < 0.15
    inl = result.inliers[0]
    assert not inl[bad].any()
    assert inl[~bad].mean() > 0.9
    np.testing.assert_array_equal(inl, result.chi2[0] <= CHI2_95[2])


def test_optimize_pose_treats_non_finite_observations_as_outliers():
    rng = np.random.default_rng(13)
    T = look_pose(rng)
    P = scene_points(rng, 100)
    uv = project(T, P)
    uv[:5] = np.nan
    block = factors.point_2d_block(uv, FX, FY, CX, CY, points_w=P)
    with pytest.warns(RuntimeWarning, match='non-finite'):
        result = optimize_pose(perturb(T), [block])
    assert not result.inliers[0][:5].any() and result.inliers[0][5:].all()
    assert pose_error(result.T_cw, T)[0] < 1e-7


def test_optimize_pose_honours_inactive_observations():
    rng = np.random.default_rng(14)
    T = look_pose(rng)
    P = scene_points(rng, 100)
    uv = project(T, P)
    uv[:30] += 200.0  # wrong, but switched off
    active = np.arange(100) >= 30
    block = factors.point_2d_block(uv, FX, FY, CX, CY, points_w=P, active=active)
    result = optimize_pose(perturb(T), [block], rounds=1)
    assert pose_error(result.T_cw, T)[0] < 1e-7
    assert not result.inliers[0][:30].any()


def test_residual_block_rejects_mismatched_sizes():
    evaluate = lambda poses, lms: (np.zeros((3, 2)), np.zeros((3, 2, 6)), None)  # noqa: E731
    with pytest.raises(ValueError, match='lm_idx'):
        ResidualBlock(evaluate, np.zeros(4, int), np.ones(4), 5.991, lm_idx=np.zeros(3, int))
    block = ResidualBlock(evaluate, np.zeros(4, int), np.ones(4), 5.991, name='short')
    with pytest.raises(ValueError, match='short'):
        optimize_pose(np.eye(4), [block])


# ------------------------------------------------------------------------ bundle adjustment


def ba_problem(rng, n_poses=5, n_points=200, n_lines=30, noise_px=0.0):
    """Return (true poses, true points, true lines [L, 6], blocks) of a synthetic BA."""
    poses = np.stack([np.eye(4)] + [look_pose(rng) for _ in range(n_poses - 1)])
    P = scene_points(rng, n_points)
    Lp, Lq = scene_lines(rng, n_lines)
    lines = np.hstack([Lp, Lq])
    k_pt = np.repeat(np.arange(n_poses), n_points)
    i_pt = np.tile(np.arange(n_points), n_poses)
    k_ln = np.repeat(np.arange(n_poses), n_lines)
    i_ln = np.tile(np.arange(n_lines), n_poses)
    Ts = poses[k_pt]
    X_c = np.einsum('nij,nj->ni', Ts[:, :3, :3], P[i_pt]) + Ts[:, :3, 3]
    uv = np.column_stack([FX * X_c[:, 0] / X_c[:, 2] + CX, FY * X_c[:, 1] / X_c[:, 2] + CY])
    uv += rng.normal(0, 1, uv.shape) * noise_px
    mono = rng.random(len(uv)) < 0.3
    uvr = np.column_stack([uv, uv[:, 0] - BF / X_c[:, 2]])
    lp = np.vstack([project(poses[k], Lp) for k in range(n_poses)])
    lq = np.vstack([project(poses[k], Lq) for k in range(n_poses)])
    Bp = np.vstack([transform_points(poses[k], Lp) for k in range(n_poses)])
    Bq = np.vstack([transform_points(poses[k], Lq) for k in range(n_poses)])
    blocks = [
        factors.point_2d_block(uv[mono], FX, FY, CX, CY, pose_idx=k_pt[mono],
                               lm_idx=i_pt[mono], group=0),
        factors.point_rgbd_block(uvr[~mono], FX, FY, CX, CY, BF, pose_idx=k_pt[~mono],
                                 lm_idx=i_pt[~mono], group=0),
        factors.line_2d_block(factors.line_coefficients(lp, lq), FX, FY, CX, CY,
                              pose_idx=k_ln, lm_idx=i_ln, group=1),
        factors.line_3d_block(Bp, Bq, 0.5, info=1e4, pose_idx=k_ln, lm_idx=i_ln, group=1),
    ]
    return poses, P, lines, blocks


def perturbed_start(rng, poses, P, lines, fixed):
    start = np.stack([T if f else perturb(T, 0.05, 2.0, seed=int(rng.integers(1 << 30)))
                      for T, f in zip(poses, fixed)])
    return start, P + rng.normal(0, 0.03, P.shape), lines + rng.normal(0, 0.03, lines.shape)


def test_bundle_adjust_converges_to_ground_truth():
    rng = np.random.default_rng(20)
    poses, P, lines, blocks = ba_problem(rng)
    fixed = np.zeros(len(poses), bool)
    fixed[0] = True
    start, P0, L0 = perturbed_start(rng, poses, P, lines, fixed)
    # The 3D line error is a sum of norms, whose kink at zero slows LM's endgame: give it
    # enough iterations to reach the exact solution.
    result = bundle_adjust(start, fixed, [LandmarkGroup(P0), LandmarkGroup(L0)], blocks,
                           iterations=80)
    np.testing.assert_array_equal(result.poses_cw[0], poses[0])
    for T, T_ref in zip(result.poses_cw, poses):
        dt, dr = pose_error(T, T_ref)
        assert dt < 1e-6 and dr < 1e-5
    np.testing.assert_allclose(result.landmark_groups[0].values, P, atol=1e-6)
    np.testing.assert_allclose(result.landmark_groups[1].values, lines, atol=1e-4)
    history = np.array(result.cost_history)
    assert np.all(np.diff(history) < 0)
    assert history[-1] < 1e-6 * history[0]
    assert all(m.all() for m in result.inliers)


def test_bundle_adjust_with_noise_reduces_error_and_flags_outliers():
    rng = np.random.default_rng(21)
    poses, P, lines, blocks = ba_problem(rng, noise_px=1.0)
    fixed = np.array([True, False, False, False, False])
    start, P0, L0 = perturbed_start(rng, poses, P, lines, fixed)
    result = bundle_adjust(start, fixed, [LandmarkGroup(P0), LandmarkGroup(L0)], blocks)
    before = max(pose_error(T, R)[0] for T, R in zip(start, poses))
    after = max(pose_error(T, R)[0] for T, R in zip(result.poses_cw, poses))
    assert after < 0.01 < before
    assert np.all(np.diff(result.cost_history) < 0)
    # With σ = 1 px, the 95 % chi-square test keeps most 2D point observations.
    assert 0.85 < result.inliers[0].mean() <= 1.0


def test_bundle_adjust_landmarks_only():
    rng = np.random.default_rng(22)
    poses, P, lines, blocks = ba_problem(rng, n_points=50, n_lines=10)
    fixed = np.ones(len(poses), bool)
    _, P0, L0 = perturbed_start(rng, poses, P, lines, fixed)
    result = bundle_adjust(poses, fixed, [LandmarkGroup(P0), LandmarkGroup(L0)], blocks,
                           iterations=80)
    np.testing.assert_array_equal(result.poses_cw, poses)
    np.testing.assert_allclose(result.landmark_groups[0].values, P, atol=1e-6)
    np.testing.assert_allclose(result.landmark_groups[1].values, lines, atol=1e-4)


def test_bundle_adjust_poses_only_with_fixed_landmarks():
    rng = np.random.default_rng(23)
    poses, P, lines, blocks = ba_problem(rng, n_points=80, n_lines=10)
    fixed = np.zeros(len(poses), bool)
    start, _, _ = perturbed_start(rng, poses, P, lines, fixed)
    groups = [LandmarkGroup(P, fixed=np.ones(len(P), bool)),
              LandmarkGroup(lines, fixed=np.ones(len(lines), bool))]
    # Fixed landmarks fix the gauge, so even the first pose may move.
    result = bundle_adjust(start, fixed, groups, blocks, iterations=20)
    for T, T_ref in zip(result.poses_cw, poses):
        assert pose_error(T, T_ref)[0] < 1e-7
    np.testing.assert_array_equal(result.landmark_groups[0].values, P)


def test_bundle_adjust_partly_fixed_landmarks_stay_put():
    rng = np.random.default_rng(24)
    poses, P, lines, blocks = ba_problem(rng, n_points=60, n_lines=8)
    fixed = np.array([True, False, False, False, False])
    start, P0, L0 = perturbed_start(rng, poses, P, lines, fixed)
    keep = np.arange(len(P)) < 10
    P0[keep] = P[keep]
    result = bundle_adjust(start, fixed, [LandmarkGroup(P0, fixed=keep), LandmarkGroup(L0)],
                           blocks, iterations=80)
    np.testing.assert_array_equal(result.landmark_groups[0].values[keep], P[keep])
    np.testing.assert_allclose(result.landmark_groups[0].values, P, atol=1e-6)


def test_schur_solution_equals_dense_solve():
    rng = np.random.default_rng(25)
    poses, P, lines, blocks = ba_problem(rng, n_poses=3, n_points=12, n_lines=4, noise_px=2.0)
    fixed = np.array([True, False, False])
    start, P0, L0 = perturbed_start(rng, poses, P, lines, fixed)
    # A fixed landmark, and a landmark nobody observes, exercise the index bookkeeping.
    point_fixed = np.zeros(len(P) + 1, bool)
    point_fixed[3] = True
    groups = [LandmarkGroup(np.vstack([P0, [0.0, 0.0, 5.0]]), fixed=point_fixed),
              LandmarkGroup(L0)]
    # A block that sees the same landmarks twice from the same keyframe.
    k_dup = np.r_[1, 1, 2, 2]
    i_dup = np.r_[5, 5, 7, 7]
    blocks.append(factors.point_2d_block(project(poses[1], P[[5, 5]]).tolist()
                                         + project(poses[2], P[[7, 7]]).tolist(),
                                         FX, FY, CX, CY, pose_idx=k_dup, lm_idx=i_dup))
    eq = build_normal_equations(start, fixed, groups, blocks, robust=False)
    assert eq.Hpp.shape == (2, 6, 6) and eq.Hll[0].shape == (11, 3, 3)
    # Reference: the full Jacobian assembled column by column from the blocks' outputs.
    free_pts = [i for i in range(len(P) + 1) if i != 3 and i < len(P)]
    col_pose = {1: 0, 2: 6}
    col_pt = {i: 12 + 3 * j for j, i in enumerate(free_pts)}
    col_ln = {i: 12 + 3 * len(free_pts) + 6 * i for i in range(len(lines))}
    rows, res, info = [], [], []
    for b in blocks:
        r, J_pose, J_lm = b.evaluate(start, groups[b.group].values)
        cols = col_pt if b.group == 0 else col_ln
        for n in range(len(b)):
            J = np.zeros((r.shape[1], 12 + 3 * len(free_pts) + 6 * len(lines)))
            k, lm = b.pose_idx[n], b.lm_idx[n]
            if k in col_pose:
                J[:, col_pose[k]:col_pose[k] + 6] = J_pose[n]
            if lm in cols:
                J[:, cols[lm]:cols[lm] + J_lm.shape[2]] = J_lm[n]
            rows.append(J)
            res.append(r[n])
            info.append(np.full(r.shape[1], b.info[n]))
    J, r, w = np.vstack(rows), np.concatenate(res), np.concatenate(info)
    H_ref, g_ref = J.T @ (w[:, None] * J), J.T @ (w * r)
    for lam in (1e-6, 1e-2, 10.0):
        x_ref = np.linalg.solve(H_ref + lam * np.eye(len(H_ref)), -g_ref)
        dp_s, dl_s = solve_schur(eq, lam)
        dp_d, dl_d = solve_dense(eq, lam)
        x_s = np.concatenate([dp_s.ravel()] + [d.ravel() for d in dl_s])
        x_d = np.concatenate([dp_d.ravel()] + [d.ravel() for d in dl_d])
        np.testing.assert_allclose(x_s, x_d, rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(x_s, x_ref, rtol=1e-6, atol=1e-9)


def test_bundle_adjust_rejects_bad_input():
    rng = np.random.default_rng(26)
    poses, P, lines, blocks = ba_problem(rng, n_points=20, n_lines=4)
    groups = [LandmarkGroup(P), LandmarkGroup(lines)]
    with pytest.raises(ValueError, match='fixed_poses'):
        bundle_adjust(poses, np.zeros(3, bool), groups, blocks)
    with pytest.raises(ValueError, match='lm_idx'):
        bundle_adjust(poses, np.zeros(5, bool), [LandmarkGroup(P[:5]), groups[1]], blocks)
    with pytest.raises(ValueError, match='dimension'):
        bundle_adjust(poses, np.zeros(5, bool), [LandmarkGroup(P), LandmarkGroup(P)], blocks)
    bad = P.copy()
    bad[0] = np.nan
    with pytest.raises(ValueError, match='non-finite'):
        bundle_adjust(poses, np.zeros(5, bool), [LandmarkGroup(bad), groups[1]], blocks)


def test_bundle_adjust_reaches_the_least_squares_minimum_of_scipy():
    # With noise the minimum is not the truth; an independent solver must find the same one.
    from scipy.optimize import least_squares
    rng = np.random.default_rng(27)
    poses, P, lines, blocks = ba_problem(rng, n_poses=3, n_points=25, n_lines=1, noise_px=1.5)
    blocks = blocks[:2]  # 2D and RGB-D points
    fixed = np.array([True, False, False])
    start, P0, _ = perturbed_start(rng, poses, P, lines, fixed)
    result = bundle_adjust(start, fixed, [LandmarkGroup(P0)], blocks, iterations=50,
                           robust=False)

    def residuals(x):
        Ts = start.copy()
        for j, k in enumerate((1, 2)):
            Ts[k] = se3_exp(x[6 * j:6 * j + 6]) @ start[k]
        pts = x[12:].reshape(-1, 3)
        return np.concatenate([
            (b.evaluate(Ts, pts)[0] * np.sqrt(b.info)[:, None]).ravel() for b in blocks])

    ref = least_squares(residuals, np.concatenate([np.zeros(12), P0.ravel()]), method='lm',
                        xtol=1e-14, ftol=1e-14, gtol=1e-14)
    ref_cost = float(ref.fun @ ref.fun)
    assert result.cost_history[-1] <= ref_cost * (1 + 1e-9)
    for j, k in enumerate((1, 2)):
        T_ref = se3_exp(ref.x[6 * j:6 * j + 6]) @ start[k]
        dt, dr = pose_error(result.poses_cw[k], T_ref)
        assert dt < 1e-6 and dr < 1e-5
    np.testing.assert_allclose(result.landmark_groups[0].values, ref.x[12:].reshape(-1, 3),
                               atol=1e-5)


def test_optimize_pose_flags_points_behind_the_camera():
    rng = np.random.default_rng(28)
    T = look_pose(rng)
    P = scene_points(rng, 100)
    uv = project(T, P)
    # Mirror five points through the camera centre: behind it, projecting to the same pixel.
    C = se3_inverse(T)[:3, 3]
    P[:5] = 2 * C - P[:5]
    block = factors.point_2d_block(uv, FX, FY, CX, CY, points_w=P)
    with pytest.warns(RuntimeWarning, match='behind'):
        result = optimize_pose(perturb(T, 0.01, 0.5), [block])
    assert not result.inliers[0][:5].any() and result.inliers[0][5:].all()
    assert pose_error(result.T_cw, T)[0] < 1e-7

"""Relative pose error over 1 s (mmdslam_ros.evaluation.rpe), checked against evo's RPE."""
import numpy as np
import pytest
from synthetic_inputs import random_trajectory

from mmdslam_ros.evaluation.rpe import rpe
from mmdslam_ros.geometry import rotation_angle_deg, se3_exp, so3_exp


def perturbed(poses, seed, sigma_t=0.01, sigma_r=0.01):
    """Return poses with independent noise on each one (right-multiplied)."""
    rng = np.random.default_rng(seed)
    out = poses.copy()
    for k in range(len(out)):
        out[k] = out[k] @ se3_exp(np.concatenate([rng.normal(0, sigma_t, 3),
                                                  rng.normal(0, sigma_r, 3)]))
    return out


def evo_rpe(stamps, gt, est, delta_frames):
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D

    ref = PoseTrajectory3D(poses_se3=list(gt), timestamps=stamps)
    traj = PoseTrajectory3D(poses_se3=list(est), timestamps=stamps)
    out = {}
    for key, relation in (('t', metrics.PoseRelation.translation_part),
                          ('r', metrics.PoseRelation.rotation_angle_deg)):
        metric = metrics.RPE(relation, delta=delta_frames, delta_unit=metrics.Unit.frames,
                             all_pairs=True)
        metric.process_data((ref, traj))
        out[key] = metric.get_all_statistics()
        out['n'] = len(metric.error)
    return out


def test_rpe_over_one_second_equals_evo_rpe_with_30_frames():
    stamps, gt = random_trajectory(200, seed=3)
    est = perturbed(gt, seed=4)
    ours = rpe(stamps, gt, stamps, est, delta_s=1.0)
    ref = evo_rpe(stamps, gt, est, 30)
    assert ours.n_pairs == ref['n'] == 200 - 30
    for value, stat in ((ours.trans_rmse, 'rmse'), (ours.trans_mean, 'mean'),
                        (ours.trans_median, 'median'), (ours.trans_max, 'max')):
        assert value == pytest.approx(ref['t'][stat], rel=1e-9, abs=1e-12)
    for value, stat in ((ours.rot_rmse_deg, 'rmse'), (ours.rot_mean_deg, 'mean'),
                        (ours.rot_median_deg, 'median'), (ours.rot_max_deg, 'max')):
        assert value == pytest.approx(ref['r'][stat], rel=1e-6, abs=1e-9)
    assert ours.trans_rmse > 0.005 and ours.rot_rmse_deg > 0.5  # the noise is seen


def test_rpe_ignores_the_world_frame_and_a_time_offset_below_max_dt():
    stamps, gt = random_trajectory(120, seed=5)
    est = perturbed(gt, seed=6)
    base = rpe(stamps, gt, stamps, est)
    T = se3_exp(np.array([1.0, -2.0, 0.5, 0.4, -0.3, 2.0]))
    moved = np.einsum('ij,njk->nik', T, est)
    other = rpe(stamps, gt, stamps + 0.004, moved)
    assert other.n_pairs == base.n_pairs
    assert other.trans_rmse == pytest.approx(base.trans_rmse, rel=1e-9)
    assert other.rot_rmse_deg == pytest.approx(base.rot_rmse_deg, rel=1e-7)


def test_constant_drift_per_second_is_measured_exactly():
    # Ground truth moves along x at 0.5 m/s; the estimate covers 2% more distance and
    # turns 1.5 deg/s too much about its own z axis.
    n, fps = 150, 30.0
    stamps = np.arange(n) / fps
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, 0, 3] = 0.5 * stamps
    est = gt.copy()
    est[:, 0, 3] *= 1.02
    for k, s in enumerate(stamps):
        est[k, :3, :3] = so3_exp(np.array([0.0, 0.0, np.radians(1.5) * s]))
    res = rpe(stamps, gt, stamps, est, delta_s=1.0)
    assert res.n_pairs == n - 30
    assert res.rot_rmse_deg == pytest.approx(1.5, abs=1e-9)
    assert res.rot_max_deg == pytest.approx(1.5, abs=1e-9)
    # E = R_i^T (x_j - x_i) with 1.02 x 0.5 m; |t(E)| = 1.02 * 0.5 m whatever R_i
    # while the ground truth moves 0.5 m: the error vector is R_i^T d_est - d_gt.
    d = 0.5
    ang = np.radians(1.5) * stamps[:n - 30]
    expect = np.sqrt((1.02 * d * np.cos(ang) - d) ** 2 + (1.02 * d * np.sin(ang)) ** 2)
    np.testing.assert_allclose(res.trans_errors, expect, atol=1e-12)


def test_lost_frames_drop_only_the_pairs_they_break():
    stamps, gt = random_trajectory(150, seed=7)
    est = perturbed(gt, seed=8)
    keep = np.ones(150, bool)
    keep[60:75] = False  # half a second lost
    res = rpe(stamps, gt, stamps[keep], est[keep], delta_s=1.0)
    # pairs (i, i + 30) for i in 0..119, minus those starting or ending in the gap
    expected = [i for i in range(120) if keep[i] and keep[i + 30]]
    assert res.n_pairs == len(expected)
    full = rpe(stamps, gt, stamps, est, delta_s=1.0)
    np.testing.assert_allclose(np.sort(res.trans_errors),
                               np.sort(full.trans_errors[expected]), rtol=1e-12)


def test_rpe_errors_name_the_problem():
    stamps, gt = random_trajectory(20, seed=1)
    with pytest.raises(ValueError, match='no pair'):
        rpe(stamps, gt, stamps, gt, delta_s=1.0)  # 20 frames are 0.63 s
    with pytest.raises(ValueError, match='delta_s'):
        rpe(stamps, gt, stamps, gt, delta_s=0.0)
    bad = gt.copy()
    bad[3, 0, 0] = np.nan
    with pytest.raises(ValueError, match='non-finite'):
        rpe(stamps, gt, stamps, bad, delta_s=0.2)
    with pytest.raises(ValueError, match=r'\[N, 4, 4\]'):
        rpe(stamps, gt, stamps[:5], gt, delta_s=0.2)


def test_rotation_angle_is_accurate_near_zero_and_half_turn():
    for angle in (1e-7, 0.3, 90.0, 179.9999):
        axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
        R = so3_exp(np.radians(angle) * axis)
        assert rotation_angle_deg(R)[0] == pytest.approx(angle, rel=1e-6)


def test_a_low_frame_rate_pairs_each_frame_with_the_nearest_one_a_second_later():
    # 7.5 Hz (every fourth frame of 30 Hz): no frame lies exactly 1 s after another;
    # each pairs with the nearest one (7 or 8 frames on), as TUM's evaluate_rpe does.
    stamps, gt = random_trajectory(300, seed=9)
    est = perturbed(gt, seed=10)
    sub = slice(None, None, 4)
    res = rpe(stamps[sub], gt[sub], stamps[sub], est[sub], delta_s=1.0)
    t = stamps[sub]
    assert res.n_pairs == int(np.sum(t + 1.0 <= t[-1] + 1e-9)) > 60
    # with the 30 Hz tolerance alone there would be no pair at all
    with pytest.raises(ValueError, match='no pair'):
        rpe(stamps[sub], gt[sub], stamps[sub], est[sub], delta_s=1.0, delta_tol=0.02)
    assert res.trans_rmse > 0.005

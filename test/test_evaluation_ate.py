"""ATE, TUM trajectory files and stamp association (mmdslam_ros.evaluation), checked by evo."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from synthetic_inputs import random_trajectory

from mmdslam_ros import cli
from mmdslam_ros.evaluation.ate import ate_from_files, ate_rmse, piecewise_ate
from mmdslam_ros.evaluation.trajectory import associate, read_tum_trajectory, write_tum_trajectory
from mmdslam_ros.geometry import se3_exp


def moved(poses, T):
    """Return the poses expressed in another world frame: T @ poses."""
    return np.einsum('ij,njk->nik', T, poses)


def with_position_offsets(poses, offsets):
    out = poses.copy()
    out[:, :3, 3] += offsets
    return out


def test_ate_is_invariant_to_a_rigid_transform_of_the_estimate():
    stamps, gt = random_trajectory(120, seed=1)
    rng = np.random.default_rng(2)
    est = with_position_offsets(gt, rng.normal(0, 0.02, (len(gt), 3)))
    base = ate_rmse(stamps, gt, stamps, est)
    T = se3_exp(np.array([3.0, -1.0, 2.0, 0.4, -1.2, 2.5]))
    shifted = ate_rmse(stamps, gt, stamps, moved(est, T))
    assert shifted.rmse == pytest.approx(base.rmse, rel=1e-9, abs=1e-12)
    assert shifted.max == pytest.approx(base.max, rel=1e-9)
    np.testing.assert_allclose(shifted.aligned_positions, base.aligned_positions, atol=1e-9)
    # Without alignment the same transform ruins the estimate.
    assert ate_rmse(stamps, gt, stamps, moved(est, T), align=False).rmse > 1.0


def test_ate_of_a_planted_offset_and_noise_equals_the_independent_value():
    stamps, gt = random_trajectory(200, seed=3)
    rng = np.random.default_rng(4)
    # Noise uncorrelated with the constant and with the centred positions: the optimal
    # alignment of gt + noise onto gt is then exactly the identity (the cross-covariance is
    # symmetric positive definite), so the ATE is exactly the RMS of the planted noise.
    basis = np.column_stack([np.ones(len(gt)), gt[:, :3, 3] - gt[:, :3, 3].mean(axis=0)])
    noise = rng.normal(0, 0.01, (len(gt), 3))
    noise -= basis @ np.linalg.lstsq(basis, noise, rcond=None)[0]
    T = se3_exp(np.array([0.5, 0.2, -0.3, 0.1, 0.2, -0.3]))
    est = moved(with_position_offsets(gt, noise), T)
    result = ate_rmse(stamps, gt, stamps, est)
    planted = np.sqrt(np.mean(np.sum(noise ** 2, axis=1)))
    assert planted > 0.015
    assert result.rmse == pytest.approx(planted, rel=1e-9)
    np.testing.assert_allclose(result.R, T[:3, :3].T, atol=1e-9)
    # Without noise, a constant 5 cm offset along x and no alignment gives exactly 5 cm.
    exact = ate_rmse(stamps, gt, stamps, with_position_offsets(gt, [0.05, 0, 0]), align=False)
    assert exact.rmse == pytest.approx(0.05, abs=1e-12)
    assert exact.n_matched == exact.n_estimated == exact.n_gt == 200


def test_rmse_differs_from_mean_on_a_non_uniform_error():
    stamps, gt = random_trajectory(100, seed=5)
    offsets = np.zeros((100, 3))
    offsets[::10, 2] = 0.10  # one frame in ten is 10 cm off, the rest exact
    result = ate_rmse(stamps, gt, stamps, with_position_offsets(gt, offsets), align=False)
    assert result.mean == pytest.approx(0.01, abs=1e-12)
    assert result.rmse == pytest.approx(np.sqrt(0.1 * 0.1 ** 2), abs=1e-12)
    assert result.rmse > 3 * result.mean
    assert result.median == pytest.approx(0.0, abs=1e-12)
    assert result.max == pytest.approx(0.10, abs=1e-12)
    assert result.std == pytest.approx(np.std(np.linalg.norm(offsets, axis=1)), abs=1e-12)


def test_association_with_jitter_and_missing_frames():
    rng = np.random.default_rng(6)
    gt = 100.0 + np.arange(300) / 100.0  # 100 Hz motion capture
    est = 100.0 + np.arange(90) / 30.0 + rng.uniform(-0.004, 0.004, 90)  # 30 Hz camera
    keep = np.ones(90, bool)
    keep[[5, 6, 7, 40]] = False
    est = est[keep]
    idx_gt, idx_est = associate(gt, est, max_dt=0.02)
    assert len(idx_est) == len(est) and len(set(idx_gt.tolist())) == len(idx_gt)
    np.testing.assert_array_equal(idx_est, np.arange(len(est)))
    # Each estimate gets its nearest ground-truth stamp.
    np.testing.assert_array_equal(idx_gt, np.argmin(np.abs(gt[None] - est[:, None]), axis=1))
    # Ground truth with a gap: the estimates inside it are left unmatched, not mispaired.
    gap = (gt > 101.0) & (gt < 101.5)
    idx_gt2, idx_est2 = associate(gt[~gap], est, max_dt=0.02)
    inside = (est > 101.02) & (est < 101.48)
    assert inside.sum() > 5
    assert not np.isin(np.flatnonzero(inside), idx_est2).any()
    assert np.all(np.abs(gt[~gap][idx_gt2] - est[idx_est2]) <= 0.02)


def test_association_is_one_to_one_and_order_free():
    a = np.array([0.0, 0.011, 0.5])
    b = np.array([0.01, 0.49, 0.0095])
    idx_a, idx_b = associate(a, b, max_dt=0.02)
    # 0.011 takes 0.01 (dt 0.001); 0.0 then takes 0.0095; 0.5 takes 0.49.
    assert list(zip(idx_a.tolist(), idx_b.tolist())) == [(0, 2), (1, 0), (2, 1)]
    ia, ib = associate(a, b, max_dt=0.005)
    assert list(zip(ia.tolist(), ib.tolist())) == [(1, 0)]
    empty_a, empty_b = associate(a, np.array([]))
    assert len(empty_a) == len(empty_b) == 0


def test_too_few_associated_frames_is_a_clear_error():
    stamps, gt = random_trajectory(50, seed=7)
    with pytest.raises(ValueError, match='at least 3 frames'):
        ate_rmse(stamps, gt, stamps - stamps[0], gt)  # estimate on a different time base
    with pytest.raises(ValueError, match='4, 4'):
        ate_rmse(stamps, gt, stamps[:10], gt)


def test_tum_round_trip(tmp_path):
    stamps, poses = random_trajectory(40, seed=8)
    # Include a rotation within a hair of 180 degrees.
    poses[3, :3, :3] = se3_exp(np.array([0, 0, 0, 0, np.pi - 1e-9, 0]))[:3, :3]
    path = tmp_path / 'sub' / 'traj.txt'
    write_tum_trajectory(path, stamps, poses)
    s2, p2 = read_tum_trajectory(path)
    np.testing.assert_allclose(s2, stamps, atol=1e-6)
    np.testing.assert_allclose(p2, poses, atol=1e-9)
    assert path.read_text().startswith('#')


def test_tum_reader_errors_and_warnings(tmp_path):
    good = '1.0 0 0 0 0 0 0 1\n'
    bad_fields = tmp_path / 'bad_fields.txt'
    bad_fields.write_text('# header\n\n' + good + '2.0 0 0 0 0 0 1\n')
    with pytest.raises(ValueError, match=r'bad_fields\.txt:4: expected 8 fields'):
        read_tum_trajectory(bad_fields)
    nan = tmp_path / 'nan.txt'
    nan.write_text(good + '2.0 nan 0 0 0 0 0 1\n')
    with pytest.raises(ValueError, match=r'nan\.txt:2: NaN'):
        read_tum_trajectory(nan)
    text = tmp_path / 'text.txt'
    text.write_text(good + '2.0 a 0 0 0 0 0 1\n')
    with pytest.raises(ValueError, match=r'text\.txt:2: non-numeric'):
        read_tum_trajectory(text)
    binary = tmp_path / 'binary.txt'
    binary.write_bytes(b'\x89PNG\r\n\x1a\n\xff\xfe')
    with pytest.raises(ValueError, match='not a UTF-8'):
        read_tum_trajectory(binary)
    unordered = tmp_path / 'unordered.txt'
    unordered.write_text('2.0 1 0 0 0 0 0 1\n' + good)
    with pytest.warns(UserWarning, match='not in increasing order'):
        stamps, poses = read_tum_trajectory(unordered)
    np.testing.assert_array_equal(stamps, [1.0, 2.0])
    assert poses[1, 0, 3] == 1.0


def write_pair(tmp_path, n=150, seed=9, jitter=0.003):
    """Write a ground truth and a noisy, moved, jittered, gappy estimate; return paths."""
    rng = np.random.default_rng(seed)
    stamps, gt = random_trajectory(n, seed=seed)
    est = with_position_offsets(gt, rng.normal(0, 0.02, (n, 3)))
    est = moved(est, se3_exp(np.array([1.0, 2.0, 0.5, 0.3, -0.2, 1.0])))
    est_stamps = stamps + rng.uniform(-jitter, jitter, n)
    keep = rng.random(n) > 0.1
    gt_path, est_path = tmp_path / 'gt.txt', tmp_path / 'est.txt'
    write_tum_trajectory(gt_path, stamps, gt)
    write_tum_trajectory(est_path, est_stamps[keep], est[keep])
    return gt_path, est_path, int(keep.sum())


def test_ate_agrees_with_evo_python_api(tmp_path):
    from evo.core import metrics, sync
    from evo.tools import file_interface

    gt_path, est_path, n_est = write_pair(tmp_path)
    ours = ate_from_files(gt_path, est_path, max_dt=0.02)
    traj_ref = file_interface.read_tum_trajectory_file(str(gt_path))
    traj_est = file_interface.read_tum_trajectory_file(str(est_path))
    traj_ref, traj_est = sync.associate_trajectories(traj_ref, traj_est, max_diff=0.02)
    traj_est.align(traj_ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    assert ours.n_matched == n_est == traj_est.num_poses
    for ours_value, stat in ((ours.rmse, metrics.StatisticsType.rmse),
                             (ours.mean, metrics.StatisticsType.mean),
                             (ours.median, metrics.StatisticsType.median),
                             (ours.std, metrics.StatisticsType.std),
                             (ours.max, metrics.StatisticsType.max)):
        assert ours_value == pytest.approx(ape.get_statistic(stat), abs=1e-6)


def test_ate_agrees_with_evo_ape_command(tmp_path):
    evo_ape = Path(sys.executable).with_name('evo_ape')
    if not evo_ape.exists():
        pytest.skip(f'evo_ape not found next to {sys.executable}')
    gt_path, est_path, _ = write_pair(tmp_path, seed=10)
    ours = ate_from_files(gt_path, est_path, max_dt=0.02)
    zip_path = tmp_path / 'ape.zip'
    proc = subprocess.run([str(evo_ape), 'tum', str(gt_path), str(est_path), '-a',
                           '--t_max_diff', '0.02', '--save_results', str(zip_path),
                           '--no_warnings'],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    from evo.tools import file_interface

    stats = file_interface.load_res_file(str(zip_path)).stats
    assert ours.rmse == pytest.approx(stats['rmse'], abs=1e-6)
    assert ours.max == pytest.approx(stats['max'], abs=1e-6)


def test_mmdslam_eval_command(tmp_path, capsys):
    gt_path, est_path, n_est = write_pair(tmp_path, seed=11)
    expected = ate_from_files(gt_path, est_path)
    out_json, out_png = tmp_path / 'out' / 'ate.json', tmp_path / 'out' / 'traj.png'
    rc = cli.main(['eval', str(gt_path), str(est_path), '--json', str(out_json),
                   '--plot', str(out_png)])
    printed = capsys.readouterr().out
    assert rc == 0
    assert f'{expected.rmse * 100:9.3f} cm' in printed
    assert f'matched {n_est} of {n_est}' in printed
    data = json.loads(out_json.read_text())
    assert data['ate_rmse_m'] == pytest.approx(expected.rmse, abs=1e-12)
    assert data['n_matched'] == n_est
    import cv2

    assert cv2.imread(str(out_png)) is not None
    # A missing file is a one-line error, not a traceback.
    rc = cli.main(['eval', str(gt_path), str(tmp_path / 'missing.txt')])
    err = capsys.readouterr().err
    assert rc == 1 and 'missing.txt' in err and 'Traceback' not in err


def test_piecewise_ate_aligns_each_piece_of_a_jumping_ground_truth_on_its_own(tmp_path,
                                                                               capsys):
    stamps, truth = random_trajectory(120, seed=4)
    k = 70
    jump = se3_exp(np.array([0.05, -0.03, 0.02, 0.02, -0.03, 0.01]))
    gt = truth.copy()
    gt[k:] = moved(truth[k:], jump)          # the ground truth jumps once at frame k
    est = moved(truth, se3_exp(np.array([1.0, 2.0, -0.5, 0.3, 0.2, -0.1])))
    whole = ate_rmse(stamps, gt, stamps, est).rmse
    pieces, pooled = piecewise_ate(stamps, gt, stamps, est, [stamps[k] - 0.001])
    assert whole > 0.01                       # one alignment charges the estimate the jump
    assert pooled < 1e-9                      # each side alone: the estimate is exact
    assert [r.n_matched for _, _, r in pieces] == [k, 120 - k]
    assert pieces[1][0] == pytest.approx(stamps[k])
    # Noise on the estimate: the pooled RMSE is the RMSE over both pieces' frames.
    noisy = with_position_offsets(est, np.random.default_rng(5).normal(0, 0.01, (120, 3)))
    pieces, pooled = piecewise_ate(stamps, gt, stamps, noisy, [stamps[k] - 0.001])
    n = np.array([r.n_matched for _, _, r in pieces])
    rm = np.array([r.rmse for _, _, r in pieces])
    assert pooled == pytest.approx(np.sqrt((n * rm ** 2).sum() / n.sum()))
    with pytest.raises(ValueError, match='at least 3 on each side'):
        piecewise_ate(stamps, gt, stamps, est, [stamps[1]])
    # The command line prints the pieces after the protocol's ATE.
    write_tum_trajectory(tmp_path / 'gt.txt', stamps, gt)
    write_tum_trajectory(tmp_path / 'est.txt', stamps, est)
    assert cli.main(['eval', str(tmp_path / 'gt.txt'), str(tmp_path / 'est.txt'),
                     '--split-at', str(stamps[k] - 0.001)]) == 0
    out = capsys.readouterr().out
    assert 'piece 2' in out and f'{120 - k:5d} frames' in out
    assert cli.main(['eval', str(tmp_path / 'gt.txt'), str(tmp_path / 'est.txt'),
                     '--split-at', str(stamps[0])]) == 1
    assert 'on each side' in capsys.readouterr().err

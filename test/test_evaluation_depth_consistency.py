"""`mmdslam bench depth-consistency`: a trajectory checked against the sequence's own depth."""
import shutil
from argparse import Namespace

import numpy as np
import pytest

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, write_tum_folder
from mmdslam_ros.evaluation import depth_consistency as dc
from mmdslam_ros.evaluation.trajectory import write_tum_trajectory
from mmdslam_ros.geometry import se3_exp

CFG = SyntheticConfig(scene='office_boxes', width=160, height=120, n_frames=16, seed=3)


@pytest.fixture(scope='module')
def sequence():
    return SyntheticSequence(CFG)


def jumped(poses, step, jump):
    """The poses with a sideways jump (metres) between frame `step` and every later one."""
    out = poses.copy()
    out[step + 1:, :3, 3] += np.asarray(jump)
    return out


def test_true_relative_pose_agrees_with_depth_and_a_wrong_one_does_not(sequence):
    a, b = sequence[4], sequence[5]
    T_ba = np.linalg.inv(b.gt_pose) @ a.gt_pose
    right = dc.pair_residual(a.depth, b.depth, T_ba, sequence.camera, stride=2)
    wrong = dc.pair_residual(a.depth, b.depth, se3_exp(np.array([0.03, 0, 0, 0, 0, 0])) @ T_ba,
                             sequence.camera, stride=2)
    assert right < 0.002
    assert wrong > 5 * right and wrong > 0.005


def test_every_pair_of_the_true_trajectory_agrees_with_depth(sequence):
    depths = [sequence[i].depth for i in range(len(sequence))]
    true = np.array([sequence[i].gt_pose for i in range(len(sequence))])
    slip = jumped(true, 5, [0, 0.03, 0])
    c = dc.consistency(depths, sequence.camera, {'true': true, 'slip': slip}, stride=2)
    assert not c.repeated.any()
    # Nearest-pixel lookups leave ~2 mm on the slanted floor at 160x120.
    assert np.all(c.residuals['true'] < 0.003)
    assert c.residuals['slip'][5] > 0.01
    np.testing.assert_allclose(np.delete(c.residuals['slip'], 5),
                               np.delete(c.residuals['true'], 5))
    assert dc.worse_steps(c, 'slip', 'true', 0.005).tolist() == [5]


def test_replace_steps_takes_the_other_trajectorys_motion():
    rng = np.random.default_rng(0)
    a = np.stack([se3_exp(rng.normal(0, 0.1, 6)) for _ in range(6)])
    b = np.stack([se3_exp(rng.normal(0, 0.1, 6)) for _ in range(6)])
    out = dc.replace_steps(a, b, [2])
    np.testing.assert_allclose(out[:3], a[:3])
    np.testing.assert_allclose(np.linalg.inv(out[2]) @ out[3], np.linalg.inv(b[2]) @ b[3],
                               atol=1e-12)
    for i in (3, 4):   # the steps after it are a's again
        np.testing.assert_allclose(np.linalg.inv(out[i]) @ out[i + 1],
                                   np.linalg.inv(a[i]) @ a[i + 1], atol=1e-12)


def test_bench_names_an_injected_ground_truth_jump_and_its_floor(sequence, tmp_path, capsys):
    folder = write_tum_folder(sequence, tmp_path / 'seq', progress=False)
    stamps = np.array([sequence[i].stamp for i in range(len(sequence))])
    true = np.array([sequence[i].gt_pose for i in range(len(sequence))])
    # The ground truth slips 4 cm at step 7 -> 8; the estimate is the true motion.
    write_tum_trajectory(folder / 'groundtruth.txt', stamps, jumped(true, 7, [0.04, 0, 0]))
    # The estimate has the true motion, except that it stands still at 11 -> 12, where
    # frame 12 repeats frame 11's depth (a dropped depth frame): the repeated depth agrees
    # with standing still, but says nothing, so that step must not count against the
    # ground truth.
    est = true.copy()
    est[12:] = true[11] @ np.linalg.inv(true[12]) @ true[12:]
    write_tum_trajectory(tmp_path / 'est.txt', stamps, est)
    depth_lines = (folder / 'depth.txt').read_text().splitlines()
    rows = [ln.split() for ln in depth_lines if not ln.startswith('#')]
    shutil.copy(folder / rows[11][1], folder / rows[12][1])
    args = Namespace(folder=str(folder), est=[str(tmp_path / 'est.txt')], stride=2,
                     margin=0.005, max_frames=0)
    assert dc.run(args) == 0
    out = capsys.readouterr().out
    assert '1 pairs with a repeated depth image' in out
    assert 'the ground truth moves < 1 mm at 0 of them' in out
    assert 'median depth residual' in out
    assert 'at 1 steps: 7->8 (' in out
    from mmdslam_ros.evaluation.ate import ate_rmse
    # Step 7 taken from the estimate (the true motion) and the slipped ground truth's own
    # later steps (a constant shift keeps them true) give back the true trajectory.
    expected = ate_rmse(stamps, jumped(true, 7, [0.04, 0, 0]), stamps, true).rmse
    floor = float(out.split('ATE floor from those steps: ')[1].split(' cm')[0])
    assert floor == pytest.approx(100 * expected, abs=0.01)
    assert expected > 0.01


def test_bench_refuses_a_trajectory_that_misses_frames(sequence, tmp_path, capsys):
    folder = write_tum_folder(sequence, tmp_path / 'seq', progress=False)
    stamps = np.array([sequence[i].stamp for i in range(8)])
    write_tum_trajectory(tmp_path / 'short.txt', stamps,
                         np.array([sequence[i].gt_pose for i in range(8)]))
    args = Namespace(folder=str(folder), est=[str(tmp_path / 'short.txt')], stride=4,
                     margin=0.005, max_frames=0)
    assert dc.run(args) == 2
    assert 'no pose within 0.02 s of some frames' in capsys.readouterr().err


def turned_short(poses, factor):
    """The poses with every rotation relative to the first scaled by `factor` (the path kept)."""
    from mmdslam_ros.geometry import so3_exp, so3_log
    out = poses.copy()
    R0 = poses[0, :3, :3]
    for i in range(len(poses)):
        out[i, :3, :3] = R0 @ so3_exp(factor * so3_log(R0.T @ poses[i, :3, :3]))
    return out


def test_gap_report_scores_far_pairs_and_measures_a_short_turn(sequence):
    depths = [sequence[i].depth for i in range(len(sequence))]
    true = np.array([sequence[i].gt_pose for i in range(len(sequence))])
    short = turned_short(true, 0.5)
    g = dc.gap_report(depths, sequence.camera, {'true': true, 'short': short}, gap=10,
                      reference='true', every=2, stride=2)
    assert g.pairs.tolist() == [0, 2, 4]
    assert g.angle_ratio['true'] == pytest.approx(1.0)
    # Rotations about the first pose halved: the relative angles halve alike.
    assert g.angle_ratio['short'] == pytest.approx(0.5, abs=0.02)
    assert np.all(g.residuals['true'] < 0.003)
    # Half a degree short over 10 frames: three times the depth residual of the truth.
    assert np.nanmedian(g.residuals['short']) > 2.5 * np.nanmedian(g.residuals['true'])
    with pytest.raises(ValueError, match='gap 16 needs'):
        dc.gap_report(depths, sequence.camera, {'true': true}, gap=16, reference='true')


def test_bench_gaps_print_residuals_and_the_turn_ratio(sequence, tmp_path, capsys):
    folder = write_tum_folder(sequence, tmp_path / 'seq', progress=False)
    stamps = np.array([sequence[i].stamp for i in range(len(sequence))])
    true = np.array([sequence[i].gt_pose for i in range(len(sequence))])
    write_tum_trajectory(tmp_path / 'short.txt', stamps, turned_short(true, 0.8))
    args = Namespace(folder=str(folder), est=[str(tmp_path / 'short.txt')], stride=2,
                     margin=0.005, max_frames=0, gaps=[5])
    assert dc.run(args) == 0
    out = capsys.readouterr().out
    assert 'pairs 5 frames apart (3 pairs):' in out
    ratio = float(out.split('turns ')[1].split(' x the ground truth')[0])
    assert ratio == pytest.approx(0.8, abs=0.03)
    args.gaps = [40]
    assert dc.run(args) == 2
    assert '--gaps 40 needs 1 <= gap < 16 frames' in capsys.readouterr().err

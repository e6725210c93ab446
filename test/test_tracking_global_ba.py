"""Global BA over the whole map (eq. 7 by LM, eq. 8) and its sparse Schur path."""
import sys
from pathlib import Path

import numpy as np
import pytest

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
from mmdslam_ros.evaluation.ate import ate_rmse
from mmdslam_ros.geometry import se3_exp, se3_inverse
from mmdslam_ros.tracking import optimizer
from mmdslam_ros.tracking.config import TrackerConfig
from mmdslam_ros.tracking.optimizer import LandmarkGroup, bundle_adjust, solve_dense, solve_schur
from mmdslam_ros.tracking.tracker import Tracker

sys.path.insert(0, str(Path(__file__).parent))
from test_tracking_optimizer import ba_problem, perturbed_start  # noqa: E402


def _use_w_form(monkeypatch, form):
    """Make build_normal_equations hold W as `form`: dense, sparse, pairs (numpy) or cpp."""
    if form == 'cpp':
        if not optimizer.native.is_available():
            pytest.skip(f'C++ kernels unavailable: {optimizer.native.why()}')
        return
    monkeypatch.setattr(optimizer.native, 'is_available', lambda: False)
    if form in ('dense', 'sparse'):
        monkeypatch.setattr(optimizer, '_MAX_PAIRS', -1)
    if form == 'sparse':
        monkeypatch.setattr(optimizer, '_DENSE_W_MAX', 0)


@pytest.mark.parametrize('form', ['sparse', 'pairs', 'cpp'])
def test_every_pose_landmark_block_form_gives_the_dense_solution(monkeypatch, form):
    rng = np.random.default_rng(7)
    poses, P, lines, blocks = ba_problem(rng, n_poses=6, n_points=80, n_lines=12,
                                         noise_px=1.0)
    fixed = np.zeros(len(poses), bool)
    fixed[0] = True
    start, P0, L0 = perturbed_start(rng, poses, P, lines, fixed)

    def groups():
        return [LandmarkGroup(P0), LandmarkGroup(L0)]
    with monkeypatch.context() as m:
        _use_w_form(m, 'dense')
        eq_dense = optimizer.build_normal_equations(start, fixed, groups(), blocks)
        assert all(isinstance(w, np.ndarray) for w in eq_dense.W)
        dense = bundle_adjust(start, fixed, groups(), blocks)
        ref = [solve_schur(eq_dense, lam) for lam in (1e-4, 1.0)]
    _use_w_form(monkeypatch, form)
    eq = optimizer.build_normal_equations(start, fixed, groups(), blocks)
    if form == 'sparse':
        assert all(optimizer.scipy.sparse.issparse(w) for w in eq.W)
    else:
        assert eq.W == [None, None] and all(c is not None for c in eq.coupling)
    np.testing.assert_allclose(eq.Hpp, eq_dense.Hpp, rtol=1e-12, atol=1e-9)
    for lam, (a0, a1) in zip((1e-4, 1.0), ref):
        b0, b1 = solve_schur(eq, lam)
        np.testing.assert_allclose(a0, b0, rtol=1e-8, atol=1e-12)
        for x, y in zip(a1, b1):
            np.testing.assert_allclose(x, y, rtol=1e-8, atol=1e-12)
        np.testing.assert_allclose(solve_dense(eq, lam)[0], b0, rtol=1e-6, atol=1e-10)
    other = bundle_adjust(start, fixed, groups(), blocks)
    np.testing.assert_allclose(other.poses_cw, dense.poses_cw, atol=1e-10)
    assert other.cost_history[-1] == pytest.approx(dense.cost_history[-1], rel=1e-9)


@pytest.fixture(scope='module')
def tracked():
    seq = SyntheticSequence(noisy(SyntheticConfig('office_boxes', 320, 240, 50)))
    tracker = Tracker(seq.camera, TrackerConfig().replace(local_mapping_thread=False,
                                                          use_loop_closing=False))
    for i in range(len(seq)):
        tracker.track(seq[i])
    yield seq, tracker
    tracker.close()


def test_optimize_global_repairs_a_disturbed_map(tracked):
    seq, tracker = tracked
    rng = np.random.default_rng(1)
    with tracker.map.lock:
        for kf in tracker.map.keyframes.values():
            if kf.id > 0:   # the first keyframe is the gauge
                kf.T_wc = kf.T_wc @ se3_exp(rng.normal(0, [0.01] * 3 + [0.005] * 3))
        pts = tracker.map.points
        pts._cols['pos'][:len(pts)] += rng.normal(0, 0.01, (len(pts), 3))
    stamps, poses = tracker.trajectory()
    ate_disturbed = ate_rmse(seq.stamps, seq.gt_poses, stamps, poses).rmse
    tracker.pop_pose_corrections()
    report = tracker.optimize_global()
    assert report['ok'] and report['keyframes'] == len(tracker.map.keyframes)
    assert report['points'] > 500 and report['lines'] > 20
    assert report['final_cost'] < 0.2 * report['initial_cost']
    stamps, poses = tracker.trajectory()
    ate = ate_rmse(seq.stamps, seq.gt_poses, stamps, poses).rmse
    assert ate_disturbed > 0.008 and ate < 0.004
    corrections = tracker.pop_pose_corrections()
    assert set(corrections) == set(tracker.map.keyframes)
    for kf_id, T in corrections.items():
        np.testing.assert_allclose(T, tracker.map.keyframes[kf_id].T_wc)
    assert tracker.stats['global_ba_count'] == 1 and tracker.stats['global_ba_ms'] > 0
    # Every keyframe still sees its landmarks in front of it.
    with tracker.map.lock:
        for kf in tracker.map.keyframes.values():
            lm = kf.point_lm[kf.point_lm >= 0]
            T_cw = se3_inverse(kf.T_wc)
            z = tracker.map.points.pos[lm] @ T_cw[2, :3] + T_cw[2, 3]
            assert (z > 0).all()


def test_optimize_global_on_an_empty_map_reports_why():
    seq = SyntheticSequence(SyntheticConfig('atlanta_room', 160, 120, 1))
    tracker = Tracker(seq.camera, TrackerConfig().replace(local_mapping_thread=False))
    report = tracker.optimize_global()
    assert not report['ok'] and 'keyframes' in report['message']
    tracker.close()

"""Per-line noise from BA residuals (tracking/line_reliability.py)."""
import numpy as np
import pytest

from mmdslam_ros.camera import Camera
from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
from mmdslam_ros.tracking import global_ba, line_reliability
from mmdslam_ros.tracking.ba_problem import PoseObservations, refine_pose
from mmdslam_ros.tracking.config import TrackerConfig
from mmdslam_ros.tracking.features import LineFeatures, PointFeatures
from mmdslam_ros.tracking.tracker import Tracker


def test_equal_residuals_give_no_excess_and_a_noisy_line_gets_its_ratio():
    # Five lines seen by 6 keyframes each; line 3 leaves 4x the residual of the others.
    lm = np.repeat(np.arange(5), 6)
    chi2 = np.full(30, 1.5)
    chi2[lm == 3] = 6.0
    excess = line_reliability.estimate_excess(lm, 5, chi2, np.ones(30, bool))
    assert excess[[0, 1, 2, 4]] == pytest.approx(0.0)
    # dof 10, prior 8 at the median: (8 + 4 * 10) / 18 - 1
    assert excess[3] == pytest.approx((8 + 40) / 18 - 1)

def test_a_line_seen_once_or_only_as_outlier_keeps_the_configured_model():
    lm = np.array([0, 0, 0, 1, 2, 2, 2])
    chi2 = np.array([1.0, 1.0, 1.0, 50.0, 40.0, 40.0, 40.0])
    used = np.array([True, True, True, True, False, False, False])
    excess = line_reliability.estimate_excess(lm, 3, chi2, used)
    assert excess[0] == pytest.approx(0.0)
    assert excess[1] == pytest.approx(0.0)     # one observation: no degree of freedom
    assert excess[2] == pytest.approx(0.0)     # outliers do not count
    assert not line_reliability.estimate_excess(lm, 3, chi2, np.zeros(7, bool)).any()

def _tracked(on: bool):
    seq = SyntheticSequence(noisy(SyntheticConfig('office_boxes', 320, 240, 30)))
    cfg = TrackerConfig().replace(local_mapping_thread=False, use_loop_closing=False,
                                  line_reliability=on)
    tracker = Tracker(seq.camera, cfg)
    for i in range(len(seq)):
        tracker.track(seq[i])
    tracker.close()
    return seq.camera, cfg, tracker.map

def _jitter_one_line(map_, rng):
    """Shift every observation of the most observed map line across itself by +-2 px,
    alternating per keyframe: no 3D line explains them. Returns its id."""
    counts = np.bincount(np.concatenate([k.line_lm[k.line_lm >= 0]
                                         for k in map_.keyframes.values()]))
    target = int(np.argmax(counts))
    assert counts[target] >= 4
    sign = 1.0
    for kf in map_.keyframes.values():
        rows = np.flatnonzero(kf.line_lm == target)
        if len(rows) == 0:
            continue
        seg = kf.features.lines.seg
        d = seg[rows, 2:] - seg[rows, :2]
        n = np.column_stack([-d[:, 1], d[:, 0]]) / np.linalg.norm(d, axis=1, keepdims=True)
        shift = sign * 2.0 * n * (1.0 + 0.2 * rng.standard_normal((len(rows), 1)))
        seg[rows] += np.hstack([shift, shift])
        sign = -sign
    return target

@pytest.mark.parametrize('on', [True, False])
def test_global_ba_marks_a_line_whose_observations_disagree(on):
    camera, cfg, map_ = _tracked(on)
    target = _jitter_one_line(map_, np.random.default_rng(0))
    seen = np.unique(np.concatenate([k.line_lm[k.line_lm >= 0]
                                     for k in map_.keyframes.values()]))
    report = global_ba.global_bundle_adjust(map_, camera, cfg.ba)
    assert report['ok'] and report['lines'] > 10
    excess = map_.lines.excess_2d
    if not on:
        assert not excess.any()
        return
    # The jittered line is among the least reliable (BA keeps it: +-2 px is inside the
    # gate at its measured weight), and the median line keeps the configured model.
    assert excess[target] > 3.0
    assert np.count_nonzero(excess[seen] > excess[target]) <= 2   # top 2 of about 140
    assert np.median(excess[seen]) < 0.5
    scale = line_reliability.info_scale(map_.lines, seen)
    assert scale.shape == (len(seen), 2) and (scale > 0).all() and (scale <= 1).all()

def test_a_down_weighted_line_pulls_the_pose_fit_less():
    # A camera at the origin sees 12 points and 6 lines; line 0's map position is 4 mm off,
    # so at full weight it drags the fitted pose, at its measured weight far less.
    cam = Camera(300.0, 300.0, 160.0, 120.0, 320, 240)
    rng = np.random.default_rng(1)
    P_w = np.column_stack([rng.uniform(-1, 1, 12), rng.uniform(-0.7, 0.7, 12),
                           rng.uniform(2, 3, 12)])
    uv = cam.project(P_w) + 0.05 * rng.standard_normal((12, 2))
    points = PointFeatures(uv, np.zeros(12, int), np.zeros(12), np.ones(12),
                           np.zeros((12, 32), np.uint8), P_w[:, 2].copy())
    A = np.column_stack([rng.uniform(-1, 1, 6), rng.uniform(-0.6, 0.6, 6), rng.uniform(2, 3, 6)])
    B = A + np.column_stack([rng.uniform(0.3, 0.6, 6), rng.uniform(-0.3, 0.3, 6), np.zeros(6)])
    seg = np.hstack([cam.project(A), cam.project(B)])
    lines = LineFeatures(seg, np.zeros((6, 32), np.uint8), A.copy(), B.copy())
    L_P, L_Q = A.copy(), B.copy()
    L_P[0] += [0.0, 0.004, 0.0]     # about 0.5 px: inside the outlier gate
    L_Q[0] += [0.0, 0.004, 0.0]
    base = PoseObservations.from_points(P_w, points, np.arange(12))
    cfg = TrackerConfig().ba

    def error(scale):
        obs = base.with_lines(L_P, L_Q, lines, np.arange(6), np.eye(4), scale)
        T, _, _ = refine_pose(np.eye(4), obs, cam, cfg)
        return np.linalg.norm(T[:3, 3])
    scale = np.ones((6, 2))
    scale[0] = 1.0 / 30.0
    assert error(scale) < 0.3 * error(None)

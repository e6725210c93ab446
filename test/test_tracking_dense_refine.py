"""Dense depth edges between keyframes (tracking/dense_refine.py): ICP and the pose graph."""
import warnings

import numpy as np
import pytest

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
from mmdslam_ros.geometry import rotation_angle_deg, se3_exp, se3_inverse
from mmdslam_ros.tracking import dense_refine
from mmdslam_ros.tracking.config import TrackerConfig
from mmdslam_ros.tracking.tracker import Tracker

CFG = TrackerConfig().replace(local_mapping_thread=False, use_loop_closing=False, dense_gaps=2)


@pytest.fixture(scope='module')
def room():
    seq = SyntheticSequence(noisy(SyntheticConfig('office_boxes', 320, 240, n_frames=80)))
    return seq.camera, [seq[i] for i in range(len(seq))]


def _tracked(camera, frames, cfg):
    """Track `frames` inline with `cfg` and return the closed tracker."""
    tracker = Tracker(camera, cfg)
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        for f in frames:
            tracker.track(f)
    tracker.close()
    return tracker


def _rel_error(T_a, T_b):
    d = se3_inverse(T_a) @ T_b
    return np.linalg.norm(d[:3, 3]), rotation_angle_deg(d[:3, :3])[0]


def test_icp_recovers_the_relative_pose_of_two_depth_frames(room):
    camera, frames = room
    a, b = frames[10], frames[16]
    true = se3_inverse(a.gt_pose) @ b.gt_pose            # camera b -> camera a
    # A start as far off as a poor BA's: 6 mm and 0.34 degrees. (From twice as far, on
    # this room of boxes, ICP can slide into a wrong minimum 1.5 cm off.)
    start = se3_exp(np.array([0.004, -0.004, 0.002, 0.004, -0.004, 0.002])) @ true
    target = dense_refine.Surface.from_depth(a.depth, camera, 2)
    source = dense_refine.Surface.from_depth(b.depth, camera, 2)
    found, pairs = dense_refine.align(target, source, start)
    t0, r0 = _rel_error(start, true)
    t1, r1 = _rel_error(found, true)
    assert pairs > 1000
    # Within 3 mm / 0.1 degrees of the truth (noisy synthetic depth).
    assert t1 < 0.003 and r1 < 0.1 and t0 > 3 * t1 and r0 > 4 * r1


@pytest.mark.parametrize('covis_min', [0, CFG.dense.dense_covis_min])
def test_refinement_pulls_perturbed_keyframes_back_to_their_depth(room, covis_min):
    camera, frames = room
    cfg = CFG.replace(dense_covis_min=covis_min)
    tracker = _tracked(camera, frames, cfg)
    kfs = [tracker.map.keyframes[i] for i in sorted(tracker.map.keyframes)]
    assert len(kfs) >= 5
    gt = {round(f.stamp, 6): f.gt_pose for f in frames}
    G = [gt[round(k.stamp, 6)] for k in kfs]
    def step_errors():
        # Error of each keyframe-to-keyframe motion against the ground truth's.
        return np.array([_rel_error(se3_inverse(a.T_wc) @ b.T_wc, se3_inverse(ga) @ gb)
                         for a, b, ga, gb in zip(kfs, kfs[1:], G, G[1:])])
    rng = np.random.default_rng(0)
    for k in kfs[1:]:                                 # the first keyframe is the gauge
        k.T_wc = k.T_wc @ se3_exp(np.r_[rng.normal(0, 0.004, 3), rng.normal(0, 0.004, 3)])
    before = step_errors()
    # local_window 0: every covisible pair counts as a revisit (the strictest case).
    report = dense_refine.refine_keyframes(tracker.map, tracker.camera, cfg.dense,
                                           cfg.replace(local_window=0).ba)
    after = step_errors()
    assert report['ok'] and report['edges'] >= len(kfs) and report['rejected'] == 0
    assert report['final_cost'] < report['initial_cost']
    # Measured: 7.3 mm / 0.41 deg per step after the noise; refined along the chain alone
    # 4.5 mm / 0.17 deg (the graph trusts the BA's relative poses about as much as ICP, so
    # half of it stays), with the covisible pairs' BA relative poses too 6.0 mm / 0.27 deg:
    # noise drawn per keyframe is in those edges as well, which real BA errors, shared by
    # neighbouring keyframes, are much less.
    t_ratio, r_ratio = (0.75, 0.55) if covis_min == 0 else (0.9, 0.75)
    assert np.median(after[:, 0]) < t_ratio * np.median(before[:, 0])
    assert np.median(after[:, 1]) < r_ratio * np.median(before[:, 1])
    assert tracker.map.epoch >= 1


def test_optimize_global_runs_the_refinement_only_when_switched_on(room):
    from mmdslam_ros.tracking.landmarks import Map
    camera, frames = room
    report = dense_refine.refine_keyframes(Map(), camera, CFG.dense, CFG.ba)
    assert not report['ok'] and 'fewer than 3 keyframes' in report['message']
    assert TrackerConfig().dense.dense_gaps == 2          # on by default (see the config)
    moved = {}
    for gaps in (0, 2):
        tracker = _tracked(camera, frames[:24], CFG.replace(dense_gaps=gaps))
        gba = tracker.optimize_global()
        assert gba['ok']
        dense = gba['dense']
        if gaps == 0:
            assert dense is None
        else:
            assert dense['ok'] and dense['edges'] > 0
        moved[gaps] = {i: k.T_wc.copy() for i, k in tracker.map.keyframes.items()}
    # Same inputs, inline mapping: the two runs differ only by the dense step.
    common = sorted(set(moved[0]) & set(moved[2]))
    assert len(common) >= 3
    assert max(np.abs(moved[0][i] - moved[2][i]).max() for i in common) > 1e-5


def test_covisible_keyframes_keep_their_ba_relative_pose_against_biased_icp(room, monkeypatch):
    # ICP that disagrees with BA by the same 2 mm on every edge (a surface bias): along the
    # chain alone the disagreements add up; the BA's relative poses of covisible keyframes
    # (dense_covis_min) hold keyframes that share a view, further apart than local BA's
    # window, where BA put them.
    camera, frames = room
    tracker = _tracked(camera, frames, CFG)
    bias = se3_exp(np.r_[0.002, 0.0, 0.0, 0.0, 0.0, 0.0])
    monkeypatch.setattr(dense_refine, 'align', lambda a, b, T_ab: (T_ab @ bias, 5000))
    ids = sorted(tracker.map.keyframes)
    start = {i: tracker.map.keyframes[i].T_wc.copy() for i in ids}
    with tracker.map.lock:
        covis = tracker.map.shared_points(ids)
    # Pairs further apart than the local window count as revisits; a short window here
    # makes this short sequence's covisible pairs such.
    window = 2
    pairs = [(a, b) for a in range(len(ids)) for b in range(a + window + 1, len(ids))
             if covis[a, b] >= CFG.dense.dense_covis_min]
    assert len(pairs) >= 3

    def drift(min_shared):
        for i in ids:
            tracker.map.keyframes[i].T_wc = start[i].copy()
        cfg = CFG.replace(dense_covis_min=min_shared, local_window=window)
        report = dense_refine.refine_keyframes(tracker.map, camera, cfg.dense, cfg.ba)
        assert report['ok'] and (report['covisibility_edges'] > 0) == (min_shared > 0)
        T = {i: tracker.map.keyframes[i].T_wc for i in ids}
        return np.mean([_rel_error(se3_inverse(start[ids[a]]) @ start[ids[b]],
                                   se3_inverse(T[ids[a]]) @ T[ids[b]])[0] for a, b in pairs])
    chain, essential = drift(0), drift(CFG.dense.dense_covis_min)
    assert essential < 0.5 * chain

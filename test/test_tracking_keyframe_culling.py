"""Keyframe culling (ORB-SLAM's 90 % rule) and the retired keyframes it leaves behind."""
from dataclasses import replace

import numpy as np
import pytest

from mmdslam_ros.camera import Camera
from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
from mmdslam_ros.evaluation.ate import ate_rmse
from mmdslam_ros.geometry import se3_exp
from mmdslam_ros.tracking import keyframe_culling as kfc
from mmdslam_ros.tracking.config import BAConfig, TrackerConfig
from mmdslam_ros.tracking.features import FrameFeatures, LineFeatures, PointFeatures
from mmdslam_ros.tracking.global_ba import move_landmarks
from mmdslam_ros.tracking.keyframe_culling import cull_keyframes
from mmdslam_ros.tracking.landmarks import Map, MapKeyframe
from mmdslam_ros.tracking.tracker import Tracker

CAMERA = Camera(256.0, 256.0, 160.0, 120.0, 320, 240)
N_POINTS = 100


def _keyframe(map_, kf_id, point_lm, octave=0, depth=1.5):
    n = len(point_lm)
    pts = PointFeatures(uv=np.zeros((n, 2)), octave=np.full(n, octave),
                        angle=np.zeros(n), sigma2=np.ones(n), desc=np.zeros((n, 32), np.uint8),
                        depth=np.broadcast_to(np.asarray(depth, float), (n,)).copy())
    T_wc = se3_exp(np.array([0.1 * kf_id, 0, 0, 0, 0.02 * kf_id, 0]))
    kf = MapKeyframe(kf_id, float(kf_id), T_wc, FrameFeatures(pts, LineFeatures.empty()),
                     np.array(point_lm, np.int64), np.zeros(0, np.int64),
                     np.zeros((240, 320, 3), np.uint8), np.zeros((240, 320), np.float32),
                     CAMERA)
    assert map_.new_keyframe_id() == kf_id
    map_.add_keyframe(kf)
    return kf


def _map(n_kfs=5, octaves=None, depths=None):
    """A map whose keyframes all observe the same N_POINTS points."""
    map_ = Map()
    map_.points.add(pos=np.random.default_rng(0).normal(size=(N_POINTS, 3)),
                    first_kf=np.zeros(N_POINTS, np.int64))
    for i in range(n_kfs):
        _keyframe(map_, i, np.arange(N_POINTS), (octaves or {}).get(i, 0),
                  (depths or {}).get(i, 1.5))
    return map_


def test_a_keyframe_whose_points_three_others_see_is_culled_and_the_rule_can_be_off():
    map_ = _map()
    cfg = BAConfig()
    # Candidates in covisibility order (all tie: newest first). Keyframe 3's points are
    # seen by 0, 1, 2, 4; once 3 is gone, 2's by 0, 1, 4; then 1's by 0 and 4 only.
    assert cull_keyframes(map_, map_.keyframes[4], cfg) == [3, 2]
    assert sorted(map_.keyframes) == [0, 1, 4]
    assert sorted(map_.retired) == [2, 3]
    np.testing.assert_array_equal(map_.points.n_obs, 3)
    off = _map()
    assert cull_keyframes(off, off.keyframes[4], BAConfig(kf_cull_ratio=0.0)) == []
    assert sorted(off.keyframes) == [0, 1, 2, 3, 4]


def test_only_close_points_seen_at_a_similar_scale_make_a_keyframe_redundant():
    cfg = BAConfig()
    # Keyframe 3 sees its points two pyramid levels finer than the others do: they see
    # less detail of them, so 3 is kept (2 and 1 are not at their own level either way).
    coarse = _map(octaves={0: 2, 1: 2, 2: 2, 4: 2})
    assert 3 not in cull_keyframes(coarse, coarse.keyframes[4], cfg)
    assert 3 in coarse.keyframes
    # One level coarser still counts.
    near = _map(octaves={0: 1, 1: 1, 2: 1, 4: 1})
    assert 3 in cull_keyframes(near, near.keyframes[4], cfg)
    # Far points carry no metric depth row: a keyframe with only those is never culled.
    far = _map(depths={1: 5.0, 2: 5.0, 3: 5.0})
    assert cull_keyframes(far, far.keyframes[4], cfg) == []


def test_the_first_and_the_mapped_keyframe_are_never_culled():
    """Keyframe 0 holds the gauge and the keyframe just mapped is the newest: both stay,
    redundant or not. Here keyframe 0 shares the most with keyframe 4 (20 far points more),
    so it would be the first candidate, and its close points are as redundant as any."""
    map_ = Map()
    map_.points.add(pos=np.zeros((N_POINTS + 20, 3)), first_kf=np.zeros(N_POINTS + 20, np.int64))
    all_ids, close_ids = np.arange(N_POINTS + 20), np.arange(N_POINTS)
    depth0 = np.r_[np.full(N_POINTS, 1.5), np.full(20, 5.0)]
    for i in range(5):
        _keyframe(map_, i, all_ids if i in (0, 4) else close_ids, depth=depth0 if i in (0, 4)
                  else 1.5)
    cfg = BAConfig()
    assert map_.covisible(4, 2)[1] == 0
    kf0 = map_.keyframes[0]
    own = (kfc._close_points(map_, kf0, cfg), kfc._alive_lines(map_, kf0))
    obs = kfc._observations(map_, kf0.point_lm[own[0]], own[1])
    assert kfc.is_redundant(kfc.redundancy(map_, kf0, own, obs, np.zeros(6, bool), cfg), 0.9)
    culled = cull_keyframes(map_, map_.keyframes[4], cfg)
    assert culled == [3, 2] and 0 in map_.keyframes and 4 in map_.keyframes


@pytest.mark.parametrize('shared', [True, False])
def test_a_keyframe_holding_lines_no_other_sees_is_kept(shared):
    """Where texture is poor the lines carry the pose: redundant points are not enough."""
    map_ = _map()
    map_.lines.add(P=np.zeros((10, 3)), Q=np.ones((10, 3)), first_kf=np.zeros(10, np.int64))
    for i in ([0, 1, 2, 3, 4] if shared else [3]):
        kf = map_.keyframes[i]
        kf.line_lm = np.arange(10)
        np.add.at(map_.lines._cols['n_obs'], kf.line_lm, 1)
    culled = cull_keyframes(map_, map_.keyframes[4], BAConfig())
    assert (3 in culled) == shared


def test_a_retired_keyframe_follows_its_parent_and_its_landmarks_move_with_it():
    map_ = _map()
    map_.points.add(pos=np.zeros((1, 3)), first_kf=np.array([3]))   # seen by 3 alone
    map_.keyframes[3].point_lm = np.append(map_.keyframes[3].point_lm, N_POINTS)
    map_.points._cols['n_obs'][N_POINTS] = 1
    T3 = map_.keyframes[3].T_wc.copy()
    map_.retire_keyframe(3, 2)
    assert not map_.points.alive[N_POINTS]      # no keyframe observes it any more
    assert map_.points.alive[:N_POINTS].all()
    np.testing.assert_allclose(map_.pose_wc(3), T3, atol=1e-12)
    assert map_.live_id(3) == 2 and map_.covisible(3, 3)[0] == 2
    # The parent moves (a loop, global BA): the retired keyframe moves with it.
    C = se3_exp(np.array([0.05, -0.02, 0.01, 0.01, 0.0, 0.03]))
    map_.keyframes[2].T_wc = C @ map_.keyframes[2].T_wc
    np.testing.assert_allclose(map_.pose_wc(3), C @ T3, atol=1e-12)
    # Its parent retired too: it moves to the grandparent, at the same pose.
    map_.retire_keyframe(2, 1)
    assert map_.retired[3][0] == 1
    np.testing.assert_allclose(map_.pose_wc(3), C @ T3, atol=1e-12)
    poses = map_.all_poses()
    assert list(poses) == [0, 1, 2, 3, 4] and poses[3][0] == 3.0
    # Landmarks created by a retired keyframe take its parent's correction.
    map_.points.add(pos=np.ones((1, 3)), first_kf=np.array([3]))
    move_landmarks(map_, {1: C}, len(map_.points), 0)
    np.testing.assert_allclose(map_.points.pos[-1], C[:3, :3] @ np.ones(3) + C[:3, 3])


@pytest.fixture(scope='module')
def pausing_room():
    """A camera that moves for 40 frames, then stands still for 40 (a robot waiting):
    the keyframe rule keeps making keyframes of one view."""
    seq = SyntheticSequence(noisy(SyntheticConfig('office_boxes', 320, 240, 40)))
    frames = [seq[i] for i in range(40)]
    dt = frames[1].stamp - frames[0].stamp
    rng = np.random.default_rng(3)
    last = frames[-1]
    # Fresh sensor noise each frame (an unchanged depth image reads as a frozen sensor).
    frames += [replace(last, stamp=last.stamp + dt * (k + 1),
                       depth=(last.depth * (1 + 0.001 * rng.standard_normal(last.depth.shape))
                              ).astype(np.float32)) for k in range(40)]
    return seq, frames


@pytest.mark.parametrize('ratio', [0.9, 0.0])
def test_the_tracker_culls_redundant_keyframes_and_keeps_every_frame(pausing_room, ratio):
    seq, frames = pausing_room
    cfg = TrackerConfig().replace(local_mapping_thread=False, kf_cull_ratio=ratio)
    tracker = Tracker(seq.camera, cfg)
    try:
        results = [tracker.track(f) for f in frames]
        assert all(r.state in ('initialised', 'ok') for r in results)
        made = [r.keyframe_id for r in results if r.is_keyframe]
        culled = tracker.stats['keyframes_culled']
        assert (culled > 0) == (ratio > 0)
        assert len(tracker.map.keyframes) == len(made) - culled
        # Every keyframe the mapper was sent still has a pose, at its parent's motion.
        corrections = tracker.pop_pose_corrections()
        assert sorted(corrections) == made
        assert sorted(tracker.keyframe_poses()) == made
        if tracker.backend.loop_closer is not None:
            assert not set(tracker.backend.loop_closer.db.vectors) & set(tracker.map.retired)
        stamps, poses = tracker.trajectory()
        ate = ate_rmse(np.array([f.stamp for f in frames]),
                       np.array([f.gt_pose for f in frames]), stamps, poses)
        assert ate.n_matched == len(frames)
        assert ate.rmse < 0.01
    finally:
        tracker.close()

"""The point-line RGB-D tracker end to end on a short noisy synthetic sequence (paper §III-A)."""
import warnings
from dataclasses import replace

import cv2
import numpy as np
import pytest

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
from mmdslam_ros.evaluation.ate import ate_rmse
from mmdslam_ros.geometry import se3_inverse, transform_points
from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.tracking.config import TrackerConfig
from mmdslam_ros.tracking.features import clean_depth
from mmdslam_ros.tracking.relocalisation import relocalise
from mmdslam_ros.tracking.tracker import MAX_EXTRAPOLATION, Tracker

N_FRAMES = 60


@pytest.fixture(scope='module')
def seq():
    return SyntheticSequence(noisy(SyntheticConfig('atlanta_room', 320, 240, N_FRAMES)))


@pytest.fixture(scope='module')
def frames(seq):
    return [seq[i] for i in range(len(seq))]


def _run(camera, frames, **overrides):
    cfg = TrackerConfig().replace(local_mapping_thread=False, **overrides)
    tracker = Tracker(camera, cfg)
    results = [tracker.track(f) for f in frames]
    return tracker, results


@pytest.fixture(scope='module')
def lines_on(seq, frames):
    tracker, results = _run(seq.camera, frames)
    # pop once here so that tests see what one BA-consuming caller would see
    records = tracker.pop_keyframes()
    corrections = tracker.pop_pose_corrections()
    yield tracker, results, records, corrections
    tracker.close()


def _ate(seq, tracker):
    stamps, poses = tracker.trajectory()
    return ate_rmse(seq.stamps, seq.gt_poses, stamps, poses)


def test_tracks_the_whole_sequence_accurately_with_lines(seq, lines_on):
    tracker, results, _, _ = lines_on
    states = [r.state for r in results]
    assert states[0] == 'initialised'
    assert states.count('ok') == N_FRAMES - 1
    ate = _ate(seq, tracker)
    assert ate.n_matched == N_FRAMES
    # At 320x240 (fx = 256) one pixel spans ~1 cm on the walls 2.5-3 m away and ORB corners
    # are located to ~0.7 px; with ~300 inliers per frame and BA, a few mm is expected, so
    # 1 cm leaves room for noise without hiding a real failure (a lost track costs > 5 cm).
    assert ate.rmse < 0.01
    assert all(r.T_wc.shape == (4, 4) and r.time_ms > 0 for r in results)


def test_lines_are_detected_matched_and_used(lines_on):
    tracker, results, _, _ = lines_on
    n_lines = np.array([r.n_lines for r in results[1:]])
    assert np.median(n_lines) >= 15  # line inliers of the pose fit, per frame
    assert tracker.stats['lines_matched'] >= tracker.stats['line_residuals'] > 20 * N_FRAMES
    lines = tracker.line_map()
    assert lines.ndim == 3 and lines.shape[1:] == (2, 3) and len(lines) >= 30
    assert tracker.line_ids().shape == (len(lines),)
    assert np.all(np.linalg.norm(lines[:, 0] - lines[:, 1], axis=1) > 0.02)


def test_lines_off_runs_without_any_line_work(seq, frames):
    tracker, results = _run(seq.camera, frames[:30], use_lines=False)
    tracker.close()
    assert all(r.n_lines == 0 for r in results)
    assert tracker.stats['lines_matched'] == 0
    assert len(tracker.line_map()) == 0
    assert all(len(k.lines_w) == 0 for k in tracker.pop_keyframes())
    assert _ate(seq, tracker).rmse < 0.015


def test_keyframe_records_are_well_formed_and_on_the_surface(seq, frames, lines_on):
    tracker, results, records, _ = lines_on
    assert len(records) == sum(r.is_keyframe for r in results) >= 3
    assert [k.id for k in records] == [r.keyframe_id for r in results if r.is_keyframe]
    G0 = se3_inverse(seq.gt_poses[0])  # the tracker's world is the first camera
    by_stamp = {f.stamp: f for f in frames}
    for kf in records:
        assert isinstance(kf, Keyframe)
        n, m = len(kf.point_ids), len(kf.line_ids)
        assert n >= 100 and kf.points_w.shape == (n, 3) and kf.point_colors.shape == (n, 3)
        assert kf.lines_w.shape == (m, 2, 3) and m >= 10
        assert kf.color.shape == (240, 320, 3) and kf.depth.dtype == np.float32
        frame = by_stamp[kf.stamp]
        # map points seen by the keyframe lie on the true surface: compare their depth in
        # the true camera with the noise-free-ish rendered depth at their projection
        T_cw = se3_inverse(G0 @ frame.gt_pose)
        P_c = transform_points(T_cw, kf.points_w)
        uv = np.rint(seq.camera.project(P_c)).astype(int)
        inside = ((uv >= 0) & (uv < [320, 240])).all(1) & (P_c[:, 2] > 0)
        assert inside.mean() > 0.95
        d = clean_depth(frame.depth, 0.1, 8.0)[uv[inside, 1], uv[inside, 0]]
        ok = d > 0
        err = np.abs(P_c[inside, 2][ok] - d[ok])
        assert np.median(err) < 0.02
    assert tracker.pop_keyframes() == []  # popped once


def test_pose_corrections_after_ba(lines_on):
    tracker, _, records, corrections = lines_on
    assert tracker.stats['ba_runs'] >= 2 and tracker.stats['mean_ba_ms'] > 0
    assert corrections is not None
    poses = tracker.keyframe_poses()
    assert set(corrections) == set(poses) == {k.id for k in records}
    for kf_id, T in corrections.items():
        np.testing.assert_allclose(T, poses[kf_id][1])
    # BA moved the keyframes off the poses they were created with, but only a little
    moved = [np.linalg.norm(corrections[k.id][:3, 3] - k.T_wc[:3, 3]) for k in records]
    assert max(moved) > 0 and max(moved) < 0.05
    np.testing.assert_allclose(corrections[0], np.eye(4))  # the first keyframe is fixed
    assert tracker.pop_pose_corrections() is None  # nothing new since


def test_bad_frames_are_skipped_with_a_message(seq, frames):
    tracker = Tracker(seq.camera, TrackerConfig().replace(local_mapping_thread=False))
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        blank = tracker.track(replace(frames[0], depth=np.zeros_like(frames[0].depth)))
        nan = tracker.track(replace(frames[0], depth=np.full_like(frames[0].depth, np.nan)))
        small = tracker.track(replace(frames[0], color=frames[0].color[:100]))
        first = tracker.track(frames[0])
        again = tracker.track(frames[0])  # same stamp: out of order
        ok = tracker.track(frames[1])
    tracker.close()
    assert blank.state == nan.state == small.state == again.state == 'skipped'
    assert 'depth' in blank.message and 'depth' in nan.message
    assert 'colour' in small.message and 'stamp' in again.message
    assert first.state == 'initialised' and ok.state == 'ok'
    assert tracker.stats['skipped'] == 4
    # NaN and negative depth count as invalid, valid pixels are kept
    depth = frames[0].depth.copy()
    depth[:10] = np.nan
    depth[10:20] = -1.0
    cleaned = clean_depth(depth, 0.1, 8.0)
    assert np.all(cleaned[:20] == 0) and np.array_equal(cleaned[20:], frames[0].depth[20:])


def test_skips_warn_unless_the_caller_reports_them_itself(seq, frames):
    """The tracker node reports result.message; a catch_warnings on its worker thread
    would not be thread-safe, so the tracker's own warning can be switched off."""
    tracker = Tracker(seq.camera, TrackerConfig().replace(local_mapping_thread=False))
    blank = replace(frames[0], depth=np.zeros_like(frames[0].depth))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        tracker.track(blank)
        tracker.warn_skips = False
        quiet = tracker.track(blank)
    tracker.close()
    assert [str(w.message) for w in caught] == [quiet.message]
    assert quiet.state == 'skipped' and 'depth' in quiet.message


def test_recovers_after_a_gap_without_restarting_the_map(seq, frames):
    tracker = Tracker(seq.camera, TrackerConfig().replace(local_mapping_thread=False))
    for f in frames[:21]:
        tracker.track(f)
    n_kf = len(tracker.keyframe_poses())
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        gap = [tracker.track(replace(f, depth=np.zeros_like(f.depth))) for f in frames[21:26]]
    # then the camera is 20 frames further on: the motion model cannot bridge that
    after = [tracker.track(f) for f in frames[40:]]
    tracker.close()
    assert all(r.state == 'skipped' for r in gap)
    assert after[0].state == 'relocalised' and 'keyframe' in after[0].message
    assert all(r.state == 'ok' for r in after[1:])
    assert tracker.stats['relocalised'] == 1
    poses = tracker.keyframe_poses()
    assert 0 in poses and len(poses) > n_kf  # the old map was kept and extended
    np.testing.assert_allclose(poses[0][1], np.eye(4))
    assert _ate(seq, tracker).rmse < 0.015


def test_relocalise_finds_the_pose_from_keyframes_alone(seq, frames, lines_on):
    tracker = lines_on[0]
    gray = cv2.cvtColor(frames[45].color, cv2.COLOR_RGB2GRAY)
    feats = tracker.extractor.extract(gray, clean_depth(frames[45].depth, 0.1, 8.0))
    found = relocalise(tracker.map, feats, seq.camera, tracker.cfg.tracking,
                       tracker.cfg.matching)
    assert found is not None
    kf_id, T_cw = found
    assert kf_id in tracker.keyframe_poses()
    T_true = se3_inverse(seq.gt_poses[0]) @ frames[45].gt_pose
    assert np.linalg.norm(se3_inverse(T_cw)[:3, 3] - T_true[:3, 3]) < 0.05


def test_local_mapping_thread_matches_inline_mode(seq, frames):
    tracker = Tracker(seq.camera, TrackerConfig().replace(local_mapping_thread=True))
    results = [tracker.track(f) for f in frames[:30]]
    tracker.close()
    assert tracker.backend.local_mapper._thread is None  # stopped
    assert all(r.state in ('initialised', 'ok') for r in results)
    assert tracker.stats['ba_runs'] >= 1
    stamps, poses = tracker.trajectory()
    assert len(stamps) == 30 and poses.shape == (30, 4, 4)
    inline, inline_results = _run(seq.camera, frames[:30])
    inline.close()
    assert inline.backend.local_mapper._thread is None  # inline mode never started one
    assert all(r.state in ('initialised', 'ok') for r in inline_results)
    ate_thread, ate_inline = _ate(seq, tracker).rmse, _ate(seq, inline).rmse
    assert ate_thread < 0.015 and ate_inline < 0.015
    # On the thread, BA results land a few frames later and queued keyframes share one BA;
    # the trajectories still agree to a fraction of a millimetre (measured: ~0.1 mm).
    assert abs(ate_thread - ate_inline) < 0.005
    assert abs(tracker.stats['keyframes'] - inline.stats['keyframes']) <= 1
    tracker.reset()
    assert len(tracker.keyframe_poses()) == 0 and len(tracker.trajectory()[0]) == 0
    tracker.close()


class _CorrectingLock:
    """The map's re-entrant lock, applying a whole-map correction (a rigid move of every
    keyframe and landmark, the epoch bumped, as loop closing and global BA write it) on
    its `at`-th outermost acquisition from now: another thread's correction landing right
    before one of the tracker's critical sections (never inside one: the lock is held)."""

    def __init__(self, tracker, at: int, G: np.ndarray):
        self.inner, self.map, self.at, self.G = tracker.map.lock, tracker.map, at, G
        self.n, self.depth = 0, 0

    def acquire(self, *args, **kwargs):
        ok = self.inner.acquire(*args, **kwargs)
        self.depth += 1
        if self.depth > 1:
            return ok
        self.n += 1
        if self.n == self.at:
            m, G = self.map, self.G
            for kf in m.keyframes.values():
                kf.T_wc = G @ kf.T_wc
            m.points._cols['pos'][:len(m.points)] = transform_points(G, m.points.pos)
            for end in ('P', 'Q'):
                m.lines._cols[end][:len(m.lines)] = transform_points(G, getattr(m.lines, end))
            m.epoch += 1
        return ok

    def release(self):
        self.depth -= 1
        self.inner.release()

    __enter__ = acquire

    def __exit__(self, *exc):
        self.release()


def test_a_correction_landing_anywhere_in_a_frame_moves_the_frame_with_the_map(seq, frames):
    # A correction moves the map between two of the tracker's critical sections of one
    # frame; the frame must end up in the corrected map's frame like every other
    # (stored relative to its keyframe), not carried twice nor left behind.
    G = np.eye(4)
    G[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.05, 0.0]))[0]
    G[:3, 3] = [0.12, -0.05, 0.08]
    first, hit, n_sections = 12, 14, None
    k = 1
    while n_sections is None or k <= n_sections:
        cfg = TrackerConfig().replace(local_mapping_thread=False, use_loop_closing=False)
        tracker = Tracker(seq.camera, cfg)
        for f in frames[:hit]:
            tracker.track(f)
        lock = _CorrectingLock(tracker, k, G)
        tracker.map.lock = lock
        result = tracker.track(frames[hit])
        tracker.map.lock = lock.inner
        n_sections = lock.n if n_sections is None else n_sections
        for f in frames[hit + 1:hit + 3]:
            tracker.track(f)
        stamps, poses = tracker.trajectory()
        tracker.close()
        assert result.state == 'ok' and len(stamps) == hit + 3, (k, result.state)
        # Every frame is in one frame of reference: the motion between consecutive
        # frames is the true one (the synthetic camera moves ~1 cm per frame).
        gt = dict(zip(np.round(seq.stamps, 6), seq.gt_poses))
        for i in range(first, hit + 3):
            est = se3_inverse(poses[i - 1]) @ poses[i]
            true = se3_inverse(gt[round(stamps[i - 1], 6)]) @ gt[round(stamps[i], 6)]
            jump = np.linalg.norm(est[:3, 3] - true[:3, 3])
            assert jump < 0.02, (f'correction on critical section {k} of {n_sections}: '
                                 f'frame {i} jumps {100 * jump:.1f} cm')
        k += 1
    assert n_sections >= 3


def test_each_tracked_frame_fits_with_the_constant_velocity_prior(seq, frames, monkeypatch):
    from mmdslam_ros.tracking import tracker as tracker_module
    seen = []
    real = tracker_module.refine_pose

    def spy(T_cw0, obs, cam, cfg, coarse=False):
        seen.append(obs.prior)
        return real(T_cw0, obs, cam, cfg, coarse)
    monkeypatch.setattr(tracker_module, 'refine_pose', spy)
    for sigma, on in ((0.01, True), (0.0, False)):
        seen.clear()
        tracker, results = _run(seq.camera, frames[:6], use_loop_closing=False,
                                motion_prior_sigma_m=sigma)
        tracker.close()
        assert [r.state for r in results[1:]] == ['ok'] * 5
        # Frame 1 has no measured velocity yet; every later fit carries the prediction.
        with_prior = [p is not None for p in seen]
        assert any(with_prior) == on and (not on or with_prior[-1])
        if on:
            T_pred, stds = next(p for p in seen if p is not None)
            np.testing.assert_allclose(stds, [0.01] * 3 + [np.radians(1.0)] * 3)
            assert T_pred.shape == (4, 4)


def test_next_frame_prefetch_gives_the_same_poses_and_is_used(seq, frames, lines_on):
    """Features of frame k+1 extracted while frame k is fitted (`next_frame`) are the
    features the tracker would extract itself, so the trajectory is the same."""
    tracker_ref = lines_on[0]
    cfg = TrackerConfig().replace(local_mapping_thread=False)
    tracker = Tracker(seq.camera, cfg)
    results = [tracker.track(f, frames[i + 1] if i + 1 < len(frames) else None)
               for i, f in enumerate(frames)]
    try:
        assert [r.state for r in results] == ['initialised'] + ['ok'] * (N_FRAMES - 1)
        # Every frame from the third on: the first initialises the map, and the second is
        # announced by a call made before that map existed.
        assert tracker.stats['prefetched'] == N_FRAMES - 2
        _, poses = tracker.trajectory()
        _, poses_ref = tracker_ref.trajectory()
        np.testing.assert_allclose(poses, poses_ref, atol=1e-9)
    finally:
        tracker.close()


def test_prefetch_of_another_or_a_bad_frame_is_dropped(seq, frames):
    """A caller may announce one frame and hand over another; a bad announced frame is
    reported when it is tracked, as without the prefetch."""
    tracker = Tracker(seq.camera, TrackerConfig().replace(local_mapping_thread=False))
    try:
        tracker.track(frames[0])
        assert tracker.track(frames[1], frames[2]).state == 'ok'
        # frames[2] was announced; frames[3] comes instead: tracked from its own features.
        assert tracker.track(frames[3], frames[4]).state == 'ok'
        assert tracker.stats['prefetched'] == 0
        assert tracker.track(frames[4]).state == 'ok'
        assert tracker.stats['prefetched'] == 1
        small = replace(frames[5], color=frames[5].color[:100], depth=frames[5].depth[:100])
        assert tracker.track(frames[5], small).state == 'ok'
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter('always')
            bad = tracker.track(small)
        assert bad.state == 'skipped' and 'colour is (100, 320, 3)' in bad.message
        assert any('colour is (100, 320, 3)' in str(w.message) for w in caught)
        assert tracker.track(frames[6]).state == 'ok'
    finally:
        tracker.close()


def test_motion_model_spans_a_dropped_frame_in_time(seq, frames, monkeypatch):
    """The constant-velocity prediction covers the time elapsed, not one frame: a sensor
    that drops frame k+1 has moved the camera by two steps when frame k+2 arrives, and the
    motion prior is loosened by the same factor (found on loop_room's realistic sensor,
    where per-frame prediction put frames after a drop 5-7 cm off)."""
    tracker = Tracker(seq.camera, TrackerConfig().replace(local_mapping_thread=False))
    try:
        for f in frames[:30]:
            tracker.track(f)
        V = tracker._velocity
        assert tracker._velocity_dt == pytest.approx(frames[29].stamp - frames[28].stamp)

        m, scale = tracker._motion(frames[30].stamp)
        assert scale == 1.0 and np.allclose(m, V)
        m, scale = tracker._motion(frames[31].stamp)    # frame 30 dropped
        assert scale == pytest.approx(2.0, rel=1e-6)
        np.testing.assert_allclose(m, V @ V, atol=1e-9)
        _, scale = tracker._motion(frames[59].stamp)    # a dropout: bounded extrapolation
        assert scale == pytest.approx(MAX_EXTRAPOLATION)
        with tracker.map.lock:                          # the prediction uses that motion
            T_pred, scale = tracker._predict_locked(frames[31].stamp)
        assert scale == pytest.approx(2.0, rel=1e-6)
        np.testing.assert_allclose(T_pred, V @ V @ se3_inverse(tracker._current_T_wc()),
                                   atol=1e-9)
        # The frame after the gap is fitted with the prior twice as loose, and its
        # velocity spans the gap.
        from mmdslam_ros.tracking import tracker as tracker_module
        seen, real = [], tracker_module.refine_pose

        def spy(T_cw0, obs, cam, cfg, coarse=False):
            seen.append(obs.prior)
            return real(T_cw0, obs, cam, cfg, coarse)
        monkeypatch.setattr(tracker_module, 'refine_pose', spy)
        assert tracker.track(frames[31]).state == 'ok'
        assert seen and all(p is not None for p in seen)
        np.testing.assert_allclose(seen[0][1], [0.02] * 3 + [np.radians(2.0)] * 3)
        assert tracker._velocity_dt == pytest.approx(frames[31].stamp - frames[29].stamp)
    finally:
        tracker.close()

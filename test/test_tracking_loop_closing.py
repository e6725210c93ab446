"""Loop closing end to end on a looped synthetic sequence with injected drift (§III-A).

The camera turns a little more than once around the room, so its last frames see what
its first frames saw. A third of the way round, the map made since the last keyframe is
moved by a rigid transform (6 cm, 3 degrees) and its observations of older landmarks are
cut: as after a tracking glitch, everything after that point is consistently wrong and
no local step can notice. Only loop closing, when the camera is back at the start, can.
"""
from dataclasses import replace

import numpy as np
import pytest

from mmdslam_ros.datasets.synthetic import (
    SyntheticConfig,
    SyntheticSequence,
    camera_rotation,
    noisy,
)
from mmdslam_ros.evaluation.ate import ate_rmse
from mmdslam_ros.geometry import se3_exp, se3_inverse
from mmdslam_ros.tracking import loop_closing
from mmdslam_ros.tracking.config import FeatureConfig, TrackerConfig
from mmdslam_ros.tracking.features import FeatureExtractor, clean_depth
from mmdslam_ros.tracking.place_recognition import KeyframeDatabase, Vocabulary
from mmdslam_ros.tracking.tracker import Tracker

N_FRAMES = 150
DRIFT = se3_exp(np.r_[0.06, -0.04, 0.0, 0.0, 0.0, np.deg2rad(3.0)])


def looped_sequence(n: int) -> SyntheticSequence:
    """Return a noisy 320x240 sequence turning 1.08 times around on a 25 cm circle."""
    seq = SyntheticSequence(noisy(SyntheticConfig('atlanta_room', 320, 240, n)))
    a = 2 * np.pi * 1.08 * np.arange(n) / (n - 1)
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        poses[i, :3, :3] = camera_rotation(a[i], -0.08 + 0.05 * np.sin(3 * a[i]), 0.0)
        poses[i, :3, 3] = [0.25 * np.cos(a[i]) - 0.25, 0.25 * np.sin(a[i]), 1.4]
    seq.gt_poses = poses
    return seq


def inject_drift(tracker: Tracker, D: np.ndarray) -> int:
    """Move the newest keyframe and its landmarks by D and cut their ties to the past."""
    m = tracker.map
    with m.lock:
        k0 = max(m.keyframes)
        m.keyframes[k0].T_wc = D @ m.keyframes[k0].T_wc
        for table, cols in ((m.points, ('pos',)), (m.lines, ('P', 'Q'))):
            new = np.flatnonzero(table.first_kf >= k0)
            for c in cols:
                table._cols[c][new] = table._cols[c][new] @ D[:3, :3].T + D[:3, 3]
        for kf in m.keyframes.values():
            for lm, table in ((kf.point_lm, m.points), (kf.line_lm, m.lines)):
                has = np.flatnonzero(lm >= 0)
                cut = (table.first_kf[lm[has]] >= k0) != (kf.id >= k0)
                lm[has[cut]] = -1
    return k0


def _ate(seq, stamps, poses, upto=None):
    keep = slice(None) if upto is None else slice(0, upto)
    return ate_rmse(seq.stamps[keep], seq.gt_poses[keep], stamps[keep], poses[keep]).rmse


@pytest.fixture(scope='module')
def seq():
    return looped_sequence(N_FRAMES)


@pytest.fixture(scope='module')
def looped_run(seq):
    tracker = Tracker(seq.camera, TrackerConfig().replace(local_mapping_thread=False))
    before_loop, loop_frame, cut_kf = None, None, None
    for i in range(N_FRAMES):
        snapshot = tracker.trajectory()
        tracker.track(seq[i])
        if loop_frame is None and tracker.stats['loops_accepted'] > 0:
            before_loop, loop_frame = snapshot, i
        if i == N_FRAMES // 3:
            cut_kf = inject_drift(tracker, DRIFT)
    yield tracker, before_loop, loop_frame, cut_kf
    tracker.close()


def test_loop_is_detected_verified_and_corrected(seq, looped_run):
    tracker, before_loop, loop_frame, cut_kf = looped_run
    stats = tracker.stats
    assert stats['loops_accepted'] >= 1, stats
    assert stats['loops_detected'] == stats['loops_accepted'] + stats['loops_rejected']
    # The same frames before and after the correction.
    ate_before = _ate(seq, *before_loop)
    stamps, poses = tracker.trajectory()
    ate_after = _ate(seq, stamps, poses, upto=len(before_loop[0]))
    assert ate_before > 0.02
    assert ate_after < 0.4 * ate_before
    assert _ate(seq, stamps, poses) < 0.012
    loop = tracker.backend.loop_closer.loops[0]
    # The loop joins the end of the turn to its start, across the injected cut.
    assert loop['candidate'] < cut_kf < loop['keyframe']
    # The correction found is the injected one (6 cm / 3 deg, less what tracking undid).
    assert 0.03 < loop['correction_m'] < 0.12 and 1.5 < loop['correction_deg'] < 4.5
    assert loop['fused_points'] > 20
    assert stats['global_ba_count'] >= 1 and stats['global_ba_ms'] > 0


def test_fusion_left_no_dead_landmark_observed(looped_run):
    tracker = looped_run[0]
    m = tracker.map
    for kf in m.keyframes.values():
        assert m.points.alive[kf.point_lm[kf.point_lm >= 0]].all()
        assert m.lines.alive[kf.line_lm[kf.line_lm >= 0]].all()
    # Keyframes at the end of the turn observe landmarks made at its start again.
    last = m.keyframes[max(m.keyframes)]
    first_kf = m.points.first_kf[last.point_lm[last.point_lm >= 0]]
    assert np.count_nonzero(first_kf <= 2) > 20


def test_verification_rejects_a_place_that_does_not_match(seq, looped_run):
    tracker = looped_run[0]
    loop_closer = tracker.backend.loop_closer
    last = tracker.map.keyframes[max(tracker.map.keyframes)]
    # The keyframe looking most nearly the opposite way sees other walls.
    headings = {i: kf.T_wc[:3, 2] for i, kf in tracker.map.keyframes.items()}
    away = min(headings, key=lambda i: headings[i] @ headings[last.id])
    assert headings[away] @ headings[last.id] < -0.5
    assert loop_closer.verify(last, away) is None
    found = loop_closer.verify(last, 0)
    assert found is not None
    T_cw, n_inliers = found
    # The verified pose is the last keyframe's pose in the (corrected) old map.
    assert np.linalg.norm(se3_inverse(T_cw)[:3, 3] - last.T_wc[:3, 3]) < 0.03
    assert n_inliers >= tracker.cfg.loop.loop_min_inliers


def test_a_revisit_with_few_descriptor_matches_is_confirmed_by_the_guided_search(
        looped_run, monkeypatch):
    """A revisit seen from a new viewpoint shares few descriptor matches (real Kinect
    frames: 20-48 PnP inliers); the seed pose's guided search finds the rest (ORB-SLAM)."""
    tracker = looped_run[0]
    closer = tracker.backend.loop_closer
    last = tracker.map.keyframes[max(tracker.map.keyframes)]
    brute_force = loop_closing.match_brute_force

    def few(*args, **kwargs):
        qa, tb = brute_force(*args, **kwargs)
        return qa[:30], tb[:30]
    monkeypatch.setattr(loop_closing, 'match_brute_force', few)
    found = closer.verify(last, 0)
    assert found is not None and found[1] >= closer.cfg.loop_min_inliers
    assert np.linalg.norm(se3_inverse(found[0])[:3, 3] - last.T_wc[:3, 3]) < 0.03
    # The same 30 matches alone cannot make the 40 inliers a loop needs.
    monkeypatch.setattr(closer, 'cfg', replace(closer.cfg, loop_search_radius=0.0))
    assert closer.verify(last, 0) is None


def test_place_recognition_finds_the_revisited_view(seq):
    vocab = Vocabulary.load()
    assert len(vocab) >= 256
    ext = FeatureExtractor(seq.camera, FeatureConfig(use_lines=False))
    db = KeyframeDatabase()

    def bow(i):
        f = seq[i]
        gray = np.ascontiguousarray(f.color.mean(axis=2).astype(np.uint8))
        return vocab.bow(ext.extract_points(gray, clean_depth(f.depth, 0.1, 8.0)).desc)

    for i in range(0, 120, 10):
        db.add(i, bow(i))
    # Frame 141 looks 8 degrees past where frame 0 looked (1.08 turns in 150 frames).
    found = dict(db.query(bow(141), 20, exclude={110}))
    assert max(found, key=found.get) == 0
    # Views of other walls (50 degrees and more away) score clearly lower.
    assert max(v for i, v in found.items() if i >= 20) < 0.75 * found[0]


def test_vocabulary_path_loads_a_trained_vocabulary_and_a_bad_one_is_named(seq, tmp_path):
    shipped = Vocabulary.load()
    small = Vocabulary(shipped.words[:300].copy(), shipped.idf[:300].copy())
    path = tmp_path / 'mine.npz'
    small.save(path)
    tracker = Tracker(seq.camera, TrackerConfig().replace(local_mapping_thread=False,
                                                          vocabulary_path=str(path)))
    try:
        assert np.array_equal(tracker.backend.loop_closer.vocab.words, small.words)
    finally:
        tracker.close()
    garbage = tmp_path / 'garbage.npz'
    garbage.write_bytes(b'not a vocabulary')
    array = tmp_path / 'array.npy'
    np.save(array, shipped.words)
    for bad, needle in ((tmp_path / 'missing.npz', 'not found'), (garbage, 'not an ORB'),
                        (array, 'not an ORB')):
        with pytest.raises((OSError, ValueError), match=needle):
            Vocabulary.load(bad)
        # the tracker keeps tracking without loop closing and says why
        with pytest.warns(RuntimeWarning, match=f'loop closing disabled.*{bad.name}'):
            tracker = Tracker(seq.camera, TrackerConfig().replace(local_mapping_thread=False,
                                                                  vocabulary_path=str(bad)))
        try:
            assert tracker.backend.loop_closer is None
            assert tracker.track(seq[0]) is not None
        finally:
            tracker.close()


def test_database_scores_equal_bow_score_and_query_ranks_by_them():
    from mmdslam_ros.tracking.place_recognition import bow_score
    rng = np.random.default_rng(4)

    def vector(n):
        ids = rng.choice(1500, n, replace=False)
        w = rng.random(n)
        return dict(zip(ids.tolist(), (w / w.sum()).tolist()))
    db = KeyframeDatabase()
    stored = {k: vector(int(rng.integers(1, 700))) for k in range(40)}
    stored[40] = {}                                  # a keyframe without words
    for k, v in stored.items():
        db.add(k, v)
    q = vector(600)
    got = db.scores(q, list(stored))
    ref = [bow_score(q, v) for v in stored.values()]
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-15)
    top = db.query(q, 5, exclude={3})
    expect = sorted(((s, k) for k, s in zip(stored, ref) if k != 3 and s > 0), reverse=True)
    assert [k for k, _ in top] == [k for _, k in expect[:5]]
    np.testing.assert_allclose([s for _, s in top], [s for s, _ in expect[:5]], rtol=1e-12)

"""The Tracker in a child process (tracking/tracker_process.py): same results, no lost run."""
import os
import signal
import time

import numpy as np
import pytest

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
from mmdslam_ros.tracking.config import TrackerConfig
from mmdslam_ros.tracking.tracker import Tracker
from mmdslam_ros.tracking.tracker_process import TrackerProcess, TrackerProcessError

N_FRAMES = 30
INLINE = TrackerConfig().replace(local_mapping_thread=False)   # deterministic


@pytest.fixture(scope='module')
def seq():
    return SyntheticSequence(noisy(SyntheticConfig('atlanta_room', 320, 240, N_FRAMES)))


@pytest.fixture(scope='module')
def frames(seq):
    return [seq[i] for i in range(len(seq))]


@pytest.fixture(scope='module')
def in_process(seq, frames):
    tracker = Tracker(seq.camera, INLINE)
    results = [tracker.track(f, frames[i + 1] if i + 1 < len(frames) else None)
               for i, f in enumerate(frames)]
    yield tracker, results
    tracker.close()


def test_the_child_tracks_exactly_as_the_tracker_in_process(seq, frames, in_process):
    ref, ref_results = in_process
    tracker = TrackerProcess(seq.camera, INLINE, warn_skips=False)
    try:
        assert tracker.proc.pid != os.getpid() and tracker.proc.poll() is None
        assert tracker.input_camera == seq.camera and tracker.camera == ref.camera
        results = []
        for i, f in enumerate(frames):       # as the node does: submit, then collect
            pending = tracker.submit(f, frames[i + 1] if i + 1 < len(frames) else None)
            results.append(pending.result())
        assert [r.state for r in results] == [r.state for r in ref_results]
        np.testing.assert_allclose([r.T_wc for r in results], [r.T_wc for r in ref_results],
                                   atol=1e-9)
        # Every frame announced as next_frame went over once and was prepared there.
        assert tracker.stats['prefetched'] == ref.stats['prefetched'] == N_FRAMES - 2
        kfs = tracker.pop_keyframes()
        assert [k.id for k in kfs] == [k.id for k in ref.pop_keyframes()] and kfs
        assert tracker.pop_keyframes() == []
        assert kfs[0].color.shape == frames[0].color.shape
        stamps, poses = tracker.trajectory()
        ref_stamps, ref_poses = ref.trajectory()
        np.testing.assert_array_equal(stamps, ref_stamps)
        np.testing.assert_allclose(poses, ref_poses, atol=1e-9)
        # The last frames only (what moving map -> odom needs), here and in process.
        for last in (tracker.trajectory(last=2), ref.trajectory(last=2)):
            np.testing.assert_array_equal(last[0], ref_stamps[-2:])
            np.testing.assert_allclose(last[1], ref_poses[-2:], atol=1e-9)
        assert sorted(tracker.keyframe_poses()) == sorted(ref.keyframe_poses())
        np.testing.assert_allclose(tracker.line_map(), ref.line_map(), atol=1e-9)
        np.testing.assert_allclose(tracker.map_points(), ref.map_points(), atol=1e-9)
        report = tracker.optimize_global()
        assert report['ok'] and tracker.pop_pose_corrections()
        tracker.close()
        assert len(tracker.trajectory()[0]) == N_FRAMES      # queries still answered
    finally:
        tracker.shutdown()
    assert tracker.proc.wait(timeout=30) == 0


def test_a_child_started_early_takes_its_camera_later_and_only_once(seq, frames):
    tracker = TrackerProcess()                 # as the node does, before any frame
    try:
        assert tracker.proc.poll() is None and tracker.camera is None
        tracker.start(seq.camera, INLINE)
        assert tracker.input_camera == seq.camera
        assert tracker.track(frames[0]).state == 'initialised'
        with pytest.raises(ValueError, match='already'):
            tracker.start(seq.camera, INLINE)
    finally:
        tracker.shutdown()


def test_a_rejected_config_raises_as_in_process(seq):
    with pytest.raises(ValueError, match='color_registration'):
        TrackerProcess(seq.camera, TrackerConfig().replace(color_registration='sometimes'))


def test_a_dead_child_raises_a_named_error_and_its_trajectory_is_kept(seq, frames):
    tracker = TrackerProcess(seq.camera, INLINE)
    try:
        for f in frames[:10]:
            tracker.track(f)
        tracker.trajectory()                        # fetched at frame 10 ...
        for f in frames[10:15]:
            tracker.track(f)                        # ... and 5 more tracked
        kf_before = tracker.keyframe_poses()
        os.kill(tracker.proc.pid, signal.SIGKILL)
        with pytest.raises(TrackerProcessError, match='tracker process'):
            tracker.track(frames[15])
        with pytest.raises(TrackerProcessError, match='unusable'):
            tracker.track(frames[16])              # at once, not after a timeout
        assert tracker.failed
        stamps, poses = tracker.trajectory()        # what it had: 15 frames
        np.testing.assert_array_equal(stamps, [f.stamp for f in frames[:15]])
        assert poses.shape == (15, 4, 4)
        assert tracker.keyframe_poses().keys() == kf_before.keys()
        tracker.close()                              # nothing to stop: no error
        assert tracker.line_map().shape == (0, 2, 3)
    finally:
        tracker.shutdown()


def test_a_child_that_stops_answering_is_given_up_on(seq, frames, monkeypatch):
    from mmdslam_ros.tracking import tracker_process
    tracker = TrackerProcess(seq.camera, INLINE)
    try:
        tracker.track(frames[0])
        monkeypatch.setattr(tracker_process, 'CALL_TIMEOUT_S', 2.0)
        os.kill(tracker.proc.pid, signal.SIGSTOP)
        t0 = time.monotonic()
        with pytest.raises(TrackerProcessError, match='did not answer'):
            tracker.track(frames[1])
        assert time.monotonic() - t0 < 30
        assert tracker.proc.wait(timeout=30) == -signal.SIGKILL    # killed, not left
        assert len(tracker.trajectory()[0]) == 1
    finally:
        tracker.shutdown()

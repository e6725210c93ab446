"""Tracking an RGB-D sensor whose colour and depth images are not registered (§III-A).

The tracker warps depth into the colour image and tracks with the colour camera's
intrinsics (`mmdslam_ros.registration`): given the colour/depth map ('fixed') or estimated
from the first frame ('auto'). Local mapping runs inline, loop closing is off: every run
is deterministic.
"""
import warnings
from dataclasses import replace

import numpy as np
import pytest
from synthetic_inputs import boxes_pair, warp_color

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
from mmdslam_ros.evaluation.ate import ate_rmse
from mmdslam_ros.frame import RGBDFrame
from mmdslam_ros.registration import register_depth
from mmdslam_ros.tracking.config import TrackerConfig
from mmdslam_ros.tracking.features import clean_depth
from mmdslam_ros.tracking.tracker import Tracker

# The colour camera of the simulated sensor: focal length x1.08, principal point moved by
# (5, -3) px at 320 wide, i.e. (10, -6) px in the config's 640-wide pixels.
SCALE, TX, TY = 1.08, 5.0, -3.0


@pytest.fixture(scope='module')
def boxes():
    seq = SyntheticSequence(noisy(SyntheticConfig('office_boxes', 320, 240, n_frames=60)))
    frames = [seq[i] for i in range(60)]
    unregistered = [replace(f, color=warp_color(f.color, seq.camera, SCALE, TX, TY))
                    for f in frames]
    return seq.camera, frames, unregistered


def _ate(camera, frames, **overrides):
    cfg = TrackerConfig().replace(local_mapping_thread=False, use_loop_closing=False, **overrides)
    tracker = Tracker(camera, cfg)
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        results = [tracker.track(f) for f in frames]
    tracker.close()
    stamps, poses = tracker.trajectory()
    gt = np.array([f.gt_pose for f in frames])
    ate = ate_rmse(np.array([f.stamp for f in frames]), gt, stamps, poses)
    assert tracker.stats['lost'] == 0 and ate.n_matched == len(frames)
    return ate.rmse, tracker, results


def test_tracker_tracks_in_the_registered_colour_camera(boxes):
    camera, registered, unregistered = boxes
    base, _, _ = _ate(camera, registered)
    off, _, _ = _ate(camera, unregistered)
    fixed, tracker, results = _ate(camera, unregistered, color_registration='fixed',
                                   color_scale=SCALE, color_shift_x=2 * TX,
                                   color_shift_y=2 * TY)
    c = tracker.camera
    assert c.fx == pytest.approx(SCALE * camera.fx) and c.fy == pytest.approx(SCALE * camera.fy)
    assert c.cx == pytest.approx(camera.cx + TX) and c.cy == pytest.approx(camera.cy + TY)
    assert tracker.input_camera == camera
    assert 'depth registered to colour' in results[0].message
    # Measured: 0.20 cm registered, 1.23 cm when colour comes from the other camera and
    # the tracker does not know, 0.22 cm with the colour camera's model.
    assert off > 0.008
    assert fixed < 0.0035 and fixed < 1.5 * base + 0.0005
    # Keyframes go to the mapper as the sensor gave them: its camera and its depth
    # (cleaned, not registered); the mapper registers them itself, so the map's colour
    # camera is found from the sensor camera whether or not tracking registered.
    kf = tracker.pop_keyframes()[0]
    assert kf.camera == camera
    cfg = tracker.cfg
    want = clean_depth(unregistered[0].depth, cfg.tracking.depth_min, cfg.tracking.depth_max)
    assert np.array_equal(kf.depth, want)
    assert not np.array_equal(want, register_depth(want, tracker.color_model, camera))


def _boxes_frame(camera, seed=0):
    """One unregistered RGB-D frame: boxes in front of a wall, each surface its own colour."""
    color, depth = boxes_pair(seed, camera)
    color = warp_color(color, camera, 0.92, -6.0, 2.0)
    return RGBDFrame(0.0, color, depth, camera, np.eye(4), 0)


def test_auto_registration_estimates_the_colour_camera_on_the_first_frame(boxes):
    camera = boxes[0]
    tracker = Tracker(camera, TrackerConfig().replace(
        local_mapping_thread=False, use_loop_closing=False, color_registration='auto'))
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        tracker.track(_boxes_frame(camera))
    tracker.close()
    m, c = tracker.color_model, tracker.camera
    assert m.scale == pytest.approx(0.92, abs=0.01)
    assert m.tx == pytest.approx(-6.0, abs=1.5) and m.ty == pytest.approx(2.0, abs=1.5)
    assert c.fx == pytest.approx(m.scale * camera.fx) and c.cx == pytest.approx(camera.cx + m.tx)
    assert tracker.stats['frames'] == 1
    # A registered sensor stays at the identity: the tracker keeps the given camera.
    same = Tracker(camera, TrackerConfig().replace(
        local_mapping_thread=False, use_loop_closing=False, color_registration='auto'))
    f = boxes[1][0]
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        same.track(f)
    same.close()
    assert same.color_model.is_identity and same.camera == camera


def test_bad_registration_settings_are_refused_by_name(boxes):
    camera = boxes[0]
    with pytest.raises(ValueError, match='color_registration'):
        Tracker(camera, TrackerConfig().replace(color_registration='yes'))
    with pytest.raises(ValueError, match='color_scale'):
        Tracker(camera, TrackerConfig().replace(color_registration='fixed', color_scale=0.0))

"""Tracker robustness on real-sensor defects (paper §III-A on real RGB-D data).

Keypoint depth across a depth edge, colour/depth misregistration, a repeated (stale)
depth frame, lazily computed LBD descriptors, and the real Kinect v1 piece of 7-Scenes
in ../shared (skipped when absent). Local mapping and loop closing run inline, so every
run is deterministic.
"""
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
from mmdslam_ros.evaluation.ate import ate_rmse
from mmdslam_ros.tracking.config import TrackerConfig
from mmdslam_ros.tracking.features import robust_depth
from mmdslam_ros.tracking.tracker import Tracker

SEVEN_SCENES = (Path(__file__).resolve().parents[2] / 'shared' / 'data'
                / '7scenes_redkitchen_0000_0299')


def _run(camera, frames, **overrides):
    """Track `frames` inline; return (ATE result, per-frame results, tracker)."""
    cfg = TrackerConfig().replace(local_mapping_thread=False, **overrides)
    tracker = Tracker(camera, cfg)
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')  # skips and stale frames are checked by counters
        results = [tracker.track(f) for f in frames]
    tracker.close()
    stamps, poses = tracker.trajectory()
    gt = np.array([f.gt_pose for f in frames])
    ate = ate_rmse(np.array([f.stamp for f in frames]), gt, stamps, poses)
    return ate, results, tracker


@pytest.fixture(scope='module')
def room():
    seq = SyntheticSequence(noisy(SyntheticConfig('atlanta_room', 320, 240, n_frames=60)))
    return seq.camera, [seq[i] for i in range(60)]


def test_keypoint_depth_is_refused_across_a_depth_edge():
    depth = np.full((60, 80), 2.0, np.float32)
    depth[:, 40:] = 1.0                       # a step edge at column 40
    depth[30, 10] = 0.0                       # a one-pixel hole on the far plane
    depth[10, 60] = 5.0                       # a flying pixel on the near plane
    uv = np.array([[10.0, 30.0],              # on the hole
                   [38.0, 20.0], [41.0, 20.0],  # 2 px and 1 px from the edge
                   [20.0, 20.0], [70.0, 40.0],  # well inside either plane
                   [61.0, 10.0]])             # next to the flying pixel
    z = robust_depth(depth, uv, radius=3, max_jump=0.04)
    assert z[1] == 0.0 and z[2] == 0.0        # window spans the edge: no depth (eq. 1 row)
    np.testing.assert_allclose(z[[0, 3, 4]], [2.0, 2.0, 1.0])   # hole filled by its window
    assert z[5] == 0.0                        # a flying pixel inside the window: refused
    # radius 0 reads the nearest pixel, as before, for comparison
    nearest = depth[[30, 20, 20, 20, 40, 10], [10, 38, 41, 20, 70, 61]]
    np.testing.assert_allclose(robust_depth(depth, uv, radius=0), nearest)


def test_misregistered_depth_is_tracked_within_bound(room):
    camera, frames = room
    # Depth seen 4 px to the right of the colour (8 px at 640 wide), as from an offset
    # depth camera: keypoints on silhouettes read the other surface's depth.
    shifted = []
    for f in frames:
        d = np.roll(f.depth, 4, axis=1)
        d[:, :4] = 0.0
        shifted.append(replace(f, depth=d))
    ate, results, tracker = _run(camera, shifted, use_loop_closing=False)
    assert tracker.stats['lost'] == 0
    # Measured 0.32 cm with the window median (0.29 cm on registered depth); reading the
    # nearest depth pixel (depth_edge_radius=0) gives 0.40 cm.
    assert ate.rmse < 0.0036


def test_stale_depth_frame_is_tracked_from_colour_and_makes_no_keyframe(room):
    camera, frames = room
    repeated = list(range(10, 60, 5))
    stale = list(frames)
    for k in repeated:
        stale[k] = replace(frames[k], depth=frames[k - 1].depth.copy())
    ate, results, tracker = _run(camera, stale, use_loop_closing=False)
    assert tracker.stats['stale_depth'] == len(repeated)
    assert not any(results[k].is_keyframe for k in repeated)
    assert all(results[k].state == 'ok' for k in repeated)
    # Measured 0.42 cm (0.29 cm without repeated depth); fitting the repeated depth as if
    # it were new gives 0.55 cm.
    assert ate.rmse < 0.0050


@pytest.mark.skipif(not SEVEN_SCENES.is_dir(),
                    reason=f'real 7-Scenes piece absent: {SEVEN_SCENES}')
def test_seven_scenes_kitchen_ate_with_lines():
    from mmdslam_ros.datasets.sources import open_source
    seq = open_source(str(SEVEN_SCENES))
    frames = [seq[i] for i in range(len(seq))]
    ate, _, tracker = _run(seq.camera, frames)
    assert tracker.stats['lost'] == 0 and ate.n_matched == len(frames)
    assert tracker.stats['stale_depth'] > 0     # the piece repeats some depth frames
    # Measured 2.03 cm (2.34 cm before robust keypoint depth; ground truth itself jumps
    # 3.3 cm at frame 122, which alone costs 0.8 cm).
    assert ate.rmse < 0.026

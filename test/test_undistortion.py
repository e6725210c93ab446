"""Lens distortion: images of a distorted camera undistorted into the pinhole image of K."""
import warnings
from dataclasses import replace

import cv2
import numpy as np
import pytest

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
from mmdslam_ros.evaluation.ate import ate_rmse
from mmdslam_ros.tracking.config import TrackerConfig
from mmdslam_ros.tracking.tracker import Tracker
from mmdslam_ros.undistortion import Undistorter, check_coefficients

# TUM freiburg1's published coefficients: several pixels at the corners of a 640 image.
TUM_FR1 = [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]


def distort(image, camera, coeffs, nearest=False):
    """The image a camera with `coeffs` would record of the pinhole `image`."""
    h, w = image.shape[:2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    K = camera.K
    und = cv2.undistortPoints(pts, K, np.asarray(coeffs, float), P=K).reshape(h, w, 2)
    mx, my = und[..., 0].astype(np.float32), und[..., 1].astype(np.float32)
    if nearest:
        mx, my = np.rint(mx), np.rint(my)
    return cv2.remap(image, mx, my, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)


@pytest.fixture(scope='module')
def room():
    seq = SyntheticSequence(noisy(SyntheticConfig('office_boxes', 320, 240, n_frames=80)))
    return seq.camera, [seq[i] for i in range(len(seq))]


def test_coefficients_are_checked_and_zero_means_none():
    assert check_coefficients([0, 0, 0, 0, 0]) is None
    np.testing.assert_allclose(check_coefficients(TUM_FR1), TUM_FR1)
    with pytest.raises(ValueError, match='3 coefficients'):
        check_coefficients([0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match='not all finite'):
        check_coefficients([0.1, np.inf, 0, 0])
    with pytest.raises(ValueError, match='not numbers'):
        check_coefficients(['a', 'b', 'c', 'd'])


def test_undistorting_a_distorted_frame_gives_back_the_pinhole_frame(room):
    camera, frames = room
    f = frames[5]
    und = Undistorter(camera, TUM_FR1)
    color = und.color(distort(f.color, camera, TUM_FR1))
    depth = und.depth(distort(f.depth, camera, TUM_FR1, nearest=True))
    raw_err = np.abs(distort(f.color, camera, TUM_FR1).astype(float) - f.color).mean()
    # Away from the border (which the distorted image never saw) the pinhole image is back,
    # up to two bilinear resamplings; the distorted one differs far more.
    inner = (slice(20, -20), slice(25, -25))
    err = np.abs(color[inner].astype(float) - f.color[inner]).mean()
    assert err < 3.0 and raw_err > 4 * err
    both = (depth[inner] > 0) & (f.depth[inner] > 0)
    assert both.mean() > 0.9
    # Nearest-pixel maps: depth lands within a pixel of where it belongs.
    assert np.median(np.abs(depth[inner][both] - f.depth[inner][both])) < 0.01
    with pytest.raises(ValueError, match='image is 160x120'):
        und.color(np.zeros((120, 160, 3), np.uint8))
    with pytest.raises(ValueError, match='all zero'):
        Undistorter(camera, [0, 0, 0, 0])


def _ate(camera, frames):
    tracker = Tracker(camera, TrackerConfig().replace(local_mapping_thread=False,
                                                      use_loop_closing=False))
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        for f in frames:
            tracker.track(f)
    tracker.close()
    stamps, poses = tracker.trajectory()
    return ate_rmse(np.array([f.stamp for f in frames]), np.array([f.gt_pose for f in frames]),
                    stamps, poses).rmse


def test_tracking_a_distorted_sensor_needs_its_images_undistorted(room):
    camera, frames = room
    raw = [replace(f, color=distort(f.color, camera, TUM_FR1),
                   depth=distort(f.depth, camera, TUM_FR1, nearest=True)) for f in frames]
    und = Undistorter(camera, TUM_FR1)
    fixed = [replace(f, color=und.color(f.color), depth=und.depth(f.depth)) for f in raw]
    base, off, on = _ate(camera, frames), _ate(camera, raw), _ate(camera, fixed)
    # Measured: 0.14 cm on the pinhole frames, 0.68 cm distorted, 0.16 cm undistorted.
    assert on < 1.5 * base + 0.0005
    assert off > 2.5 * on


def _bag_with_distortion(tmp_path, monkeypatch, model, d, frames):
    from mmdslam_ros.datasets import bag as bagmod
    real = bagmod._MessageFactory.camera_info

    def distorted_info(self, ns, cam):
        msg = real(self, ns, cam)
        msg.distortion_model, msg.d = model, np.asarray(d, dtype=np.float64)
        return msg
    monkeypatch.setattr(bagmod._MessageFactory, 'camera_info', distorted_info)

    class Seq:
        camera = frames[0].camera

        def __len__(self):
            return len(frames)

        def __getitem__(self, i):
            return frames[i]
    out = tmp_path / f'bag_{model}'
    bagmod.write_bag(Seq(), out, depth_encoding='32FC1', progress=False)
    monkeypatch.setattr(bagmod._MessageFactory, 'camera_info', real)
    return bagmod.BagSequence(out)


def test_a_bag_whose_camera_info_has_distortion_is_read_undistorted(room, tmp_path,
                                                                    monkeypatch):
    camera, frames = room
    few = frames[:3]
    with _bag_with_distortion(tmp_path, monkeypatch, 'plumb_bob', TUM_FR1, few) as seq:
        und = Undistorter(camera, TUM_FR1)
        np.testing.assert_array_equal(seq[1].color, und.color(few[1].color))
        np.testing.assert_array_equal(seq[1].depth, und.depth(few[1].depth))
    # A fisheye model is not one the package undistorts: named, and images kept as they are.
    with pytest.warns(UserWarning, match="model 'equidistant' is not supported"):
        seq = _bag_with_distortion(tmp_path, monkeypatch, 'equidistant', [0.1, 0, 0, 0], few)
    with seq:
        np.testing.assert_array_equal(seq[1].color, few[1].color)

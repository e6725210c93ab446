"""Lens distortion: undistort colour and depth images into the pinhole camera of their K.

The tracker and the mapper model an ideal pinhole camera (`Camera`). Many RGB-D sensors
deliver distorted images with calibrated coefficients: TUM freiburg1 and freiburg2
(Kinect v1) come with OpenCV plumb-bob coefficients whose radial terms move pixels near the
image corners by several pixels. The remedy is the usual one: remap each image once, on
input, into the undistorted image of the same K, so everything downstream stays pinhole.

Depth registered to a distorted colour image (TUM, `aligned_depth_to_color` topics) lies
on that image's pixel grid and is remapped with the same map, by nearest neighbour so that
no depth is blended across an edge; its values are z-depths along the optical axis, which
undistortion does not change.
"""
from __future__ import annotations

import cv2
import numpy as np

from mmdslam_ros.camera import Camera

# OpenCV's plumb-bob [k1, k2, p1, p2, k3] and rational [.., k4, k5, k6] coefficient counts.
_LENGTHS = (4, 5, 8)


def check_coefficients(coeffs) -> np.ndarray | None:
    """Return distortion coefficients as float64 [4|5|8], or None when all are zero.

    Raises:
        ValueError: not 4, 5 or 8 finite numbers (the message says what was given).
    """
    try:
        d = np.asarray(coeffs, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f'distortion coefficients {coeffs!r} are not numbers') from None
    if len(d) not in _LENGTHS:
        raise ValueError(f'distortion has {len(d)} coefficients, expected 4, 5 or 8 '
                         '(OpenCV [k1, k2, p1, p2(, k3(, k4, k5, k6))])')
    if not np.all(np.isfinite(d)):
        raise ValueError(f'distortion coefficients {d.tolist()} are not all finite')
    return None if not np.any(d) else d


class Undistorter:
    """Remap images of a distorted camera into the pinhole image of the same K."""

    def __init__(self, camera: Camera, coeffs):
        """Precompute the pixel maps of `camera` (its size) for `coeffs` ([4|5|8]).

        Raises:
            ValueError: coefficients as `check_coefficients` refuses them, or all zero.
        """
        d = check_coefficients(coeffs)
        if d is None:
            raise ValueError('distortion coefficients are all zero: nothing to undistort')
        self.camera = camera
        self.coeffs = d
        K = camera.K
        size = (camera.width, camera.height)
        self._map_x, self._map_y = cv2.initUndistortRectifyMap(K, d, None, K, size,
                                                               cv2.CV_32FC1)
        # Nearest-neighbour maps for depth: integer source pixels.
        self._near_x = np.rint(self._map_x).astype(np.float32)
        self._near_y = np.rint(self._map_y).astype(np.float32)

    def color(self, image: np.ndarray) -> np.ndarray:
        """Return the undistorted colour (or grey) image; pixels mapped from outside are 0."""
        self._check(image)
        return cv2.remap(image, self._map_x, self._map_y, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """Return the undistorted depth [H, W] (nearest pixel; 0 where none maps)."""
        self._check(depth)
        return cv2.remap(np.ascontiguousarray(depth, dtype=np.float32), self._near_x,
                         self._near_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0.0)

    def images(self, color: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return (colour, depth) of one frame undistorted (`color`, `depth`)."""
        return self.color(color), self.depth(depth)

    def _check(self, image: np.ndarray) -> None:
        h, w = image.shape[:2]
        if (w, h) != (self.camera.width, self.camera.height):
            raise ValueError(f'image is {w}x{h}, the distorted camera '
                             f'{self.camera.width}x{self.camera.height}')


# CameraInfo distortion models OpenCV's plumb-bob / rational model covers.
_ROS_MODELS = {'plumb_bob': (4, 5), 'rational_polynomial': (8,)}


def undistorter_for(camera: Camera, model: str, coeffs) -> Undistorter | None:
    """Return the Undistorter of a CameraInfo's distortion, or None when D is all zero.

    Raises:
        ValueError: a model other than plumb_bob / rational_polynomial (fisheye
            'equidistant' is not supported), or coefficients that do not fit it.
    """
    d = check_coefficients(coeffs) if len(coeffs) else None
    if d is None:
        return None
    if model not in _ROS_MODELS:
        raise ValueError(f'distortion model {model!r} is not supported (only '
                         f'{", ".join(_ROS_MODELS)})')
    if len(d) not in _ROS_MODELS[model]:
        raise ValueError(f'{model} takes {" or ".join(map(str, _ROS_MODELS[model]))} '
                         f'coefficients, camera_info has {len(d)}')
    return Undistorter(camera, d)

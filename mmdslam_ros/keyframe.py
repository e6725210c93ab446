"""The keyframe record: the only thing the tracker and the mapper share (DESIGN §1, §4).

Exactly what the keyframe topics carry: colour, depth, intrinsics, pose, and the 3D map
points and line segments the keyframe observes (for Gaussian initialisation and the
Atlanta-world / direction loss).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mmdslam_ros.camera import Camera


def _empty(shape):
    return field(default_factory=lambda: np.zeros(shape, dtype=np.float64))


@dataclass
class Keyframe:
    """A keyframe as handed from tracking to mapping."""

    id: int
    stamp: float                               # seconds
    color: np.ndarray                          # [H, W, 3] uint8 RGB
    depth: np.ndarray                          # [H, W] float32 metres, 0 = invalid
    camera: Camera
    T_wc: np.ndarray                           # [4, 4] float64 camera-to-world
    point_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # [N]
    points_w: np.ndarray = _empty((0, 3))      # [N, 3] world positions of seen map points
    point_colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    line_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # [M]
    lines_w: np.ndarray = _empty((0, 2, 3))    # [M, 2, 3] world endpoints of seen 3D lines

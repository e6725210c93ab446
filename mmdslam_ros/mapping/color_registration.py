"""The mapper's colour registration: keyframe depth in the colour camera's frame (§III-B).

The map takes geometry from depth and appearance from colour; on a sensor whose depth
and colour cameras differ (`mmdslam_ros.registration`) the depth is warped into the
colour camera before either is trained on. The colour model is estimated from the first
`register_keyframes` keyframes and then frozen; the views added while it was still being
estimated are registered again whenever it changes. Depth next to depth edges is left out
of the depth loss (mixed and flying pixels).
"""
from __future__ import annotations

import cv2
import numpy as np

from mmdslam_ros import registration
from mmdslam_ros.camera import Camera
from mmdslam_ros.keyframe import Keyframe


def mask_depth_edges(depth: np.ndarray, rel: float) -> np.ndarray:
    """Return depth with pixels next to a relative depth jump above `rel` set to 0.

    At a depth edge a real sensor returns mixed or flying pixels, and a colour/depth
    registration error is largest there, so the depth loss should not trust them.
    """
    if rel <= 0:
        return depth
    d = depth.astype(np.float32)
    valid = d > 0
    big = np.where(valid, d, 0.0)
    small = np.where(valid, d, np.inf)
    kernel = np.ones((3, 3), np.uint8)
    hi = cv2.dilate(big, kernel)
    lo = cv2.erode(small, kernel)
    edge = valid & (hi - lo > rel * d)
    return np.where(edge, 0.0, d).astype(np.float32)


class ColorRegistration:
    """The colour model of the keyframes' sensor, estimated from the first keyframes.

    Args:
        enabled: estimate and apply a colour model (`MapperConfig.register_color`).
        keyframes: freeze the estimate after this many keyframes (`register_keyframes`).
        depth_edge_rel: mask depth next to relative jumps above this (`depth_edge_rel`).
    """

    def __init__(self, enabled: bool, keyframes: int, depth_edge_rel: float):
        self.enabled = enabled
        self.keyframes = keyframes
        self.depth_edge_rel = depth_edge_rel
        self.model = registration.ColorModel()
        self._alignment: registration.EdgeAlignment | None = None   # made at the first kf
        self._raw: dict[int, tuple] = {}     # views to register again while estimating

    def color_camera(self, camera: Camera) -> Camera:
        """Return the colour camera the map is trained in for a sensor camera."""
        return self.model.color_camera(camera) if self.enabled else camera

    def to_color(self, color: np.ndarray, depth: np.ndarray, camera: Camera):
        """Return (colour camera, depth registered to it, depth edges masked)."""
        if self.enabled:
            depth = registration.register_depth(depth, self.model, camera)
            camera = self.model.color_camera(camera)
        return camera, mask_depth_edges(depth, self.depth_edge_rel)

    def update(self, kf: Keyframe, depth: np.ndarray, first: bool) -> list[tuple]:
        """Add a keyframe to the estimate (the first `keyframes` ones only).

        Args:
            first: no keyframe has been added yet (the estimate starts with this one).

        Returns:
            (view id, colour, registered depth, colour camera) of each earlier view to
            rebuild because the estimate changed; [] when it did not.
        """
        if not self.enabled:
            return []
        if self._alignment is None:
            if not first:
                return []                    # frozen
            self._alignment = registration.EdgeAlignment(kf.camera)
        if not self._alignment.add(kf.color, depth):
            return []
        model = self._alignment.model()
        again = []
        if model != self.model:
            self.model = model
            for vid, (color, raw, cam) in self._raw.items():
                cam_c, depth_c = self.to_color(color, raw, cam)
                again.append((vid, color, depth_c, cam_c))
        if self._alignment.pairs >= self.keyframes:
            self._alignment = None
            self._raw.clear()
        return again

    def remember(self, kf: Keyframe, depth: np.ndarray) -> None:
        """Keep a keyframe's sensor images while the estimate may still change."""
        if self._alignment is not None:
            self._raw[kf.id] = (kf.color, depth, kf.camera)

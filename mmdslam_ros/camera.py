"""Pinhole camera model shared by every reader, the tracker and the mapper."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics of an undistorted image (pixels)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the usual name for the intrinsic matrix
        """Return the 3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, factor: float) -> Camera:
        """Return the intrinsics of the image resized by `factor` (pixel-centre convention)."""
        return replace(
            self,
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
            width=int(round(self.width * factor)),
            height=int(round(self.height * factor)),
        )

    def resized(self, width: int, height: int) -> Camera:
        """Return the intrinsics for the image resized to `width` x `height`."""
        sx, sy = width / self.width, height / self.height
        return Camera(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                      (self.cy + 0.5) * sy - 0.5, int(width), int(height))

    def project(self, points_c: np.ndarray) -> np.ndarray:
        """Project camera-frame points [N, 3] to pixels [N, 2]."""
        z = points_c[:, 2]
        return np.stack([self.fx * points_c[:, 0] / z + self.cx,
                         self.fy * points_c[:, 1] / z + self.cy], axis=1)

    def backproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Lift pixels [N, 2] with depths [N] (metres) to camera-frame points [N, 3]."""
        x = (uv[:, 0] - self.cx) / self.fx * depth
        y = (uv[:, 1] - self.cy) / self.fy * depth
        return np.stack([x, y, depth], axis=1)

    def backproject_depth(self, depth: np.ndarray) -> np.ndarray:
        """Lift a whole depth image [H, W] to camera-frame points [H, W, 3]."""
        h, w = depth.shape
        u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        return np.stack([(u - self.cx) / self.fx * depth, (v - self.cy) / self.fy * depth,
                         depth], axis=-1)

    def to_dict(self) -> dict:
        """Return the intrinsics as a plain dict (for YAML / JSON)."""
        return {'fx': self.fx, 'fy': self.fy, 'cx': self.cx, 'cy': self.cy,
                'width': self.width, 'height': self.height}

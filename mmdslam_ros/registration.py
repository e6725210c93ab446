"""Colour <-> depth registration of RGB-D sensors whose two images are not registered.

The mapper takes geometry from depth and appearance from colour (§III-B). Kinect-v1 style
sensors (7-Scenes, for one) deliver depth in the infrared camera's frame and colour from a
second camera with a different focal length and a few centimetres of baseline, while
the dataset gives one set of intrinsics. Training colour and depth of such a pair at the
same pixels blurs the map at every depth edge and offsets it by 10-20 pixels.

Model: a colour pixel is an affine image of the depth pixel with one scale,
u_c = s (u_d - cx) + cx + t_x (and likewise v), i.e. the colour camera has focal length
s f and principal point shifted by t, with the same pose (the baseline's parallax is
left to the training). It is estimated from the first keyframes by aligning depth edges with
colour edges: the normalised correlation of the colour gradient magnitude with the warped
depth gradient magnitude over a grid of (s, t_x, t_y), summed over the keyframes.
A registered sensor comes out at the identity: a model is only accepted when it beats
the identity's correlation by `min_gain` (relative, 50 %: on 7-Scenes the true offset
scores over three times the identity) and the keyframes agree on it.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mmdslam_ros.camera import Camera


@dataclass(frozen=True)
class ColorModel:
    """Affine colour-from-depth pixel map u_c = s (u_d - cx) + cx + t (full-res pixels)."""

    scale: float = 1.0
    tx: float = 0.0
    ty: float = 0.0
    score: float = 0.0            # edge correlation of this model
    identity_score: float = 0.0   # edge correlation of the identity

    @property
    def is_identity(self) -> bool:
        """Return True for the identity map."""
        return self.scale == 1.0 and self.tx == 0.0 and self.ty == 0.0

    def color_camera(self, depth_camera: Camera) -> Camera:
        """Return the colour camera of a depth camera (any resolution of the same sensor)."""
        if self.is_identity:
            return depth_camera
        # t is in pixels of the resolution the model was estimated at; cameras are
        # resized copies, so t scales with fx of this one over that of the estimate.
        return Camera(depth_camera.fx * self.scale, depth_camera.fy * self.scale,
                      depth_camera.cx + self.tx * depth_camera.fx / self._fx,
                      depth_camera.cy + self.ty * depth_camera.fy / self._fy,
                      depth_camera.width, depth_camera.height)

    # fx, fy of the camera the model was estimated with (set by `estimate`).
    _fx: float = 1.0
    _fy: float = 1.0

    @property
    def reference_focal(self) -> tuple[float, float]:
        """Return (fx, fy) of the camera the model was estimated at: t is in its pixels."""
        return self._fx, self._fy

    @classmethod
    def at_focal(cls, scale: float, tx: float, ty: float, fx: float, fy: float) -> ColorModel:
        """Return the model (scale, tx, ty) estimated at a camera of focal lengths fx, fy."""
        return cls(scale, tx, ty, _fx=fx, _fy=fy)


def affine(model: ColorModel, camera: Camera, factor: float = 1.0) -> np.ndarray:
    """Return the 2x3 colour-from-depth pixel map at an image scaled by `factor`."""
    c = camera.scaled(factor) if factor != 1.0 else camera
    k = c.fx / model._fx
    s = model.scale
    return np.float32([[s, 0, c.cx - s * c.cx + model.tx * k],
                       [0, s, c.cy - s * c.cy + model.ty * c.fy / model._fy]])


def register_depth(depth: np.ndarray, model: ColorModel, camera: Camera) -> np.ndarray:
    """Warp a depth image [H, W] into the colour camera's pixel grid (0 where unknown)."""
    if model.is_identity:
        return depth
    h, w = depth.shape
    # Nearest keeps depth edges sharp; pixels the warp leaves uncovered stay 0 (invalid).
    return cv2.warpAffine(depth, affine(model, camera), (w, h), flags=cv2.INTER_NEAREST,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def _edges(color: np.ndarray, depth: np.ndarray, factor: float,
           jump: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Return (colour gradient magnitude, occlusion edges of depth) at `factor` scale.

    Depth edges are only discontinuities (a relative jump above `jump` within a pixel):
    there two different surfaces meet, so the colour image has an edge too, whereas
    the gentle depth gradients of creases and slanted walls often have none.
    """
    h, w = depth.shape
    size = (max(8, int(round(w * factor))), max(8, int(round(h * factor))))
    gray = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY).astype(np.float32)
    gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
    d = cv2.resize(depth.astype(np.float32), size, interpolation=cv2.INTER_NEAREST)
    valid = d > 0
    kernel = np.ones((3, 3), np.uint8)
    hi = cv2.dilate(np.where(valid, d, 0.0).astype(np.float32), kernel)
    lo = cv2.erode(np.where(valid, d, 1e6).astype(np.float32), kernel)
    # Near side of the jump only (the occluding contour), and never a hole's border.
    near = valid & (hi - lo > jump * hi) & (d <= lo * (1 + jump))
    near &= cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    ed = near.astype(np.float32)
    ec = np.hypot(cv2.Sobel(gray, cv2.CV_32F, 1, 0), cv2.Sobel(gray, cv2.CV_32F, 0, 1))
    nz = ec[ec > 0]
    if nz.size:
        np.minimum(ec, np.percentile(nz, 98), out=ec)
    return ec, ed


def _shift_scores(ec: np.ndarray, ed: np.ndarray, s: float, cx: float, cy: float,
                  m: int) -> np.ndarray:
    """Normalised correlation [2m+1, 2m+1] of colour edges with depth edges scaled by s
    about (cx, cy) and shifted by (dx, dy) = (col - m, row - m) pixels."""
    h, w = ed.shape
    M = np.float32([[s, 0, cx - s * cx], [0, s, cy - s * cy]])
    wd = cv2.warpAffine(ed, M, (w, h), flags=cv2.INTER_LINEAR)[m:h - m, m:w - m]
    if wd.size == 0 or not wd.any():
        return np.zeros((2 * m + 1, 2 * m + 1), np.float32)
    return cv2.matchTemplate(ec, np.ascontiguousarray(wd), cv2.TM_CCORR_NORMED)


def _peak_offset(a: float, b: float, c: float) -> float:
    """Sub-sample offset in [-0.5, 0.5] of the peak of a parabola through a, b (max), c."""
    den = a - 2 * b + c
    return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) if den < 0 else 0.0


class EdgeAlignment:
    """Colour/depth edge correlation over (scale, shift), summed over several RGB-D pairs.

    One pair's correlation peak can sit on a wrong shift (rows of cupboard doors repeat
    vertically, an occluding edge lines up with a painted one); summed over pairs from
    different views the true map, common to all of them, wins, and it is accepted only
    when at least `min_pairs` pairs were seen and two thirds of them peak at it alone.
    Correlations are computed at half resolution by template matching, for `scale_range`
    in `scale_step` steps and shifts up to `max_shift_px` (full-resolution pixels); the
    peak is refined to sub-pixel shifts by a parabola fit.
    """

    def __init__(self, camera: Camera, max_shift_px: float = 32.0,
                 scale_range: tuple[float, float] = (0.8, 1.1), scale_step: float = 0.01,
                 min_gain: float = 0.5, factor: float = 0.5, min_edges: float = 0.005,
                 min_pairs: int = 3):
        self.camera = camera
        self.factor = factor
        lo, hi = scale_range
        n = int(round((hi - lo) / scale_step)) + 1
        self.scales = np.round(lo + scale_step * np.arange(n), 6)
        self.m = max(1, int(np.ceil(max_shift_px * factor)))
        self.min_gain = float(min_gain)
        self.min_edges = float(min_edges)
        self.volume = np.zeros((n, 2 * self.m + 1, 2 * self.m + 1))
        self.peaks: list[tuple[int, int, int]] = []   # each pair's own best (k, row, col)
        self.min_pairs = int(min_pairs)
        self.pairs = 0

    def add(self, color: np.ndarray, depth: np.ndarray) -> bool:
        """Add one pair's correlations; False (nothing added) if it has too little depth."""
        if (depth > 0).mean() < 0.2:
            return False
        ec, ed = _edges(color, depth, self.factor)
        if min(ed.shape) <= 2 * self.m + 8 or ed.mean() < self.min_edges:
            return False
        f, c = self.factor, self.camera
        cx, cy = (c.cx + 0.5) * f - 0.5, (c.cy + 0.5) * f - 0.5
        vol = np.stack([_shift_scores(ec, ed, float(sc), cx, cy, self.m)
                        for sc in self.scales])
        self.volume += vol
        self.peaks.append(np.unravel_index(int(np.argmax(vol)), vol.shape))
        self.pairs += 1
        return True

    def model(self) -> ColorModel:
        """Return the best map so far (identity unless it beats the identity by min_gain)."""
        c, m = self.camera, self.m
        ident = ColorModel(_fx=c.fx, _fy=c.fy)
        if self.pairs == 0:
            return ident
        vol = self.volume / self.pairs
        # The identity's score: the best within a pixel and 1 % of scale of it, as the
        # grid does not hold sub-pixel offsets a registered sensor may still show.
        k1 = int(np.argmin(np.abs(self.scales - 1.0)))
        identity = float(vol[max(0, k1 - 1):k1 + 2, m - 1:m + 2, m - 1:m + 2].max())
        k, r, q = np.unravel_index(int(np.argmax(vol)), vol.shape)
        best = float(vol[k, r, q])
        # A peak on the border of the searched range is a trend, not a match; and a true
        # offset is every view's own best too, where a chance alignment of an edge with
        # texture or another edge is one view's only.
        border = k in (0, len(self.scales) - 1) or max(abs(r - m), abs(q - m)) >= m
        # Agreeing: within 2 % of scale and 2 pixels (half resolution); a scale change
        # of 1 % moves edges near the image border by ~1.5 pixels, so the two trade off.
        ks = max(1, int(round(0.02 / max(self.scales[1] - self.scales[0], 1e-9)))) \
            if len(self.scales) > 1 else 0
        agree = sum(abs(pk - k) <= ks and abs(pr - r) <= 2 and abs(pq - q) <= 2
                    for pk, pr, pq in self.peaks)
        if (best < identity * (1.0 + self.min_gain) or border or self.pairs < self.min_pairs
                or 3 * agree < 2 * self.pairs):
            return ColorModel(1.0, 0.0, 0.0, identity, identity, c.fx, c.fy)
        dq = _peak_offset(vol[k, r, q - 1], best, vol[k, r, q + 1])
        dr = _peak_offset(vol[k, r - 1, q], best, vol[k, r + 1, q])
        ds = (_peak_offset(vol[k - 1, r, q], best, vol[k + 1, r, q])
              if 0 < k < len(self.scales) - 1 else 0.0)
        step = self.scales[1] - self.scales[0] if len(self.scales) > 1 else 0.0
        return ColorModel(float(self.scales[k] + ds * step), float((q - m + dq) / self.factor),
                          float((r - m + dr) / self.factor), best, identity, c.fx, c.fy)


def estimate(color: np.ndarray, depth: np.ndarray, camera: Camera, **options) -> ColorModel:
    """Estimate the colour-from-depth map of one RGB-D pair (see `EdgeAlignment`)."""
    align = EdgeAlignment(camera, **{'min_pairs': 1, **options})
    align.add(color, depth)
    return align.model()

"""Line handling of the mapper: the tracker's 3D segments, the Atlanta frame, eq. 18's targets.

Every keyframe brings the tracker's 3D line segments (by line id: a segment seen again
replaces its older estimate). The Atlanta frame (one vertical, several horizontal
dominant directions, `atlanta`) is estimated from all segments so far, or from the
keyframe's depth normals when there are none. The direction loss (eq. 18) compares each
guided Gaussian's dominant axis with a reference direction (`losses.reference_directions`);
the references are recomputed when the map changes or every 25 iterations, as the
nearest-segment search over all Gaussians costs more than the loss itself.
"""
from __future__ import annotations

import numpy as np
import torch

from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.mapping import atlanta
from mmdslam_ros.mapping.config import MapperConfig
from mmdslam_ros.mapping.gaussians import LINE, STABLE, SURFACE, GaussianModel
from mmdslam_ros.mapping.losses import direction_loss, reference_directions

REFERENCE_EVERY = 25      # iterations a set of reference directions is reused


class LineGuide:
    """The 3D segments and Atlanta frame the map's lines and surfaces are guided by."""

    def __init__(self):
        self._segments: dict[int, np.ndarray] = {}   # line id -> [2, 3]
        self._anon_segments: list[np.ndarray] = []  # lines without ids
        self.atlanta_frame: atlanta.AtlantaFrame | None = None
        self._cache: tuple | None = None

    def invalidate(self) -> None:
        """Forget the reference directions (the map's rows or places changed)."""
        self._cache = None

    def add(self, kf: Keyframe, depth: np.ndarray) -> None:
        """Take a keyframe's 3D segments and estimate the Atlanta frame again."""
        lines = np.asarray(kf.lines_w, dtype=np.float64).reshape(-1, 2, 3)
        ids = np.asarray(kf.line_ids).reshape(-1)
        ok = np.all(np.isfinite(lines.reshape(-1, 6)), axis=1)
        if len(ids) == len(lines):
            for i, seg in zip(ids[ok], lines[ok]):
                self._segments[int(i)] = seg
        else:
            self._anon_segments.extend(lines[ok])
        segs = self.segments()
        frame = atlanta.estimate_from_lines(segs) if len(segs) else None
        if frame is None:
            frame = atlanta.estimate_from_normals(
                atlanta.depth_normals(depth, kf.camera, kf.T_wc, stride=8))
        if frame is not None:
            self.atlanta_frame = frame
        self._cache = None

    def segments(self) -> np.ndarray:
        """Return all known 3D line segments [M, 2, 3]."""
        segs = list(self._segments.values()) + self._anon_segments
        return np.array(segs).reshape(-1, 2, 3)

    def direction_loss(self, model: GaussianModel, visible: torch.Tensor, iteration: int,
                       cfg: MapperConfig) -> torch.Tensor:
        """L_dir of eq. 18 over line axes, plus surface normals guided to Atlanta directions.

        Args:
            visible: [N] bool, the Gaussians the loss may act on this iteration.
        """
        m, dev = model, model.device
        key = (m.version, iteration // REFERENCE_EVERY)
        if self._cache is None or self._cache[0] != key:
            segs = self.segments()
            seg_t = torch.as_tensor(segs, dtype=torch.float32, device=dev) \
                if len(segs) else None
            atl = (torch.as_tensor(self.atlanta_frame.directions(), dtype=torch.float32,
                                   device=dev) if self.atlanta_frame else None)
            guided = (m.states == STABLE) if cfg.dir_stable_only else torch.ones_like(
                m.types, dtype=torch.bool)
            lines = torch.nonzero(guided & (m.types == LINE))[:, 0]
            surfs = torch.nonzero(guided & (m.types == SURFACE) & cfg.dir_surfaces)[:, 0]
            with torch.no_grad():
                ax_l, ax_s = m.dominant_axes(lines), m.dominant_axes(surfs)
            t_l, ok_l = chunked_reference(m.means.detach()[lines], ax_l, seg_t, atl,
                                          cfg.dir_radius, cfg.atlanta_snap_deg,
                                          cfg.dir_segment_deg)
            t_s, ok_s = reference_directions(m.means.detach()[surfs], ax_s, None, atl,
                                             cfg.dir_radius, cfg.atlanta_snap_deg)
            idx = torch.cat([lines[ok_l], surfs[ok_s]])
            self._cache = (key, idx, torch.cat([t_l[ok_l], t_s[ok_s]]))
        _, idx, targets = self._cache
        seen = visible[idx]
        # Axes of the guided, visible rows only: the whole model's would cost several ms
        # per iteration at 20k Gaussians.
        return direction_loss(m.dominant_axes(idx[seen]), targets[seen])


def chunked_reference(points, axes, segments, atl, radius, snap_deg, segment_deg,
                      chunk: int = 4096):
    """reference_directions in chunks, so N x M distances never fill the memory."""
    if points.shape[0] <= chunk:
        return reference_directions(points, axes, segments, atl, radius, snap_deg, segment_deg)
    parts = [reference_directions(points[i:i + chunk], axes[i:i + chunk], segments, atl,
                                  radius, snap_deg, segment_deg)
             for i in range(0, points.shape[0], chunk)]
    return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])

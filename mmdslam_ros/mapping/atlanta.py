"""Atlanta World dominant directions: one vertical, several horizontals (§III-B1, eq. 18).

Estimated from 3D line directions (length-weighted) or, when lines are few, from depth
normals. The vertical is the direction that the most weight is either parallel or
orthogonal to (in an Atlanta world every structural line is one or the other, while a
horizontal heading only explains its own lines and the vertical ones), refined by an
eigen-decomposition. The horizontals are peaks of a length-weighted histogram of the
heading angle (modulo pi) of the lines orthogonal to it, refined by a circular mean.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmdslam_ros.camera import Camera


@dataclass
class AtlantaFrame:
    """Dominant directions of an Atlanta world (unit vectors, sign arbitrary)."""

    vertical: np.ndarray      # [3]
    horizontals: np.ndarray   # [K, 3] horizontal line directions (walls' in-plane axes)

    def directions(self) -> np.ndarray:
        """Return [D, 3]: vertical, horizontals and their in-plane normals (v x h).

        The normals of walls are v x h, so this one set guides both line directions and
        surface normals.
        """
        out = [self.vertical]
        for h in self.horizontals:
            for c in (h, np.cross(self.vertical, h)):
                c = c / np.linalg.norm(c)
                if all(abs(float(c @ o)) < np.cos(np.radians(5)) for o in out):
                    out.append(c)
        return np.array(out)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def estimate_vertical(dirs: np.ndarray, weights: np.ndarray, tol_deg: float = 10.0,
                      up_hint: np.ndarray | None = None, max_candidates: int = 400,
                      seed: int = 0) -> np.ndarray:
    """Return the unit vertical [3] of directions [M, 3] with weights [M].

    Args:
        up_hint: optional rough up direction [3]; breaks ties (a Manhattan world has three
            equally good candidates) and fixes the sign.
    """
    rng = np.random.default_rng(seed)
    cand = dirs if len(dirs) <= max_candidates else dirs[rng.choice(len(dirs), max_candidates,
                                                                     replace=False)]
    # Cross products of random pairs propose the vertical even when no line (or normal)
    # is vertical itself: two horizontals at different headings span the horizontal plane.
    i, j = rng.integers(0, len(dirs), (2, max_candidates))
    cross = np.cross(dirs[i], dirs[j])
    norm = np.linalg.norm(cross, axis=1)
    cand = np.concatenate([cand, cross[norm > 0.2] / norm[norm > 0.2, None]])
    cos = np.abs(cand @ dirs.T)
    par = cos > np.cos(np.radians(tol_deg))
    orth = cos < np.sin(np.radians(tol_deg))
    score = (par | orth) @ weights
    # Among near-ties (within 5 %), prefer the hint, else the strongest parallel cluster.
    tie = score >= 0.95 * score.max()
    if up_hint is not None:
        secondary = np.abs(cand @ _unit(np.asarray(up_hint, float)))
    else:
        secondary = par @ weights
    best = int(np.argmax(np.where(tie, secondary, -np.inf)))
    v = cand[best]
    for _ in range(3):
        c = np.abs(dirs @ v)
        p = c > np.cos(np.radians(tol_deg))
        o = c < np.sin(np.radians(tol_deg))
        M = ((weights[p, None] * dirs[p]).T @ dirs[p]) - ((weights[o, None] * dirs[o]).T @ dirs[o])
        v = np.linalg.eigh(M)[1][:, -1]
    if up_hint is not None and v @ np.asarray(up_hint, float) < 0:
        v = -v
    return _unit(v)


def plane_basis(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return two unit vectors [3] spanning the plane orthogonal to v."""
    helper = np.array([1.0, 0, 0]) if abs(v[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = _unit(np.cross(v, helper))
    return e1, np.cross(v, e1)


def estimate_horizontals(dirs: np.ndarray, weights: np.ndarray, vertical: np.ndarray,
                         tol_deg: float = 10.0, min_peak_frac: float = 0.15,
                         max_k: int = 6) -> np.ndarray:
    """Return horizontal dominant directions [K, 3] from heading-angle histogram peaks."""
    horiz = np.abs(dirs @ vertical) < np.sin(np.radians(tol_deg))
    if not horiz.any():
        return np.zeros((0, 3))
    e1, e2 = plane_basis(vertical)
    d, w = dirs[horiz], weights[horiz]
    theta = np.mod(np.arctan2(d @ e2, d @ e1), np.pi)
    nb = 180
    hist = np.bincount((theta / np.pi * nb).astype(int) % nb, weights=w, minlength=nb)
    kernel = np.array([1, 2, 3, 2, 1], float)
    smooth = sum(k * np.roll(hist, s) for k, s in zip(kernel, range(-2, 3)))
    peaks = []
    for i in np.argsort(-smooth):
        if smooth[i] < min_peak_frac * smooth.max() or len(peaks) >= max_k:
            break
        ang = (i + 0.5) * np.pi / nb
        if all(_heading_gap(ang, p) > np.radians(tol_deg) for p in peaks):
            peaks.append(ang)
    out = []
    for p in peaks:
        near = _heading_gap(theta, p) < np.radians(tol_deg)
        # Circular mean of doubled angles handles the modulo-pi wrap.
        c = np.sum(w[near] * np.cos(2 * theta[near]))
        s = np.sum(w[near] * np.sin(2 * theta[near]))
        ang = 0.5 * np.arctan2(s, c)
        out.append(np.cos(ang) * e1 + np.sin(ang) * e2)
    return np.array(out).reshape(-1, 3)


def _heading_gap(a, b):
    d = np.mod(np.asarray(a) - b, np.pi)
    return np.minimum(d, np.pi - d)


def estimate_from_lines(segments: np.ndarray, tol_deg: float = 10.0,
                        up_hint: np.ndarray | None = None, min_lines: int = 8
                        ) -> AtlantaFrame | None:
    """Estimate the Atlanta frame from 3D segments [M, 2, 3]; None if fewer than min_lines."""
    segments = np.asarray(segments, float).reshape(-1, 2, 3)
    vec = segments[:, 1] - segments[:, 0]
    length = np.linalg.norm(vec, axis=1)
    ok = np.isfinite(length) & (length > 1e-6)
    if ok.sum() < min_lines:
        return None
    dirs, w = _unit(vec[ok]), length[ok]
    v = estimate_vertical(dirs, w, tol_deg, up_hint)
    return AtlantaFrame(v, estimate_horizontals(dirs, w, v, tol_deg))


def estimate_from_normals(normals: np.ndarray, tol_deg: float = 10.0,
                          up_hint: np.ndarray | None = None, min_normals: int = 50
                          ) -> AtlantaFrame | None:
    """Estimate the Atlanta frame from surface normals [N, 3] (floors parallel, walls orthogonal).

    Wall normals n give the horizontal wall directions v x n.
    """
    normals = np.asarray(normals, float).reshape(-1, 3)
    normals = normals[np.all(np.isfinite(normals), axis=1)]
    if len(normals) < min_normals:
        return None
    normals = _unit(normals)
    w = np.ones(len(normals))
    v = estimate_vertical(normals, w, tol_deg, up_hint)
    walls = np.abs(normals @ v) < np.sin(np.radians(tol_deg))
    along = _unit(np.cross(v[None], normals[walls]))
    return AtlantaFrame(v, estimate_horizontals(along, w[walls], v, tol_deg))


def depth_normals(depth: np.ndarray, camera: Camera, T_wc: np.ndarray, stride: int = 4,
                  max_jump: float = 0.05) -> np.ndarray:
    """Return world-frame normals [N, 3] from a depth image [H, W] on a stride grid.

    Pixels whose neighbours are invalid or across a depth jump (relative > max_jump) are
    skipped.
    """
    P = camera.backproject_depth(np.asarray(depth, np.float32))[::stride, ::stride]
    z = P[..., 2]
    dx = P[:-1, 1:] - P[:-1, :-1]
    dy = P[1:, :-1] - P[:-1, :-1]
    n = np.cross(dx, dy)
    zc = z[:-1, :-1]
    ok = (zc > 0) & (z[:-1, 1:] > 0) & (z[1:, :-1] > 0)
    ok &= (np.abs(z[:-1, 1:] - zc) < max_jump * zc) & (np.abs(z[1:, :-1] - zc) < max_jump * zc)
    n = n[ok]
    n = _unit(n[np.linalg.norm(n, axis=1) > 0])
    return n @ np.asarray(T_wc, float)[:3, :3].T

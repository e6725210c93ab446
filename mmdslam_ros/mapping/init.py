"""Gaussian initialisation from keyframes (§III-B2: Weak Gaussians at the tracked 3D points).

New Weak Gaussians come from two sources: the tracker's 3D map points seen by the keyframe
and, where the current map does not yet cover the view (its rendered alpha is below a
threshold, the silhouette test of SplaTAM), the keyframe's depth on a pixel-stride grid.
Each starts isotropic with a scale equal to its pixel footprint at that depth (the spacing
of the grid, z * stride / f), coloured from the image.
"""
from __future__ import annotations

import numpy as np

from mmdslam_ros.camera import Camera


def depth_seeds(color: np.ndarray, depth: np.ndarray, camera: Camera, T_wc: np.ndarray,
                stride: int, alpha: np.ndarray | None = None, alpha_threshold: float = 0.5,
                rng: np.random.Generator | None = None) -> dict:
    """Back-project uncovered valid-depth pixels on a stride grid.

    Args:
        color: [H, W, 3] float RGB in [0, 1].
        depth: [H, W] metres, 0 = invalid.
        camera: intrinsics of these images.
        T_wc: [4, 4] camera-to-world.
        stride: grid spacing in pixels (a random offset per call avoids always the same grid).
        alpha: [H, W] rendered alpha of the current map, or None (empty map).
        alpha_threshold: seed where alpha is below this.
        rng: offset generator.

    Returns:
        dict of means [N, 3], scales [N], colors [N, 3] (float64 / float32 numpy).
    """
    h, w = depth.shape
    off = (0, 0) if rng is None else tuple(rng.integers(0, stride, 2))
    vs, us = np.mgrid[off[0]:h:stride, off[1]:w:stride]
    d = depth[vs, us]
    keep = np.isfinite(d) & (d > 0)
    if alpha is not None:
        keep &= alpha[vs, us] < alpha_threshold
    us, vs, d = us[keep], vs[keep], d[keep]
    uv = np.stack([us, vs], 1).astype(np.float64)
    pc = camera.backproject(uv, d.astype(np.float64))
    pw = pc @ T_wc[:3, :3].T + T_wc[:3, 3]
    f = 0.5 * (camera.fx + camera.fy)
    return {'means': pw, 'scales': d * stride / f, 'colors': color[vs, us].astype(np.float32)}


def point_seeds(points_w: np.ndarray, point_colors: np.ndarray, camera: Camera,
                T_wc: np.ndarray, stride: int, alpha: np.ndarray | None = None,
                alpha_threshold: float = 0.5) -> dict:
    """Seed Gaussians at tracked map points [N, 3] (colours [N, 3] uint8) seen by the keyframe.

    Points behind the camera or outside the image are kept with the median scale; points
    where the current map is already opaque are skipped.
    """
    points_w = np.asarray(points_w, np.float64).reshape(-1, 3)
    cols = np.asarray(point_colors).reshape(-1, 3)
    if cols.shape[0] != points_w.shape[0]:
        raise ValueError(f'keyframe has {points_w.shape[0]} points but {cols.shape[0]} '
                         'point colours')
    ok = np.all(np.isfinite(points_w), axis=1)
    points_w, cols = points_w[ok], cols[ok]
    T_cw = np.linalg.inv(T_wc)
    pc = points_w @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = pc[:, 2]
    f = 0.5 * (camera.fx + camera.fy)
    scales = np.where(z > 0, z, np.nan) * stride / f
    inside = z > 0
    if inside.any():
        uv = camera.project(np.where(inside[:, None], pc, 1.0))
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        inside &= (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
        if alpha is not None:
            covered = np.zeros_like(inside)
            covered[inside] = alpha[v[inside], u[inside]] >= alpha_threshold
            keep = ~covered
            points_w, cols, scales = points_w[keep], cols[keep], scales[keep]
    fill = np.nanmedian(scales) if np.isfinite(scales).any() else 0.01
    scales = np.where(np.isfinite(scales), scales, fill)
    return {'means': points_w, 'scales': scales,
            'colors': cols.astype(np.float32) / (255.0 if cols.dtype == np.uint8 else 1.0)}


def merge_seeds(*seeds: dict) -> dict:
    """Concatenate seed dicts."""
    return {k: np.concatenate([s[k] for s in seeds], 0) for k in ('means', 'scales', 'colors')}


def depth_normal_map(depth: np.ndarray, camera: Camera, step: int = 2,
                     planarity: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Return camera-frame unit normals [H, W, 3] of a depth image and where they are planar.

    Normals come from central differences of the back-projected points `step` pixels
    apart. A pixel counts as planar when all four neighbours are valid and the surface
    does not bend between them (second difference of the points below `planarity` times
    their spacing, about a 15 degree kink at 0.3), so depth edges and corners get no
    normal: a disc there would bridge two surfaces. Normals face the camera.

    Args:
        depth: [H, W] metres, 0 = invalid.
        camera: intrinsics of the image.
        step: pixel distance of the differences.
        planarity: bend tolerance relative to the neighbour spacing.

    Returns:
        (normals [H, W, 3] float64, planar [H, W] bool).
    """
    d = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
    P = camera.backproject_depth(d).astype(np.float64)
    h, w = d.shape
    normals = np.zeros((h, w, 3))
    planar = np.zeros((h, w), bool)
    k = int(step)
    if h <= 2 * k or w <= 2 * k:
        return normals, planar
    n, ok = _plane_normals(P[k:-k, k:-k], P[k:-k, :-2 * k], P[k:-k, 2 * k:], P[:-2 * k, k:-k],
                           P[2 * k:, k:-k], planarity)
    normals[k:-k, k:-k] = n
    planar[k:-k, k:-k] = ok
    return normals, planar


def depth_normals_at(depth: np.ndarray, camera: Camera, u: np.ndarray, v: np.ndarray,
                     step: int = 2, planarity: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Return `depth_normal_map`'s (normals [N, 3], planar [N]) at integer pixels (u, v) only.

    Seeding needs the normals of a few thousand seed pixels, not of the whole image: this
    back-projects just their four neighbours (a keyframe's seeding took ~35 ms for the
    whole 320x240 map on the 7-Scenes piece). Pixels off the image or within `step` of
    its border are not planar, as in the map.
    """
    u = np.asarray(u, np.int64).reshape(-1)
    v = np.asarray(v, np.int64).reshape(-1)
    h, w = depth.shape
    k = int(step)
    inside = (u >= k) & (u < w - k) & (v >= k) & (v < h - k)
    normals = np.zeros((len(u), 3))
    planar = np.zeros(len(u), bool)
    if not inside.any():
        return normals, planar
    ui, vi = u[inside], v[inside]

    def point(du: int, dv: int) -> np.ndarray:
        # As Camera.backproject_depth: float32 arithmetic, then float64.
        uu, vv = ui + du, vi + dv
        z = depth[vv, uu].astype(np.float32)
        z = np.where(np.isfinite(z), z, np.float32(0))
        x = (uu.astype(np.float32) - camera.cx) / camera.fx * z
        y = (vv.astype(np.float32) - camera.cy) / camera.fy * z
        return np.stack([x, y, z], axis=-1).astype(np.float64)

    normals[inside], planar[inside] = _plane_normals(point(0, 0), point(-k, 0), point(k, 0),
                                                     point(0, -k), point(0, k), planarity)
    return normals, planar


def _plane_normals(c, left, right, up, down, planarity: float):
    """Normals (zero where not planar) and planarity of points c [..., 3] from neighbours."""
    z = c[..., 2]
    ok = (z > 0) & (left[..., 2] > 0) & (right[..., 2] > 0) & (up[..., 2] > 0) & (down[..., 2] > 0)
    bend = np.maximum(np.linalg.norm(left + right - 2 * c, axis=-1),
                      np.linalg.norm(up + down - 2 * c, axis=-1))
    spacing = 0.25 * (np.linalg.norm(right - left, axis=-1) + np.linalg.norm(down - up, axis=-1))
    ok &= bend < planarity * spacing
    n = np.cross(right - left, down - up)
    norm = np.linalg.norm(n, axis=-1)
    ok &= norm > 0
    n = n / np.maximum(norm, 1e-12)[..., None]
    # Normals point towards the camera (the centre is at the origin of this frame).
    flip = (n * c).sum(-1) > 0
    n[flip] *= -1
    return np.where(ok[..., None], n, 0.0), ok


def seed_pixels(means_w: np.ndarray, camera: Camera, T_wc: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the rounded pixels (u [N], v [N], clipped to the image) of seeds means_w
    [N, 3] in their keyframe, and where they fall inside it in front of the camera."""
    means_w = np.asarray(means_w, np.float64).reshape(-1, 3)
    T_cw = np.linalg.inv(np.asarray(T_wc, np.float64))
    pc = means_w @ T_cw[:3, :3].T + T_cw[:3, 3]
    valid = pc[:, 2] > 1e-6
    uv = camera.project(np.where(valid[:, None], pc, 1.0))
    u = np.round(uv[:, 0]).astype(int)
    v = np.round(uv[:, 1]).astype(int)
    h, w = camera.height, camera.width
    valid &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return np.clip(u, 0, w - 1), np.clip(v, 0, h - 1), valid


def seed_normals(means_w: np.ndarray, normals_c: np.ndarray, planar: np.ndarray,
                 camera: Camera, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Look up world-frame depth normals [N, 3] of seeds means_w [N, 3] in their keyframe.

    Args:
        normals_c: [H, W, 3] camera-frame normals (`depth_normal_map`).
        planar: [H, W] bool where they are valid.

    Returns:
        (normals_w [N, 3], valid [N] bool); invalid where the seed projects off the image,
        behind the camera or on a non-planar pixel.
    """
    uc, vc, valid = seed_pixels(means_w, camera, T_wc)
    valid &= planar[vc, uc]
    n_w = normals_c[vc, uc] @ np.asarray(T_wc, np.float64)[:3, :3].T
    return np.where(valid[:, None], n_w, 0.0), valid


def seed_normals_from_depth(means_w: np.ndarray, depth: np.ndarray, camera: Camera,
                            T_wc: np.ndarray, step: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """`seed_normals` over `depth_normal_map(depth, camera, step)`, computed at the seeds'
    pixels only (`depth_normals_at`): the same (normals_w [N, 3], valid [N])."""
    uc, vc, valid = seed_pixels(means_w, camera, T_wc)
    normals_c, planar = depth_normals_at(depth, camera, uc, vc, step)
    valid &= planar
    n_w = normals_c @ np.asarray(T_wc, np.float64)[:3, :3].T
    return np.where(valid[:, None], n_w, 0.0), valid


def flat_disc_scales(scales: np.ndarray, valid: np.ndarray, flatness: float) -> np.ndarray:
    """Return [N, 3] scales: [s * flatness, s, s] (local x = normal) where valid, else s.

    Args:
        scales: [N] in-plane radii (the pixel footprint).
        valid: [N] bool, seeds with a depth normal.
        flatness: normal-to-in-plane scale ratio of a disc.
    """
    s = np.repeat(np.asarray(scales, np.float64).reshape(-1, 1), 3, axis=1)
    s[valid, 0] *= flatness
    return s


def line_seeds(segments_w: np.ndarray, color: np.ndarray, depth: np.ndarray, camera: Camera,
               T_wc: np.ndarray, stride: int, alpha: np.ndarray | None = None,
               alpha_threshold: float = 0.5, thin: float = 0.5,
               depth_tol: float = 0.05) -> dict:
    """Seed thin Weak line Gaussians along the visible parts of 3D segments [M, 2, 3].

    Each segment is sampled every `stride` pixels of its projection; a sample is kept if
    it is in front of the camera, inside the image, not occluded (the keyframe's depth
    there agrees with it within `depth_tol` relative) and not yet covered by the map
    (alpha below the threshold). A seed's long axis is the segment direction with a scale
    of half the sample spacing, so neighbours overlap into a continuous stroke; its two
    thin scales are `thin` times its pixel footprint. Colours come from the image.

    Returns:
        dict of means [N, 3], scales [N, 3] (local x = segment direction), dirs [N, 3],
        colors [N, 3] (numpy).
    """
    segs = np.asarray(segments_w, np.float64).reshape(-1, 2, 3)
    empty = {'means': np.zeros((0, 3)), 'scales': np.zeros((0, 3)), 'dirs': np.zeros((0, 3)),
             'colors': np.zeros((0, 3), np.float32)}
    segs = segs[np.all(np.isfinite(segs.reshape(-1, 6)), axis=1)]
    if len(segs) == 0:
        return empty
    T_cw = np.linalg.inv(np.asarray(T_wc, np.float64))
    a = segs[:, 0] @ T_cw[:3, :3].T + T_cw[:3, 3]
    b = segs[:, 1] @ T_cw[:3, :3].T + T_cw[:3, 3]
    h, w = depth.shape
    f = 0.5 * (camera.fx + camera.fy)
    # Samples per segment from its projected length (endpoints behind the camera: a bound
    # from the 3D length at the nearer valid depth).
    za, zb = np.maximum(a[:, 2], 0.05), np.maximum(b[:, 2], 0.05)
    approx_px = np.linalg.norm(b - a, axis=1) * f / np.minimum(za, zb)
    n_s = np.clip(np.ceil(approx_px / max(stride, 1)), 1, 2000).astype(int)
    seg_id = np.repeat(np.arange(len(segs)), n_s)
    t = (np.concatenate([np.arange(k) for k in n_s]) + 0.5) / np.repeat(n_s, n_s)
    pc = a[seg_id] + t[:, None] * (b - a)[seg_id]
    ok = pc[:, 2] > 1e-3
    uv = camera.project(np.where(ok[:, None], pc, 1.0))
    u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
    uc, vc = np.clip(u, 0, w - 1), np.clip(v, 0, h - 1)
    d = depth[vc, uc]
    ok &= (d > 0) & (np.abs(d - pc[:, 2]) < depth_tol * pc[:, 2])
    if alpha is not None:
        ok &= alpha[vc, uc] < alpha_threshold
    if not ok.any():
        return empty
    seg_id, pc, uc, vc = seg_id[ok], pc[ok], uc[ok], vc[ok]
    vec_w = segs[:, 1] - segs[:, 0]
    length = np.linalg.norm(vec_w, axis=1)
    dirs = vec_w[seg_id] / np.maximum(length[seg_id], 1e-12)[:, None]
    spacing = length[seg_id] / n_s[seg_id]
    foot = pc[:, 2] / f
    scales = np.stack([np.maximum(0.5 * spacing, foot), thin * foot, thin * foot], 1)
    means = pc @ np.asarray(T_wc, np.float64)[:3, :3].T + np.asarray(T_wc, np.float64)[:3, 3]
    return {'means': means, 'scales': scales, 'dirs': dirs,
            'colors': color[vc, uc].astype(np.float32)}

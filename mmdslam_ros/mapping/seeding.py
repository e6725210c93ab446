"""Seeding a keyframe's new Gaussians, within the map's size cap (§III-B2, "initialisation").

The paper seeds Weak Gaussians at the tracker's 3D points; we also seed from the
keyframe's depth on a pixel grid wherever the current map is not yet opaque (`init`), and
with MMGE, optionally, thin Weak line Gaussians along the keyframe's 3D lines. The map's
size is capped (`max_gaussians`): new seeds make room by pruning the least opaque
Gaussians, so a new keyframe's area still gets its seeds on long runs.
"""
from __future__ import annotations

import numpy as np
import torch

from mmdslam_ros.camera import Camera
from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.mapping import init
from mmdslam_ros.mapping.config import MapperConfig
from mmdslam_ros.mapping.evolution import align_axis_quats, classify
from mmdslam_ros.mapping.gaussians import LINE, GaussianModel


def make_room(model: GaussianModel, seed: dict, cap: int,
              rng: np.random.Generator) -> tuple[dict, int]:
    """Prune the least opaque Gaussians to make room for `seed` under `cap`.

    Only when the seeds alone exceed the cap is a random subset of them kept.

    Returns:
        (the seeds to add, the number of Gaussians pruned).
    """
    n = seed['means'].shape[0]
    excess = len(model) + n - cap
    pruned = 0
    if excess > 0 and len(model) > 0:
        pruned = min(excess, len(model))
        with torch.no_grad():
            order = torch.argsort(model.opacities())
        mask = torch.zeros(len(model), dtype=torch.bool, device=model.device)
        mask[order[:pruned]] = True
        model.remove(mask)
    room = max(cap - len(model), 0)
    if n <= room:
        return seed, pruned
    pick = rng.choice(n, room, replace=False)
    return {k: v[pick] for k, v in seed.items()}, pruned


def seed_rows(seed: dict, depth: np.ndarray, cam: Camera, T_wc: np.ndarray, anchor: int,
              cfg: MapperConfig, device: torch.device) -> dict:
    """Build Weak Gaussian rows from seeds; with MMGE, planar ones start as flat discs.

    Plain 3DGS seeds isotropic spheres. With MMGE on (and `init_discs`), seeds on
    planar depth get the depth normal as their thin axis, so surfaces start as
    surfaces; they are still Weak, typed by `classify` of their initial scales like
    any other Weak Gaussian, and must keep that type through the TSS classifications
    to be promoted (§III-B2).
    """
    scales = np.asarray(seed['scales'], np.float64)
    quats = types = None
    if cfg.use_multimeta and cfg.init_discs:
        normals, ok = init.seed_normals_from_depth(seed['means'], depth, cam, T_wc,
                                                   max(1, cfg.init_stride // 2))
        scales = init.flat_disc_scales(scales, ok, cfg.init_flatness)
        n_t = torch.as_tensor(normals, dtype=torch.float32, device=device)
        n_t[~torch.as_tensor(ok, device=device)] = torch.tensor([1.0, 0, 0], device=device)
        quats = align_axis_quats(n_t)
        types = classify(torch.as_tensor(scales, dtype=torch.float32, device=device),
                         cfg.line_ratio, cfg.surface_ratio)
    return GaussianModel.new_rows(
        torch.as_tensor(seed['means'], dtype=torch.float32, device=device),
        torch.as_tensor(scales, dtype=torch.float32, device=device),
        torch.as_tensor(seed['colors'], dtype=torch.float32, device=device),
        opacity=0.5, quats=quats, sh_degree=cfg.sh_degree, types=types, anchor=anchor)


def line_rows(seed: dict, cfg: MapperConfig, device: torch.device, anchor: int) -> dict:
    """Build thin Weak line Gaussians from `init.line_seeds` (MMGE's line seeding)."""
    t = {k: torch.as_tensor(v, dtype=torch.float32, device=device) for k, v in seed.items()}
    types = torch.full((t['means'].shape[0],), LINE, dtype=torch.int64, device=device)
    return GaussianModel.new_rows(t['means'], t['scales'], t['colors'], opacity=0.5,
                                  quats=align_axis_quats(t['dirs']), sh_degree=cfg.sh_degree,
                                  types=types, anchor=anchor)


def seed_keyframe(model: GaussianModel, kf: Keyframe, color: np.ndarray, depth: np.ndarray,
                  cam: Camera, alpha: np.ndarray | None, cfg: MapperConfig,
                  rng: np.random.Generator) -> int:
    """Append a keyframe's seeds to `model`: depth and tracked points, then its lines.

    Args:
        color, depth, cam: the keyframe in the colour camera at `init_scale`
            (colour float in [0, 1]).
        alpha: [h, w] the current map's alpha there, or None for an empty map.

    Returns:
        The number of Gaussians pruned to make room.
    """
    T = np.asarray(kf.T_wc, dtype=np.float64)
    seeds = [init.depth_seeds(color, depth, cam, T, cfg.init_stride, alpha, cfg.init_alpha,
                              rng)]
    if len(kf.points_w):
        seeds.append(init.point_seeds(kf.points_w, kf.point_colors, cam, T, cfg.init_stride,
                                      alpha, cfg.init_alpha))
    seed, pruned = make_room(model, init.merge_seeds(*seeds), cfg.max_gaussians, rng)
    if seed['means'].shape[0]:
        model.append(seed_rows(seed, depth, cam, T, kf.id, cfg, model.device))
    if cfg.use_multimeta and cfg.init_lines and len(kf.lines_w):
        lines, more = make_room(model, init.line_seeds(kf.lines_w, color, depth, cam, T,
                                                       cfg.init_stride, alpha, cfg.init_alpha,
                                                       cfg.init_line_thin),
                                cfg.max_gaussians, rng)
        pruned += more
        if lines['means'].shape[0]:
            model.append(line_rows(lines, cfg, model.device, kf.id))
    return pruned

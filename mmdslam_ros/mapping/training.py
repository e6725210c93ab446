"""One training step of the map: render a view, the loss of eq. 19, Adam, evolution (§III-B3).

Each step renders one keyframe of the training window at a level of its image pyramid
(`schedule.pyramid_level`: coarse first, the finest level only for a share of the
iterations), applies the exposure of that keyframe, computes eq. 19 (L1 colour, with D-SSIM at
`lambda_ssim`, and L1 depth,
shape loss of eqs. 16-17 and direction loss of eq. 18 with their weights) and lets the
evolution strategy (Multi-Meta or plain 3DGS) edit the Gaussians around `backward()`.
The window is the most recent keyframes plus a few random older ones.
"""
from __future__ import annotations

import numpy as np
import torch

from mmdslam_ros.camera import Camera
from mmdslam_ros.mapping import schedule
from mmdslam_ros.mapping.config import MapperConfig
from mmdslam_ros.mapping.exposure import apply_exposure
from mmdslam_ros.mapping.gaussians import GaussianModel
from mmdslam_ros.mapping.lines import LineGuide
from mmdslam_ros.mapping.losses import l1_depth, photometric, shape_loss, total_loss
from mmdslam_ros.mapping.rasterizer import RenderOutput
from mmdslam_ros.mapping.rasterizer import render as rasterize
from mmdslam_ros.mapping.views import TrainView


def render_model(model: GaussianModel, camera: Camera, T_wc: np.ndarray,
                 cfg: MapperConfig) -> RenderOutput:
    """Render the model at a camera and pose with the configured backend and background."""
    bg = torch.full((3,), float(cfg.background), device=model.device)
    return rasterize(model.means, model.params['quats'], model.render_scales(),
                     model.opacities(), model.render_colors(), camera, T_wc,
                     sh_degree=None if model.sh_degree == 0 else model.sh_degree,
                     background=bg, backend=cfg.backend, low_pass=cfg.dilation_2d)


def window(ids: list[int], cfg: MapperConfig, rng: np.random.Generator,
           all_keyframes: bool = False) -> list[int]:
    """Return the keyframe ids a step may train on: recent ones plus random older ones."""
    if all_keyframes:
        return ids
    recent = ids[-cfg.window_size:]
    old = ids[:-cfg.window_size]
    if old and cfg.n_random_old > 0:
        k = min(len(old), cfg.n_random_old)
        recent = recent + [old[i] for i in rng.choice(len(old), k, replace=False)]
    return recent


def train_step(model: GaussianModel, strategy, strategy_state: dict, view: TrainView,
               iteration: int, cfg: MapperConfig, rng: np.random.Generator,
               guide: LineGuide) -> tuple[int, dict]:
    """Train the model once on `view` (step number `iteration`).

    Returns:
        (the pyramid level trained, {'loss', 'l_rgb', 'l_depth', 'l_shape', 'l_dir'}).
    """
    m = model
    level = schedule.pyramid_level(view.trained, len(view.pyramid), cfg.pyramid_warmup,
                                   cfg.pyramid_fine_share, rng)
    view.trained += 1
    camera, color, depth = view.pyramid[level]
    color = color.to(torch.float32) / 255.0
    depth = depth.to(torch.float32)
    out = render_model(m, camera, view.T_wc, cfg)
    strategy.step_pre_backward(m, out, strategy_state, iteration)
    pred = out.color
    if view.exposure is not None:
        pred = apply_exposure(pred, view.exposure)
    l_rgb = photometric(pred, color, cfg.lambda_ssim)
    l_depth = l1_depth(out.depth, depth)
    zero = out.color.sum() * 0
    l_shape, l_dir = zero, zero
    if cfg.use_structural_losses and cfg.use_multimeta:
        # Only the Gaussians this view sees, as for the photometric terms: one that is
        # out of view would get the structural gradient alone, and Adam, which
        # normalises each parameter's step, would reshape and turn it at the full
        # learning rate with nothing holding it to the images.
        vis = (out.radii.reshape(-1) > 0 if cfg.structural_visible_only
               else torch.ones(len(m), dtype=torch.bool, device=m.device))
        # A term whose weight is 0 is neither computed nor back-propagated.
        if cfg.lambda_shape:
            l_shape = shape_loss(m.effective_scales(vis), m.types[vis])
        if cfg.lambda_dir:
            l_dir = guide.direction_loss(m, vis, iteration, cfg)
    loss = total_loss(l_rgb, l_depth, l_shape, l_dir, cfg.lambda_depth, cfg.lambda_shape,
                      cfg.lambda_dir)
    loss.backward()
    m.optimizer.step()
    m.optimizer.zero_grad(set_to_none=True)
    if view.exposure_opt is not None:
        view.exposure_opt.step()
        view.exposure_opt.zero_grad(set_to_none=True)
    strategy.step_post_backward(m, out, strategy_state, iteration)
    return level, {k: float(v.detach()) for k, v in (
        ('loss', loss), ('l_rgb', l_rgb), ('l_depth', l_depth), ('l_shape', l_shape),
        ('l_dir', l_dir))}

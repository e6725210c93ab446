"""Where the map is made of line and surface Gaussians, and how well it renders there (§1, #23).

The ablation of Table III asks whether Multi-Meta Gaussians (§III-B1, eqs. 10-12) render
structured parts of a scene better. Two measurements for `mmdslam bench mapping`:

- `type_weights`: the map rendered with each Gaussian's colour replaced by the one-hot of
  its type (line, surface, point) and a black background. The rasteriser's colour is
  sum_i w_i c_i with w_i the blending weight of eq. 14, so channel t of the result is the
  share of the pixel's final colour that Gaussians of type t contribute (the three sum to
  the pixel's alpha; the background takes 1 - alpha). This is exact, needs no extra pass
  through the rasteriser's internals and works with every backend.
- `structure_mask`: the pixels whose colour comes more than half from line and surface
  Gaussians (w_line + w_surface > 0.5): "covered mostly by line and surface Gaussians".
  The type is the latest classification (`GaussianModel.types`), Weak or Stable.
- `pooled_psnr`: PSNR of the pooled squared error over the selected pixels of all
  held-out views (inside / outside a mask). Pooled, not a mean of per-view PSNRs: a mask
  covers few pixels in some views, and a per-view PSNR over a handful of pixels would
  weigh as much as a whole view.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from mmdslam_ros.camera import Camera
from mmdslam_ros.mapping.gaussians import LINE, POINT, SURFACE
from mmdslam_ros.mapping.raster_torch import LOW_PASS
from mmdslam_ros.mapping.rasterizer import render as rasterize

# Channel order of `type_weights`.
TYPE_CHANNELS = (LINE, SURFACE, POINT)


@torch.no_grad()
def type_weights(model, camera: Camera, T_wc: np.ndarray, backend: str = 'auto',
                 low_pass: float = LOW_PASS) -> np.ndarray:
    """Return [H, W, 3] float32: the share of each pixel's colour from line, surface and
    point Gaussians (in that order), rendering the type one-hot as colour."""
    if len(model) == 0:
        return np.zeros((camera.height, camera.width, 3), np.float32)
    onehot = torch.stack([(model.types == t) for t in TYPE_CHANNELS], 1).to(model.means.dtype)
    out = rasterize(model.means.detach(), model.params['quats'].detach(),
                    model.render_scales().detach(), model.opacities().detach(), onehot,
                    camera, np.asarray(T_wc, dtype=np.float64), sh_degree=None,
                    background=torch.zeros(3, device=model.device), backend=backend,
                    low_pass=low_pass)
    return out.color.cpu().numpy().astype(np.float32)


def structure_mask(weights: np.ndarray, min_share: float = 0.5) -> np.ndarray:
    """Return [H, W] bool: pixels whose colour comes more than `min_share` from line and
    surface Gaussians (`type_weights` channels 0 and 1)."""
    return weights[..., 0] + weights[..., 1] > min_share


def squared_error(render: np.ndarray, image: np.ndarray) -> np.ndarray:
    """Return [H, W] float64: the per-pixel squared colour error summed over channels,
    in (0..1)^2 units."""
    d = (render.astype(np.float64) - image.astype(np.float64)) / 255.0
    return (d * d).sum(-1)


def pooled_psnr(errors: list[np.ndarray], masks: list[np.ndarray],
                channels: int = 3) -> float | None:
    """Return the PSNR (dB, peak 1) of the squared errors [H, W] pooled over the True
    pixels of `masks`, or None when no pixel is selected."""
    total = sum(float(e[m].sum()) for e, m in zip(errors, masks))
    n = sum(int(m.sum()) for m in masks) * channels
    if n == 0:
        return None
    mse = total / n
    return math.inf if mse == 0 else -10.0 * math.log10(mse)


def view_coverage(mapper, views: list, colors: list | None = None) -> list[dict]:
    """Per held-out view at its tracked pose: the squared error [H, W] of the colour
    (through the map's exposure at the view's stamp), the valid-depth pixels (as
    `render_eval.score_views` scores) and the structure mask of this map.

    Args:
        colors: the views' renders at the tracked pose where the caller has them
            (`score_views`' `track_colors`); rendered here otherwise.
    """
    out = []
    for j, v in enumerate(views):
        color = (colors[j] if colors is not None else
                 mapper.render_exposures(v.camera, v.T_tracked, [v.stamp])[0][0])
        weights = type_weights(mapper.model, mapper.color_camera(v.camera), v.T_tracked,
                               mapper.config.backend, mapper.config.dilation_2d)
        valid = v.depth > 0
        out.append({'error': squared_error(color, v.color),
                    'valid': valid if valid.any() else np.ones_like(valid),
                    'structure': structure_mask(weights)})
    return out


def in_out_psnr(coverage: list[dict], masks: list[np.ndarray] | None = None) -> dict:
    """Return psnr_in / psnr_out / psnr_all (pooled over the views' valid pixels) and
    structure_share (the share of valid pixels inside), inside `masks` (one [H, W] bool
    per view; default each view's own structure mask)."""
    masks = [c['structure'] for c in coverage] if masks is None else masks
    errs = [c['error'] for c in coverage]
    valid = [c['valid'] for c in coverage]
    inside = [v & m for v, m in zip(valid, masks)]
    outside = [v & ~m for v, m in zip(valid, masks)]
    n_valid = sum(int(v.sum()) for v in valid)
    return {'psnr_in': pooled_psnr(errs, inside), 'psnr_out': pooled_psnr(errs, outside),
            'psnr_all': pooled_psnr(errs, valid),
            'structure_share': (sum(int(m.sum()) for m in inside) / n_valid) if n_valid
            else 0.0}

"""Per-keyframe affine exposure: gain and bias per channel, learnt beside the map (real sensors).

Auto-exposure changes a camera's image between keyframes; without a term for it the map's
colours would absorb the changes. Each keyframe but the first (which fixes the map's
colour scale) has an exposure [2, 3]: log-gain and bias per channel, applied to the
render as exp(log-gain) c + bias and trained with its own Adam. A frame between keyframes
gets the exposure interpolated in time from theirs.
"""
from __future__ import annotations

import numpy as np
import torch


def apply_exposure(color: torch.Tensor, exposure: torch.Tensor) -> torch.Tensor:
    """Return colour [H, W, 3] through an affine exposure [2, 3]: exp(log-gain) c + bias."""
    return color * torch.exp(exposure[0]) + exposure[1]


def new_exposure(lr: float, device: torch.device) -> tuple[torch.Tensor, torch.optim.Adam]:
    """Return an identity exposure [2, 3] (a leaf) and its optimiser."""
    exposure = torch.zeros(2, 3, device=device, requires_grad=True)
    return exposure, torch.optim.Adam([exposure], lr=lr)


def exposure_table(views) -> tuple[np.ndarray, np.ndarray]:
    """Return (stamps [K], exposures [K, 2, 3]) of training views in time order.

    A view without an exposure term (the first keyframe) has the identity (zeros).
    """
    rows = sorted((v.stamp, np.zeros((2, 3)) if v.exposure is None
                   else v.exposure.detach().cpu().numpy().astype(np.float64))
                  for v in views)
    return np.array([r[0] for r in rows]), np.stack([r[1] for r in rows])


def interpolate(stamps: np.ndarray, values: np.ndarray, stamp: float | None) -> np.ndarray | None:
    """Return the exposure [2, 3] at `stamp` from a table, or None without one.

    A frame between two keyframes was taken with an exposure between theirs (auto-
    exposure drifts smoothly between keyframes a fraction of a second apart), so the
    keyframes' log-gains and biases are interpolated linearly in time and held constant
    before the first and after the last keyframe.
    """
    if len(stamps) == 0 or stamp is None or not np.isfinite(stamp):
        return None
    flat = values.reshape(len(stamps), 6)
    return np.array([np.interp(float(stamp), stamps, flat[:, j])
                     for j in range(6)]).reshape(2, 3)

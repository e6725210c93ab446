"""A 3D low-pass filter on the Gaussians' scales at the training pixel footprint.

The filter is the 3D smoothing filter of Mip-Splatting (Yu et al., CVPR 2024, §4.1).
Nothing in 3DGS keeps a Gaussian thicker than the pixels it was trained on, and the
shape loss (eqs. 16-17) has no finite minimum: it drives line and surface Gaussians'
minor scales far below a training pixel. The rasteriser's 0.3 px dilation hides that at
the training resolution. A render at a finer one shows them as thin as they are
(BENCHMARKS.md, mapping: the Replica piece, trained at 1/8 and scored at full size).

The filter adds `variance * (z / f)^2` to the square of each of a Gaussian's three
scales. Here z / f is the world size of one finest-level training pixel, at the keyframe
that sees the Gaussian closest: s' = sqrt(s^2 + variance (z / f)^2). Renders at the
training resolution barely change, and finer ones keep what the training saw.

There is no opacity compensation, as with the rasteriser's own 2D dilation: the 3D
compensation of Mip-Splatting would fade a flat surface disc seen face on.
Gaussians that no keyframe sees get the largest footprint, as in Mip-Splatting.
"""
from __future__ import annotations

import numpy as np
import torch

# Share of the image, on each side, beyond its edges where a keyframe still counts as
# seeing a Gaussian (a footprint reaches into the image from just outside it).
MARGIN = 0.15


@torch.no_grad()
def pixel_footprints(means: torch.Tensor, views, near: float = 0.01) -> torch.Tensor:
    """World size [N] of one training pixel at each Gaussian, from the closest view.

    `views` are TrainViews (their finest-level `camera` and `T_wc`). A Gaussian that no
    view sees (in front, inside the image widened by MARGIN) gets the largest footprint
    of those seen; 0 when none is seen.
    """
    n = means.shape[0]
    fp = torch.full((n,), float('inf'), dtype=means.dtype, device=means.device)
    for view in views:
        cam = view.camera
        T_cw = np.linalg.inv(np.asarray(view.T_wc, dtype=np.float64))
        R = torch.as_tensor(T_cw[:3, :3], dtype=means.dtype, device=means.device)
        t = torch.as_tensor(T_cw[:3, 3], dtype=means.dtype, device=means.device)
        p = means @ R.T + t
        z = p[:, 2]
        zs = z.clamp_min(near)
        u = cam.fx * p[:, 0] / zs + cam.cx
        v = cam.fy * p[:, 1] / zs + cam.cy
        mw, mh = MARGIN * cam.width, MARGIN * cam.height
        seen = ((z > near) & (u > -mw) & (u < cam.width - 1 + mw)
                & (v > -mh) & (v < cam.height - 1 + mh))
        size = z / min(cam.fx, cam.fy)
        fp = torch.where(seen, torch.minimum(fp, size), fp)
    finite = torch.isfinite(fp)
    fill = fp[finite].max() if bool(finite.any()) else fp.new_zeros(())
    return torch.where(finite, fp, fill)


def refresh(model, views, variance: float) -> None:
    """Set `model.filter_var` (world variance per Gaussian) from the training views.

    Does nothing without views (a map loaded from a PLY keeps its own filter).
    """
    views = list(views)
    if not views or len(model) == 0:
        return
    fp = pixel_footprints(model.means.detach(), views)
    model.filter_var = (float(variance) * fp * fp).to(model.filter_var)

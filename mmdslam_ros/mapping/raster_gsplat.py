"""Optional CUDA backend: `gsplat.rasterization` behind our `render` signature (DESIGN §7).

gsplat is never required; it is imported lazily and only used for CUDA tensors. Its
conventions are mapped to ours here: viewmats = T_wc^-1, pixel centres at +0.5 in gsplat
(so cx, cy are shifted by 0.5 in the Ks we hand it and back in means2d), render_mode
'RGB+D' (accumulated, un-normalised depth, as eq. 15), eps2d = our dilation, classic
rasterisation.
"""
from __future__ import annotations

import functools

import torch
from torch import Tensor

from mmdslam_ros.camera import Camera


@functools.lru_cache(maxsize=1)
def _gsplat():
    try:
        import gsplat  # noqa: PLC0415 - optional dependency, imported on first use
    except Exception:  # ImportError, or a CUDA build failure inside gsplat's import
        return None
    return gsplat


def is_available() -> bool:
    """Return True when CUDA and the gsplat package are both present."""
    return torch.cuda.is_available() and _gsplat() is not None


def render_gsplat(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor,
                  colors: Tensor, camera: Camera, T_wc: Tensor, sh_degree: int | None,
                  background: Tensor, near: float, far: float, low_pass: float) -> dict:
    """Render with gsplat; return the fields of `RenderOutput` as a dict."""
    gsplat = _gsplat()
    dtype, device = means.dtype, means.device
    viewmat = torch.linalg.inv(T_wc).unsqueeze(0)
    K = torch.tensor([[camera.fx, 0.0, camera.cx + 0.5],
                      [0.0, camera.fy, camera.cy + 0.5],
                      [0.0, 0.0, 1.0]], dtype=dtype, device=device).unsqueeze(0)
    renders, alphas, meta = gsplat.rasterization(
        means, quats, scales, opacities, colors, viewmat, K, camera.width, camera.height,
        near_plane=near, far_plane=far, eps2d=low_pass, sh_degree=sh_degree, packed=False,
        tile_size=16, backgrounds=background.reshape(1, 3), render_mode='RGB+D',
        rasterize_mode='classic')
    means2d_cam = meta['means2d']  # [1, N, 2], the tensor gsplat's backward writes into
    means2d = (means2d_cam[0] - 0.5).detach().requires_grad_(means2d_cam.requires_grad)
    if means2d_cam.requires_grad:
        means2d_cam.retain_grad()

        # Copy the view-space gradient gsplat computes onto the [N, 2] tensor we return.
        def _store(grad):
            means2d.grad = grad[0].detach().clone()
            return grad

        means2d_cam.register_hook(_store)
    radii = meta['radii'][0]
    if radii.ndim == 2:  # gsplat >= 1.5 returns per-axis radii [N, 2]
        radii = radii.max(dim=-1).values
    radii = radii.to(torch.int32)
    return {'color': renders[0, ..., :3], 'depth': renders[0, ..., 3],
            'alpha': alphas[0, ..., 0], 'radii': radii, 'means2d': means2d,
            'visible': radii > 0}

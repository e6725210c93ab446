"""One stateless `render` over the Gaussian rasteriser backends (paper eqs. 14-15, DESIGN §7).

The mapper calls `render` and never knows which backend ran it:

- 'torch': pure PyTorch (`raster_torch`), CPU or CUDA, the reference.
- 'cpp': projection, tile lists and blending (forward and backward) in C++ kernels
  compiled at first use (`raster_cpp`), SH in torch; CPU tensors only, ~20-50x the
  torch reference.
- 'gsplat': `gsplat.rasterization` on CUDA when gsplat is installed (`raster_gsplat`).
- 'auto': gsplat for CUDA tensors if importable, else cpp for CPU tensors if it builds,
  else torch (on CUDA with one warning: the reference is correct but slow).

Pixel convention: the centre of pixel (u, v) is at integer (u, v), as in OpenCV and in
`Camera` (cx = (W - 1) / 2 for a centred principal point).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from mmdslam_ros.camera import Camera
from mmdslam_ros.mapping import raster_cpp, raster_gsplat
from mmdslam_ros.mapping.raster_torch import (
    LOW_PASS,
    TILE_SIZE,
    blend_tiles,
    intersect_tiles,
    project_gaussians,
)

BACKENDS = ('torch', 'cpp', 'gsplat')


@dataclass
class RenderOutput:
    """What one view of the Gaussians renders to."""

    color: Tensor    # [H, W, 3] alpha-blended colour (+ background * (1 - alpha))
    depth: Tensor    # [H, W] sum_i w_i z_i (eq. 15), not normalised by alpha
    alpha: Tensor    # [H, W] accumulated opacity sum_i w_i
    radii: Tensor    # [N] int32 pixel radius of the footprint (0 = not visible)
    means2d: Tensor  # [N, 2] projected centres; .grad holds the view-space gradient
    visible: Tensor  # [N] bool


def available_backends() -> list[str]:
    """Return the backends that can run here, fastest first for their device."""
    names = []
    if raster_gsplat.is_available():
        names.append('gsplat')
    if raster_cpp.is_available():
        names.append('cpp')
    names.append('torch')
    return names


_warned_cuda_fallback = False


def resolve_backend(backend: str, device: torch.device) -> str:
    """Return the backend that renders tensors on `device` for `backend` ('auto' or a name).

    'auto' on CUDA without gsplat falls back to the torch reference, with one warning per
    process: it is correct but far slower (`pip install .[gpu]`, README).

    Raises:
        ValueError: an unknown backend, or 'cpp' for tensors not on the CPU.
        RuntimeError: a named backend that cannot run here, saying why.
    """
    global _warned_cuda_fallback
    if backend == 'auto':
        if device.type == 'cuda' and raster_gsplat.is_available():
            return 'gsplat'
        if device.type == 'cpu' and raster_cpp.is_available():
            return 'cpp'
        if device.type == 'cuda' and not _warned_cuda_fallback:
            _warned_cuda_fallback = True
            warnings.warn('gsplat is not installed (or failed to import): rendering on CUDA '
                          'with the torch reference rasteriser, which is much slower; '
                          "install the 'gpu' extra for gsplat", RuntimeWarning, stacklevel=3)
        return 'torch'
    if backend not in BACKENDS:
        raise ValueError(f"unknown rasteriser backend {backend!r}; choose one of "
                         f"{', '.join(BACKENDS)} or 'auto'")
    if backend == 'cpp' and device.type != 'cpu':
        raise ValueError('the cpp rasteriser backend runs on CPU tensors only, '
                         f'got tensors on {device}')
    if backend == 'cpp' and not raster_cpp.is_available():
        raise RuntimeError(f'the cpp rasteriser backend is not available: {raster_cpp.why()}')
    if backend == 'gsplat' and not raster_gsplat.is_available():
        missing = ('the gsplat package (or it failed to import)' if torch.cuda.is_available()
                   else 'CUDA, and this machine has none')
        raise RuntimeError(f'the gsplat backend needs CUDA and the gsplat package: missing '
                           f'{missing}')
    return backend


def _check_inputs(means, quats, scales, opacities, colors, sh_degree) -> None:
    n = means.shape[0]
    if means.ndim != 2 or means.shape[1] != 3:
        raise ValueError(f'means must be [N, 3], got {tuple(means.shape)}')
    for name, t, shape in (('quats', quats, (n, 4)), ('scales', scales, (n, 3)),
                           ('opacities', opacities, (n,))):
        if tuple(t.shape) != shape:
            raise ValueError(f'{name} must be {list(shape)} for {n} Gaussians, '
                             f'got {tuple(t.shape)}')
    if colors.shape[0] != n:
        raise ValueError(f'colors has {colors.shape[0]} rows for {n} Gaussians')
    if sh_degree is not None and colors.ndim != 3:
        raise ValueError(f'sh_degree={sh_degree} needs SH colors [N, K, 3], '
                         f'got {tuple(colors.shape)}')
    named = (('means', means), ('quats', quats), ('scales', scales),
             ('opacities', opacities), ('colors', colors))
    # Fast path: a NaN or inf element makes its tensor's sum non-finite, so the five sums,
    # stacked as float64, clear the common case with one device sync; only a non-finite sum
    # (a bad element, or finite values whose sum overflows) runs the exact check below.
    # Each sum is in its tensor's own dtype: sum(dtype=float64) of float32 is ~20x slower.
    sums = torch.stack([t.detach().sum().to(means.device, torch.float64) for _, t in named])
    if bool(torch.isfinite(sums).all()):
        return
    for name, t in named:
        bad = ~torch.isfinite(t.detach())
        if bad.any():
            rows = bad.reshape(n, -1).any(dim=1).nonzero().squeeze(-1)
            raise ValueError(f'{name} has NaN or inf in {rows.numel()} of {n} Gaussians '
                             f'(first: {rows[:5].tolist()})')


def render(means: Tensor,      # [N, 3] world
           quats: Tensor,      # [N, 4] (w, x, y, z), normalised inside
           scales: Tensor,     # [N, 3] linear scales (> 0)
           opacities: Tensor,  # [N] in (0, 1)
           colors: Tensor,     # [N, 3] RGB in [0, 1], or SH [N, K, 3] with sh_degree
           camera: Camera,
           T_wc,               # [4, 4] camera-to-world, np.ndarray or Tensor
           sh_degree: int | None = None,
           background: Tensor | None = None,  # [3], default black
           backend: str = 'auto',
           near: float = 0.01,
           far: float = 100.0,
           low_pass: float = LOW_PASS,
           ) -> RenderOutput:
    """Render colour, depth and alpha of 3D Gaussians seen by `camera` at pose `T_wc`.

    `low_pass` is the screen-space dilation in px^2 added to every projected covariance
    (3DGS's 0.3; Mip-Splatting lowers it to 0.1 beside its 3D filter).
    """
    _check_inputs(means, quats, scales, opacities, colors, sh_degree)
    if not (np.isfinite(low_pass) and low_pass >= 0):
        raise ValueError(f'low_pass (the 2D dilation) must be a finite value >= 0 px^2, '
                         f'got {low_pass}')
    dtype, device = means.dtype, means.device
    if isinstance(T_wc, np.ndarray):
        T_wc = torch.from_numpy(np.ascontiguousarray(T_wc))
    T_wc = torch.as_tensor(T_wc).to(dtype=dtype, device=device)
    if tuple(T_wc.shape) != (4, 4):
        raise ValueError(f'T_wc must be 4x4, got {tuple(T_wc.shape)}')
    if not torch.isfinite(T_wc).all():
        raise ValueError('T_wc contains NaN or inf')
    if background is None:
        background = torch.zeros(3, dtype=dtype, device=device)
    background = torch.as_tensor(background, dtype=dtype, device=device)

    name = resolve_backend(backend, device)
    if name == 'gsplat':
        return RenderOutput(**raster_gsplat.render_gsplat(
            means, quats, scales, opacities, colors, camera, T_wc, sh_degree, background,
            near, far, low_pass))
    project = raster_cpp.project_gaussians_cpp if name == 'cpp' else project_gaussians
    proj = project(means, quats, scales, opacities, colors, camera, T_wc, sh_degree=sh_degree,
                   near=near, far=far, tile_size=TILE_SIZE, low_pass=low_pass)
    if proj.means2d.requires_grad:
        proj.means2d.retain_grad()
    if name == 'cpp':
        tiles = raster_cpp.intersect_tiles_cpp(proj, camera, TILE_SIZE)
        color, depth, alpha = raster_cpp.blend_tiles_cpp(proj, tiles, camera, background)
    else:
        tiles = intersect_tiles(proj, camera, TILE_SIZE)
        color, depth, alpha = blend_tiles(proj, tiles, camera, background)
    return RenderOutput(color, depth, alpha, proj.radii, proj.means2d, proj.radii > 0)

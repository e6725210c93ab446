"""C++ CPU backend of the rasteriser (paper eqs. 14-15): the same steps as `raster_torch`.

Three kernels in `csrc/`, each a plain C ABI over raw arrays loaded with ctypes:
`project_gaussians.cpp` (EWA projection with its analytic backward), `build_tile_lists`
(a counting sort into depth-ordered tile lists) and `blend_tiles.cpp` (front-to-back
blending and 3DGS's back-to-front backward walk, extended to depth and alpha). Autograd
Functions wrap them; SH colour stays in torch. They are compiled once with g++ (-O3,
-march=native, threads from std::thread, no OpenMP runtime) by `cpp_build` into a cache
directory keyed by the sources, flags and the CPU's model and flags, so no ninja and no
torch headers are needed and the build takes seconds.

Set MMDSLAM_RASTER_CPP=0 to switch the backend off, MMDSLAM_CACHE_DIR to move the build
cache; if g++ is missing or the build fails, `is_available()` is False, `why()` says why,
and 'auto' falls back to torch with one warning.
"""
from __future__ import annotations

import ctypes
import functools
import os
import platform
from pathlib import Path

import torch
from torch import Tensor

from mmdslam_ros import cpp_build
from mmdslam_ros.camera import Camera
from mmdslam_ros.mapping.raster_torch import (
    LOW_PASS,
    Projected,
    TileLists,
    gaussian_colors,
    project_gaussians,
)

SOURCES = tuple(Path(__file__).with_name('csrc') / name
                for name in ('blend_tiles.cpp', 'project_gaussians.cpp'))
FLAGS = ('-O3', '-march=native', '-ffp-contract=off', '-fopenmp-simd', '-pthread', '-shared',
         '-fPIC', '-std=c++17')
# On x86 with AVX-512, one 16-pixel tile row fits one 512-bit register of floats; GCC
# picks 256-bit vectors unless told (measured with bench_raster: ~20 % less CPU time).


def _has_avx512() -> bool:
    if platform.machine() not in ('x86_64', 'AMD64'):
        return False
    try:
        return ' avx512f' in Path('/proc/cpuinfo').read_text(errors='replace')
    except OSError:
        return False


if _has_avx512():
    FLAGS = FLAGS + ('-mprefer-vector-width=512',)
_status = {'why': ''}


_P = ctypes.c_void_p
_I = ctypes.c_int64


@functools.lru_cache(maxsize=1)
def _library():
    lib = cpp_build.load('raster_cpp', SOURCES, FLAGS, 'MMDSLAM_RASTER_CPP',
                         'cpp rasteriser', 'torch', _status)
    if lib is None:
        return None
    for suffix in ('f32', 'f64'):
        fwd = getattr(lib, f'blend_forward_{suffix}')
        fwd.restype = None
        fwd.argtypes = [_I, _P, _P, _P, _P, _P, _P, _P, _P, _I, _I, _I,
                        _P, _P, _P, _P, _P, ctypes.c_int]
        bwd = getattr(lib, f'blend_backward_{suffix}')
        bwd.restype = None
        bwd.argtypes = [_I, _P, _P, _P, _P, _P, _P, _P, _P, _I, _I, _I, _P, _P,
                        _P, _P, _P, _P, _P, _P, _P, _P, ctypes.c_int]
        getattr(lib, f'blend_tile_size_{suffix}').restype = ctypes.c_int
        pf = getattr(lib, f'project_forward_{suffix}')
        pf.restype = None
        pf.argtypes = [_I, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, ctypes.c_int]
        pb = getattr(lib, f'project_backward_{suffix}')
        pb.restype = None
        pb.argtypes = [_I, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, ctypes.c_int]
    lib.build_tile_lists.restype = ctypes.c_int64
    lib.build_tile_lists.argtypes = [_I, _P, _P, _I, _I, _P, _P, _I]
    return lib


def is_available() -> bool:
    """Return True when the C++ kernels are built (compiling them on first call)."""
    return _library() is not None


def why() -> str:
    """Return why the C++ kernels are unavailable ('' when they are available)."""
    _library()
    return _status['why']


def _threads() -> int:
    """Return the kernel thread count: MMDSLAM_RASTER_THREADS, else torch's intra-op count."""
    value = os.environ.get('MMDSLAM_RASTER_THREADS', '')
    return int(value) if value.isdigit() and int(value) > 0 else torch.get_num_threads()


def _ptr(t: Tensor) -> int:
    return t.data_ptr()


def _suffix(dtype: torch.dtype) -> str:
    if dtype == torch.float32:
        return 'f32'
    if dtype == torch.float64:
        return 'f64'
    raise TypeError(f'the cpp rasteriser takes float32 or float64 tensors, got {dtype}')


def _grad_or_zeros(grad: Tensor | None, shape: tuple, dtype: torch.dtype) -> Tensor:
    if grad is None:
        return torch.zeros(shape, dtype=dtype)
    return grad.to(dtype).contiguous()


class _BlendTiles(torch.autograd.Function):
    """Blend per-tile lists in C++; backward returns grads of the screen-space inputs."""

    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, depths, background, ranges,
                gauss_ids, width, height, tiles_x, tile_size):
        lib = _library()
        sfx = _suffix(means2d.dtype)
        if tile_size != getattr(lib, f'blend_tile_size_{sfx}')():
            raise ValueError(f'the cpp kernel blends 16x16 tiles, got tile size {tile_size}')
        ins = [t.detach().contiguous() for t in (means2d, conics, colors, opacities, depths,
                                                 background)]
        ranges = ranges.contiguous()
        gauss_ids = gauss_ids.contiguous()
        opts = {'dtype': means2d.dtype, 'device': 'cpu'}
        color = torch.empty(height, width, 3, **opts)
        depth = torch.empty(height, width, **opts)
        alpha = torch.empty(height, width, **opts)
        final_T = torch.empty(height, width, **opts)
        count = torch.empty(height, width, dtype=torch.int32)
        getattr(lib, f'blend_forward_{sfx}')(
            ranges.shape[0], _ptr(ranges), _ptr(gauss_ids), *(_ptr(t) for t in ins),
            width, height, tiles_x, _ptr(color), _ptr(depth), _ptr(alpha),
            _ptr(final_T), _ptr(count), _threads())
        ctx.save_for_backward(*ins, ranges, gauss_ids, final_T, count)
        ctx.dims = (width, height, tiles_x, tile_size)
        return color, depth, alpha

    @staticmethod
    def backward(ctx, dl_color, dl_depth, dl_alpha):
        lib = _library()
        (means2d, conics, colors, opacities, depths, background, ranges, gauss_ids,
         final_T, count) = ctx.saved_tensors
        width, height, tiles_x, tile_size = ctx.dims
        sfx = _suffix(means2d.dtype)
        grads_out = [torch.zeros_like(t) for t in (means2d, conics, colors, opacities,
                                                   depths)]
        dtype = means2d.dtype
        dl = [_grad_or_zeros(dl_color, (height, width, 3), dtype),
              _grad_or_zeros(dl_depth, (height, width), dtype),
              _grad_or_zeros(dl_alpha, (height, width), dtype)]
        getattr(lib, f'blend_backward_{sfx}')(
            ranges.shape[0], _ptr(ranges), _ptr(gauss_ids),
            *(_ptr(t) for t in (means2d, conics, colors, opacities, depths, background)),
            width, height, tiles_x, _ptr(final_T), _ptr(count),
            *(_ptr(t) for t in dl), *(_ptr(t) for t in grads_out), _threads())
        g_bg = None
        if ctx.needs_input_grad[5]:
            g_bg = (dl[0] * final_T.unsqueeze(-1)).sum(dim=(0, 1))
        return (*grads_out, g_bg, None, None, None, None, None, None)


class _ProjectGaussians(torch.autograd.Function):
    """EWA projection in C++; backward returns grads of means, quats and scales."""

    @staticmethod
    def forward(ctx, means, quats, scales, R_cw, t_cw, intrinsics, dims):
        lib = _library()
        sfx = _suffix(means.dtype)
        ins = [t.detach().to(means.dtype).contiguous() for t in (means, quats, scales, R_cw,
                                                                 t_cw)]
        n = means.shape[0]
        means2d = torch.empty(n, 2, dtype=means.dtype)
        conics = torch.empty(n, 3, dtype=means.dtype)
        depths = torch.empty(n, dtype=means.dtype)
        radii = torch.empty(n, dtype=torch.int32)
        rect = torch.empty(n, 4, dtype=torch.int64)
        getattr(lib, f'project_forward_{sfx}')(
            n, *(_ptr(t) for t in ins), _ptr(intrinsics), _ptr(dims), _ptr(means2d),
            _ptr(conics), _ptr(depths), _ptr(radii), _ptr(rect), _threads())
        ctx.save_for_backward(*ins, intrinsics, dims)
        ctx.mark_non_differentiable(radii, rect)
        return means2d, conics, depths, radii, rect

    @staticmethod
    def backward(ctx, dl_means2d, dl_conics, dl_depths, _dl_radii, _dl_rect):
        lib = _library()
        means, quats, scales, R_cw, t_cw, intrinsics, dims = ctx.saved_tensors
        n, dtype = means.shape[0], means.dtype
        dl = [_grad_or_zeros(dl_means2d, (n, 2), dtype), _grad_or_zeros(dl_conics, (n, 3), dtype),
              _grad_or_zeros(dl_depths, (n,), dtype)]
        grads = [torch.empty_like(t) for t in (means, quats, scales)]
        getattr(lib, f'project_backward_{_suffix(dtype)}')(
            n, *(_ptr(t) for t in (means, quats, scales, R_cw, t_cw)), _ptr(intrinsics),
            _ptr(dims), *(_ptr(t) for t in dl), *(_ptr(t) for t in grads),
            _threads())
        return (*grads, None, None, None, None)


def project_gaussians_cpp(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor,
                          colors: Tensor, camera: Camera, T_wc: Tensor,
                          sh_degree: int | None = None, near: float = 0.01, far: float = 100.0,
                          tile_size: int = 16, low_pass: float = LOW_PASS) -> Projected:
    """Project like `raster_torch.project_gaussians`, with the EWA step in C++.

    A pose that requires grad goes through the torch projection, which differentiates it.
    """
    if T_wc.requires_grad:
        return project_gaussians(means, quats, scales, opacities, colors, camera, T_wc,
                                 sh_degree=sh_degree, near=near, far=far, tile_size=tile_size,
                                 low_pass=low_pass)
    dtype = means.dtype
    R_wc, t_wc = T_wc[:3, :3], T_wc[:3, 3]
    R_cw = R_wc.transpose(0, 1).contiguous()
    t_cw = -(R_cw @ t_wc)
    intrinsics = torch.tensor([camera.fx, camera.fy, camera.cx, camera.cy, near, far,
                               low_pass], dtype=torch.float64)
    dims = torch.tensor([camera.width, camera.height, tile_size], dtype=torch.int64)
    means2d, conics, depths, radii, rect = _ProjectGaussians.apply(
        means, quats.to(dtype), scales.to(dtype), R_cw, t_cw, intrinsics, dims)
    rgb = gaussian_colors(colors, sh_degree, means, t_wc)
    return Projected(means2d, conics, depths, rgb, opacities, radii, rect)


def intersect_tiles_cpp(proj: Projected, camera: Camera, tile_size: int) -> TileLists:
    """Build the same depth-sorted tile lists as `raster_torch.intersect_tiles`, in C++."""
    tiles_x = (camera.width + tile_size - 1) // tile_size
    tiles_y = (camera.height + tile_size - 1) // tile_size
    n_tiles = tiles_x * tiles_y
    with torch.no_grad():
        rect = proj.tile_rect.contiguous()
        total = int(((rect[:, 2] - rect[:, 0]) * (rect[:, 3] - rect[:, 1])).sum())
        order = torch.argsort(proj.depths.detach(), stable=True)
        ranges = torch.empty(n_tiles, 2, dtype=torch.int64)
        ids = torch.empty(total, dtype=torch.int64)
        got = _library().build_tile_lists(rect.shape[0], _ptr(order), _ptr(rect), n_tiles,
                                          tiles_x, _ptr(ranges), _ptr(ids), total)
    if got != total:
        raise RuntimeError(f'tile lists hold {abs(got)} entries, expected {total}')
    return TileLists(ranges, ids, (tiles_x, tiles_y), tile_size)


def blend_tiles_cpp(proj: Projected, tiles: TileLists, camera: Camera,
                    background: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Alpha-blend like `raster_torch.blend_tiles`, in C++; colour [H,W,3], depth, alpha."""
    dtype = proj.means2d.dtype
    return _BlendTiles.apply(proj.means2d, proj.conics.to(dtype), proj.colors.to(dtype),
                             proj.opacities.to(dtype), proj.depths.to(dtype),
                             background.to(dtype), tiles.ranges, tiles.gauss_ids,
                             camera.width, camera.height, tiles.grid[0], tiles.tile_size)

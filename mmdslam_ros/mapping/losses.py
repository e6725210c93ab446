"""Mapping losses: colour (L1, optionally with D-SSIM) and depth, shape (eqs. 16-17),
direction (eq. 18), total (eq. 19).

Shape loss. With sorted scales s_max >= s_mid >= s_min, e = s_max / s_min and
f = s_mid / s_min, lines use the printed F_L = 1/e + (f - 1)^2 (minimal for a needle:
long, round cross-section). The printed F_S = 1/f + (e - 1)^2 is minimal at e = 1, i.e. a
sphere, which contradicts a surface; we implement its evident intent, flat
(s_min << s_mid) and isotropic in plane (s_max / s_mid -> 1):
F_S = s_min / s_mid + (s_max / s_mid - 1)^2.

Direction loss. Each line Gaussian's dominant direction u is compared with the direction
of the nearest 3D line segment within `radius` (point-to-segment distance) if that
segment is also within `segment_deg` of u; a line with no such segment is guided to the
nearest Atlanta dominant direction instead, if one is within `snap_deg`. Surface normals
are guided the same way to the Atlanta directions (vertical for floors and ceilings,
horizontal for walls) and their term is averaged into L_dir with the lines'.
"""
from __future__ import annotations

import ctypes
import functools
import math
from pathlib import Path

import torch

from mmdslam_ros.evaluation.image_metrics import SSIM_K1, SSIM_K2, gaussian_window_1d
from mmdslam_ros.mapping.gaussians import LINE, SURFACE


def l1_color(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Mean absolute colour error of images [H, W, 3]."""
    return (pred - gt).abs().mean()


def gaussian_blur(a: torch.Tensor) -> torch.Tensor:
    """The SSIM window applied to every channel of [H, W, C] (zero padding), differentiable:
    a separable depthwise convolution (the torch path of `dssim`)."""
    import torch.nn.functional as F  # noqa: N812

    c = a.shape[2]
    k = torch.from_numpy(gaussian_window_1d()).to(a.device, a.dtype).view(1, 1, -1)
    k = k.repeat(c, 1, 1)
    r = k.shape[-1] // 2
    x = a.permute(2, 0, 1)[None]
    x = F.conv2d(x, k[:, :, None, :], padding=(0, r), groups=c)
    x = F.conv2d(x, k[:, :, :, None], padding=(r, 0), groups=c)
    return x[0].permute(1, 2, 0)


_SSIM_STATUS = {'why': ''}


@functools.lru_cache(maxsize=1)
def _ssim_library():
    """The C++ SSIM kernel (csrc/ssim.cpp), or None (then the torch path below runs)."""
    from mmdslam_ros import cpp_build
    from mmdslam_ros.mapping.raster_cpp import FLAGS

    lib = cpp_build.load('ssim_cpp', (Path(__file__).with_name('csrc') / 'ssim.cpp',), FLAGS,
                         'MMDSLAM_SSIM_CPP', 'C++ SSIM kernel', 'torch', _SSIM_STATUS)
    if lib is not None:
        p, i = ctypes.c_void_p, ctypes.c_int64
        lib.ssim_forward.restype = ctypes.c_double
        lib.ssim_forward.argtypes = [p, p, i, i, i, p, i]
        lib.ssim_backward.restype = None
        lib.ssim_backward.argtypes = [p, p, p, i, i, i, ctypes.c_float, p, i]
        lib.ssim_work_size.restype = i
        lib.ssim_work_size.argtypes = [i, i, i]
    return lib


class _SSIMcpp(torch.autograd.Function):
    """Mean SSIM of [H, W, C] float32 CPU images in C++, differentiable in the first."""

    @staticmethod
    def forward(ctx, pred, gt):
        lib = _ssim_library()
        x, y = pred.detach().contiguous(), gt.detach().contiguous()
        h, w, c = x.shape
        work = torch.empty(lib.ssim_work_size(h, w, c))
        threads = torch.get_num_threads()
        s = lib.ssim_forward(x.data_ptr(), y.data_ptr(), h, w, c, work.data_ptr(), threads)
        ctx.save_for_backward(x, y, work)
        return torch.tensor(s, dtype=pred.dtype)

    @staticmethod
    def backward(ctx, grad):
        x, y, work = ctx.saved_tensors
        h, w, c = x.shape
        out = torch.empty_like(x)
        # work is overwritten: a second backward through the same graph is not supported
        # (the training step runs one).
        _ssim_library().ssim_backward(x.data_ptr(), y.data_ptr(), work.data_ptr(), h, w, c,
                                      float(grad), out.data_ptr(), torch.get_num_threads())
        return out, None


def dssim(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """1 - SSIM of images [H, W, 3] in 0..1, differentiable (the 3DGS photometric term).

    The window and constants of `evaluation.image_metrics.ssim` (11x11 Gaussian, sigma
    1.5, K1 0.01, K2 0.03), but with zero padding so that every pixel gets a gradient.
    On the CPU in float32 a fused C++ kernel (csrc/ssim.cpp, a fifth of the torch code's
    time at 640x480; MMDSLAM_SSIM_CPP=0 switches it off); elsewhere torch autograd.
    """
    if (pred.device.type == 'cpu' and pred.dtype == torch.float32 == gt.dtype
            and pred.shape == gt.shape and gt.device.type == 'cpu'
            and _ssim_library() is not None):
        return 1.0 - _SSIMcpp.apply(pred, gt)
    c = pred.shape[2]
    m = gaussian_blur(torch.cat([pred, gt, pred * pred, gt * gt, pred * gt], 2))
    mu_x, mu_y, exx, eyy, exy = m.split(c, 2)
    var_x = exx - mu_x * mu_x
    var_y = eyy - mu_y * mu_y
    cov = exy - mu_x * mu_y
    c1, c2 = SSIM_K1 ** 2, SSIM_K2 ** 2
    s = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)
         / ((mu_x * mu_x + mu_y * mu_y + c1) * (var_x + var_y + c2)))
    return 1.0 - s.mean()


def photometric(pred: torch.Tensor, gt: torch.Tensor, lambda_ssim: float) -> torch.Tensor:
    """L_rgb: L1 colour, blended with D-SSIM as (1 - l) L1 + l (1 - SSIM) when l > 0."""
    l1 = l1_color(pred, gt)
    if not lambda_ssim:
        return l1
    return (1.0 - lambda_ssim) * l1 + lambda_ssim * dssim(pred, gt)


def l1_depth(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Mean absolute depth error [H, W] over pixels with valid ground truth (gt > 0)."""
    valid = gt > 0
    if not bool(valid.any()):
        return pred.sum() * 0
    return (pred[valid] - gt[valid]).abs().mean()


def shape_terms(scales: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Return F_L [N] and F_S [N] (module docstring) of scales [N, 3]."""
    s = scales.sort(dim=1, descending=True).values
    s_max, s_mid, s_min = s[:, 0], s[:, 1], s[:, 2].clamp_min(1e-12)
    e = s_max / s_min
    f = s_mid / s_min
    f_line = 1.0 / e + (f - 1.0) ** 2
    f_surf = s_min / s_mid + (s_max / s_mid - 1.0) ** 2
    return f_line, f_surf


def shape_loss(scales: torch.Tensor, types: torch.Tensor) -> torch.Tensor:
    """L_shape (eq. 17): F_L over lines and F_S over surfaces, averaged over both."""
    is_line = types == LINE
    is_surf = types == SURFACE
    k = int(is_line.sum() + is_surf.sum())
    if k == 0:
        return scales.sum() * 0
    f_line, f_surf = shape_terms(scales)
    return (f_line[is_line].sum() + f_surf[is_surf].sum()) / k


def point_segment_distance(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distances [N, M] from points p [N, 3] to segments a-b [M, 3]."""
    ab = b - a
    t = ((p[:, None] - a[None]) * ab[None]).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)
    closest = a[None] + t.clamp(0, 1)[..., None] * ab[None]
    return (p[:, None] - closest).norm(dim=-1)


@torch.no_grad()
def reference_directions(points: torch.Tensor, axes: torch.Tensor, segments: torch.Tensor | None,
                         atlanta: torch.Tensor | None, radius: float, snap_deg: float,
                         segment_deg: float = 90.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Pick the reference direction t_hat for each line Gaussian (eq. 18).

    Args:
        points: [N, 3] centres of the line Gaussians.
        axes: [N, 3] their current unit dominant directions.
        segments: [M, 2, 3] 3D line segments, or None.
        atlanta: [D, 3] unit dominant directions, or None.
        radius: segment search radius (metres).
        snap_deg: fall back to an Atlanta direction only within this angle.
        segment_deg: take the nearest segment only if it is within this angle of the
            axis. Proximity alone does not say that a Gaussian models that segment: a
            texture stripe ending at a wall corner lies within the radius of the corner's
            edge at any angle, and turning it onto the edge breaks the image.

    Returns:
        (t_hat [N, 3], valid [N] bool).
    """
    n = points.shape[0]
    t_hat = torch.zeros(n, 3, dtype=points.dtype, device=points.device)
    valid = torch.zeros(n, dtype=torch.bool, device=points.device)
    if segments is not None and segments.shape[0] > 0 and n > 0:
        a, b = segments[:, 0].to(points), segments[:, 1].to(points)
        d = point_segment_distance(points, a, b)
        dmin, j = d.min(dim=1)
        dirs = b - a
        dirs = dirs / dirs.norm(dim=1, keepdim=True).clamp_min(1e-12)
        near = dmin < radius
        if segment_deg < 90.0:
            near &= ((axes * dirs[j].to(axes)).sum(1).abs()
                     >= math.cos(math.radians(segment_deg)))
        t_hat[near] = dirs[j[near]]
        valid |= near
    if atlanta is not None and atlanta.shape[0] > 0 and n > 0:
        cos = (axes @ atlanta.to(axes).T).abs()
        best, j = cos.max(dim=1)
        snap = ~valid & (best > math.cos(math.radians(snap_deg)))
        t_hat[snap] = atlanta.to(axes)[j[snap]]
        valid |= snap
    return t_hat, valid


def direction_loss(axes: torch.Tensor, t_hat: torch.Tensor) -> torch.Tensor:
    """L_dir (eq. 18): mean of 1 - |u . t_hat| over axes [H, 3] and references [H, 3]."""
    if axes.shape[0] == 0:
        return axes.sum() * 0
    return (1.0 - (axes * t_hat).sum(dim=1).abs()).mean()


def total_loss(l_rgb: torch.Tensor, l_depth: torch.Tensor, l_shape: torch.Tensor,
               l_dir: torch.Tensor, lambda_depth: float, lambda_shape: float,
               lambda_dir: float) -> torch.Tensor:
    """L_M (eq. 19)."""
    return l_rgb + lambda_depth * l_depth + lambda_shape * l_shape + lambda_dir * l_dir

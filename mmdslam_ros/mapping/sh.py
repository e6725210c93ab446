"""Spherical-harmonics colour of a Gaussian seen from a direction (3DGS appearance, degree <= 3).

The constants and the basis ordering are those of 3DGS (`sh_utils.py` / `forward.cu`) and
gsplat, so coefficients trained here mean the same thing in either codebase: the colour is
`C0 * f_dc + 0.5 + higher bands`, clamped at 0 from below.
"""
from __future__ import annotations

import torch
from torch import Tensor

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005,
         -1.0925484305920792, 0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


def num_sh_bases(degree: int) -> int:
    """Return the number of SH coefficients per channel for `degree` (0..3)."""
    if not 0 <= degree <= 3:
        raise ValueError(f'SH degree must be 0..3, got {degree}')
    return (degree + 1) ** 2


def rgb_to_sh_dc(rgb: Tensor) -> Tensor:
    """Return the degree-0 coefficient that reproduces colour `rgb` [..., 3]."""
    return (rgb - 0.5) / SH_C0


def sh_basis(degree: int, dirs: Tensor) -> Tensor:
    """Evaluate the real SH basis up to `degree` at unit directions `dirs` [N, 3] -> [N, K]."""
    n = dirs.shape[0]
    out = [torch.full((n,), SH_C0, dtype=dirs.dtype, device=dirs.device)]
    if degree >= 1:
        x, y, z = dirs.unbind(-1)
        out += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
        if degree >= 2:
            xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
            out += [SH_C2[0] * xy, SH_C2[1] * yz, SH_C2[2] * (2.0 * zz - xx - yy),
                    SH_C2[3] * xz, SH_C2[4] * (xx - yy)]
            if degree >= 3:
                out += [SH_C3[0] * y * (3.0 * xx - yy),
                        SH_C3[1] * xy * z,
                        SH_C3[2] * y * (4.0 * zz - xx - yy),
                        SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
                        SH_C3[4] * x * (4.0 * zz - xx - yy),
                        SH_C3[5] * z * (xx - yy),
                        SH_C3[6] * x * (xx - 3.0 * yy)]
    return torch.stack(out, dim=-1)


def sh_to_color(degree: int,
                coeffs: Tensor,  # [N, K, 3], K >= (degree + 1)^2
                dirs: Tensor,    # [N, 3] viewing directions (camera centre -> Gaussian)
                ) -> Tensor:
    """Return the RGB colour [N, 3] of SH `coeffs` seen along `dirs` (normalised inside)."""
    k = num_sh_bases(degree)
    if coeffs.ndim != 3 or coeffs.shape[-1] != 3 or coeffs.shape[1] < k:
        raise ValueError(f'SH coefficients must be [N, >={k}, 3] for degree {degree}, '
                         f'got {tuple(coeffs.shape)}')
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    basis = sh_basis(degree, dirs)  # [N, K]
    rgb = (basis.unsqueeze(-1) * coeffs[:, :k]).sum(dim=1)
    # 3DGS shifts by 0.5 so that zero coefficients give mid grey, and clamps negative colour.
    return torch.clamp_min(rgb + 0.5, 0.0)

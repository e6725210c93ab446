"""Pure-PyTorch Gaussian splatting: the reference every faster backend is held to (DESIGN §7).

Implements the rendering of paper §III-B (eqs. 14-15) the way 3DGS does it, in three named
steps; the C++ backend (`raster_cpp`) reimplements each one and is tested against it:

1. `project_gaussians`: world -> camera, 3D covariance R S S^T R^T, EWA projection
   J W Sigma W^T J^T with the projected mean clamped to a 1.3x guard band for the Jacobian,
   +0.3 px low-pass dilation, conic, 3-sigma radius, culling (near/far, outside the image).
2. `intersect_tiles`: 16x16 tiles, one depth-sorted list of Gaussians per tile.
3. `blend_tiles`: front-to-back alpha blending, alpha_i = min(0.99, o_i exp(-d^T Sigma'^-1 d/2)),
   alpha < 1/255 skipped, stop once the transmittance would fall below 1e-4; colour,
   depth sum_i w_i z_i and alpha sum_i w_i accumulated.

Everything is differentiable by autograd; step 3 is exact (tiles are padded with
zero-alpha entries, which leave the transmittance unchanged) and chunked over tiles to
bound memory.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from mmdslam_ros.camera import Camera
from mmdslam_ros.mapping.sh import sh_to_color

TILE_SIZE = 16
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
# 3DGS's screen-space dilation (px^2 added to each 2D covariance); `low_pass` overrides it.
LOW_PASS = 0.3
GUARD_BAND = 1.3
# Elements (tiles x pixels x list length) blended at once; bounds the autograd memory.
CHUNK_ELEMENTS = 1 << 21


@dataclass
class Projected:
    """Screen-space Gaussians: the output of `project_gaussians`."""

    means2d: Tensor    # [N, 2] pixel centres (pixel (u, v) centre at integer u, v)
    conics: Tensor     # [N, 3] inverse 2D covariance (a, b, c) of [[a, b], [b, c]]
    depths: Tensor     # [N] camera z
    colors: Tensor     # [N, 3] view-dependent RGB
    opacities: Tensor  # [N]
    radii: Tensor      # [N] int32 3-sigma pixel radius, 0 = culled
    tile_rect: Tensor  # [N, 4] int64 (x0, y0, x1, y1) half-open tile rectangle


@dataclass
class TileLists:
    """Per-tile depth-sorted Gaussian lists: the output of `intersect_tiles`."""

    ranges: Tensor     # [n_tiles, 2] int64 (start, end) into gauss_ids
    gauss_ids: Tensor  # [M] int64 Gaussian index, sorted by (tile, depth)
    grid: tuple        # (tiles_x, tiles_y)
    tile_size: int


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Return rotation matrices [N, 3, 3] of quaternions [N, 4] (w, x, y, z), normalised inside."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(-1, 3, 3)


def project_gaussians(means: Tensor,      # [N, 3] world
                      quats: Tensor,      # [N, 4] (w, x, y, z)
                      scales: Tensor,     # [N, 3]
                      opacities: Tensor,  # [N]
                      colors: Tensor,     # [N, 3] or SH [N, K, 3]
                      camera: Camera,
                      T_wc: Tensor,       # [4, 4] camera-to-world, same dtype/device as means
                      sh_degree: int | None = None,
                      near: float = 0.01,
                      far: float = 100.0,
                      tile_size: int = TILE_SIZE,
                      low_pass: float = LOW_PASS) -> Projected:
    """Project 3D Gaussians to the image with the EWA splatting approximation (3DGS)."""
    R_wc, t_wc = T_wc[:3, :3], T_wc[:3, 3]
    R_cw = R_wc.transpose(0, 1)
    p_c = (means - t_wc) @ R_wc  # = R_cw (p - t)
    x, y, z = p_c.unbind(-1)
    in_range = (z > near) & (z < far)
    # Culled Gaussians go through the same arithmetic on a harmless depth so that nothing
    # turns into inf/NaN and their gradients are exactly zero.
    zs = torch.where(in_range, z, torch.ones_like(z))
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    u = fx * x / zs + cx
    v = fy * y / zs + cy
    means2d = torch.stack([u, v], dim=-1)

    lim_x = GUARD_BAND * 0.5 * camera.width / fx
    lim_y = GUARD_BAND * 0.5 * camera.height / fy
    tx = torch.clamp(x / zs, -lim_x, lim_x) * zs
    ty = torch.clamp(y / zs, -lim_y, lim_y) * zs
    # Rows of J W (J the perspective Jacobian at the clamped mean, W = R_cw), then of
    # J W R S, whose Gram matrix is the 2D covariance J W Sigma W^T J^T.
    inv_z = 1.0 / zs
    jw0 = (fx * inv_z)[:, None] * R_cw[0] - (fx * tx * inv_z * inv_z)[:, None] * R_cw[2]
    jw1 = (fy * inv_z)[:, None] * R_cw[1] - (fy * ty * inv_z * inv_z)[:, None] * R_cw[2]
    rs = quat_to_rotmat(quats) * scales.unsqueeze(-2)  # [N, 3, 3] R S
    m0 = torch.einsum('ni,nij->nj', jw0, rs)
    m1 = torch.einsum('ni,nij->nj', jw1, rs)
    a = (m0 * m0).sum(-1) + low_pass
    b = (m0 * m1).sum(-1)
    c = (m1 * m1).sum(-1) + low_pass
    det = a * c - b * b
    ok = in_range & (det > 0)
    det_s = torch.where(ok, det, torch.ones_like(det))
    conics = torch.stack([c / det_s, -b / det_s, a / det_s], dim=-1)

    with torch.no_grad():
        mid = 0.5 * (a + c)
        lam = mid + torch.sqrt(torch.clamp_min(mid * mid - det_s, 0.1))
        radii = torch.ceil(3.0 * torch.sqrt(lam))
        radii = torch.where(ok, radii, torch.zeros_like(radii))
        tiles_x = (camera.width + tile_size - 1) // tile_size
        tiles_y = (camera.height + tile_size - 1) // tile_size
        u_d, v_d = u.detach(), v.detach()
        x0 = torch.floor((u_d - radii) / tile_size).clamp(0, tiles_x)
        y0 = torch.floor((v_d - radii) / tile_size).clamp(0, tiles_y)
        x1 = torch.floor((u_d + radii + tile_size - 1) / tile_size).clamp(0, tiles_x)
        y1 = torch.floor((v_d + radii + tile_size - 1) / tile_size).clamp(0, tiles_y)
        rect = torch.stack([x0, y0, x1, y1], dim=-1).to(torch.int64)
        touches = (rect[:, 2] > rect[:, 0]) & (rect[:, 3] > rect[:, 1]) & ok
        radii = torch.where(touches, radii, torch.zeros_like(radii)).to(torch.int32)
        rect = torch.where(touches.unsqueeze(-1), rect, torch.zeros_like(rect))

    rgb = gaussian_colors(colors, sh_degree, means, t_wc)
    return Projected(means2d, conics, zs, rgb, opacities, radii, rect)


def gaussian_colors(colors: Tensor, sh_degree: int | None, means: Tensor,
                    cam_centre: Tensor) -> Tensor:
    """Return RGB [N, 3]: `colors` as given, or SH [N, K, 3] evaluated from the camera centre."""
    if sh_degree is None:
        if colors.ndim != 2 or colors.shape[-1] != 3:
            raise ValueError(f'colors must be [N, 3] RGB without sh_degree, '
                             f'got {tuple(colors.shape)}')
        return colors
    return sh_to_color(sh_degree, colors, means - cam_centre)


def intersect_tiles(proj: Projected, camera: Camera, tile_size: int = TILE_SIZE) -> TileLists:
    """Build one list of Gaussians per tile, sorted front to back by camera depth."""
    tiles_x = (camera.width + tile_size - 1) // tile_size
    tiles_y = (camera.height + tile_size - 1) // tile_size
    n_tiles = tiles_x * tiles_y
    device = proj.means2d.device
    with torch.no_grad():
        rect = proj.tile_rect
        w = rect[:, 2] - rect[:, 0]
        h = rect[:, 3] - rect[:, 1]
        counts = w * h  # zero for culled Gaussians
        n = counts.shape[0]
        gid = torch.repeat_interleave(torch.arange(n, device=device), counts)
        if gid.numel() == 0:
            return TileLists(torch.zeros(n_tiles, 2, dtype=torch.int64, device=device),
                             gid, (tiles_x, tiles_y), tile_size)
        starts = torch.cumsum(counts, 0) - counts
        local = torch.arange(gid.numel(), device=device) - starts[gid]
        tx = rect[gid, 0] + local % w[gid]
        ty = rect[gid, 1] + local // w[gid]
        tile = ty * tiles_x + tx
        # Stable rank by depth so that ties keep index order in every backend.
        order = torch.argsort(proj.depths.detach(), stable=True)
        rank = torch.empty_like(order)
        rank[order] = torch.arange(n, device=device)
        key = tile * n + rank[gid]
        perm = torch.argsort(key)
        tile_sorted = tile[perm]
        gauss_ids = gid[perm]
        per_tile = torch.bincount(tile_sorted, minlength=n_tiles)
        ends = torch.cumsum(per_tile, 0)
        ranges = torch.stack([ends - per_tile, ends], dim=-1)
    return TileLists(ranges, gauss_ids, (tiles_x, tiles_y), tile_size)


def _tile_pixels(tile_ids: Tensor, tiles_x: int, tile_size: int, dtype, device):
    """Return pixel coordinates [T, P, 2] (x, y) of the tiles `tile_ids` [T]."""
    r = torch.arange(tile_size, device=device)
    py, px = torch.meshgrid(r, r, indexing='ij')
    px = px.reshape(-1)
    py = py.reshape(-1)
    tx = (tile_ids % tiles_x) * tile_size
    ty = (tile_ids // tiles_x) * tile_size
    return torch.stack([tx[:, None] + px[None], ty[:, None] + py[None]], dim=-1)


def blend_tiles(proj: Projected, tiles: TileLists, camera: Camera,
                background: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Alpha-blend the tile lists front to back; return colour [H,W,3], depth, alpha [H,W]."""
    H, W = camera.height, camera.width
    dtype, device = proj.means2d.dtype, proj.means2d.device
    ts = tiles.tile_size
    P = ts * ts
    # Connects the outputs to the graph (zero gradient) even when no tile holds a Gaussian.
    anchor = (proj.means2d[:0].sum() + proj.conics[:0].sum() + proj.colors[:0].sum()
              + proj.opacities[:0].sum() + proj.depths[:0].sum())
    color = background.to(dtype).expand(H * W, 3) + anchor
    depth = torch.zeros(H * W, dtype=dtype, device=device) + anchor
    alpha = torch.zeros(H * W, dtype=dtype, device=device) + anchor

    lengths = tiles.ranges[:, 1] - tiles.ranges[:, 0]
    busy = torch.nonzero(lengths > 0).squeeze(-1)
    if busy.numel() == 0:
        return color.reshape(H, W, 3), depth.reshape(H, W), alpha.reshape(H, W)
    # Tiles of similar list length go together so that little padding is blended.
    busy = busy[torch.argsort(lengths[busy], descending=True)]
    busy_len = lengths[busy].tolist()
    pix_idx, pix_col, pix_dep, pix_alpha = [], [], [], []
    i = 0
    while i < len(busy_len):
        L = busy_len[i]
        n_chunk = max(1, CHUNK_ELEMENTS // (P * L))
        chunk = busy[i:i + n_chunk]
        i += n_chunk
        c_idx, c_col, c_dep, c_alpha = _blend_chunk(proj, tiles, chunk, L, camera, background)
        pix_idx.append(c_idx)
        pix_col.append(c_col)
        pix_dep.append(c_dep)
        pix_alpha.append(c_alpha)
    idx = torch.cat(pix_idx)
    color = color.index_put((idx,), torch.cat(pix_col))
    depth = depth.index_put((idx,), torch.cat(pix_dep))
    alpha = alpha.index_put((idx,), torch.cat(pix_alpha))
    return color.reshape(H, W, 3), depth.reshape(H, W), alpha.reshape(H, W)


def _blend_chunk(proj: Projected, tiles: TileLists, chunk: Tensor, L: int, camera: Camera,
                 background: Tensor):
    """Blend the tiles `chunk` [T] with lists padded to length L; return in-image pixels."""
    dtype, device = proj.means2d.dtype, proj.means2d.device
    ts = tiles.tile_size
    start = tiles.ranges[chunk, 0]
    n = tiles.ranges[chunk, 1] - start
    pos = torch.arange(L, device=device)
    valid = pos[None, :] < n[:, None]  # [T, L]
    flat = (start[:, None] + pos[None, :]).clamp_max(max(tiles.gauss_ids.numel() - 1, 0))
    g = torch.where(valid, tiles.gauss_ids[flat], torch.zeros_like(flat))  # [T, L]

    pix = _tile_pixels(chunk, tiles.grid[0], ts, dtype, device)  # [T, P, 2]
    pixf = pix.to(dtype)
    d = proj.means2d[g][:, None, :, :] - pixf[:, :, None, :]  # [T, P, L, 2]
    con = proj.conics[g][:, None]  # [T, 1, L, 3]
    dx, dy = d[..., 0], d[..., 1]
    power = (-0.5 * (con[..., 0] * dx * dx + con[..., 2] * dy * dy)
             - con[..., 1] * dx * dy)
    a = torch.clamp(proj.opacities[g][:, None] * torch.exp(power), max=ALPHA_MAX)
    keep = valid[:, None] & (power <= 0) & (a >= ALPHA_MIN)
    a = torch.where(keep, a, torch.zeros_like(a))
    # A Gaussian is blended while the transmittance after it stays >= T_MIN (3DGS stops
    # before the one that would cross); T only decreases, so this is a prefix of the list.
    t_after = torch.cumprod(1.0 - a, dim=-1)
    a = torch.where(t_after.detach() >= T_MIN, a, torch.zeros_like(a))
    t_after = torch.cumprod(1.0 - a, dim=-1)
    t_before = torch.cat([torch.ones_like(t_after[..., :1]), t_after[..., :-1]], dim=-1)
    w = a * t_before  # [T, P, L]
    col = torch.einsum('tpl,tlc->tpc', w, proj.colors[g])
    dep = torch.einsum('tpl,tl->tp', w, proj.depths[g])
    t_final = t_after[..., -1]
    col = col + t_final[..., None] * background.to(dtype)
    acc = 1.0 - t_final

    inside = (pix[..., 0] < camera.width) & (pix[..., 1] < camera.height)
    lin = (pix[..., 1] * camera.width + pix[..., 0])[inside]
    return lin, col[inside], dep[inside], acc[inside]

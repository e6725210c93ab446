"""Multi-Meta Gaussian evolution: TSS conversion, typed clone/split/merge, prune (§III-B2, eq. 13).

Shaped as gsplat's `Strategy` (STYLE.md): a dataclass whose fields are the
hyper-parameters, a running state in a plain dict, and hooks called around `backward()`.
`DefaultStrategy` is plain 3DGS density control (clone/split/prune, all Weak) used when
MMGE is off; `MultiMetaStrategy` adds conversion by Type Stability Score, split along the
dominant axis (lines: 2 children at mu +- phi u / 2, eq. 13; surfaces: 3 children on a
triangle in their plane) and merging of small neighbouring Stable Gaussians.

Geometry conventions: for a line, u in eq. 13 is the dominant semi-axis vector
u = s_dir * u_hat, so phi is unit-free (phi = 1 puts the children at +- s_dir / 2); the
children's dominant scale is s_dir / (1 + phi) and their thin scales are kept. For a
surface, v_i = (a / 2) (cos t_i e1 + sin t_i e2), a its in-plane scale, t_i 120 degrees
apart; the children's in-plane scales are a / (1 + phi), the normal scale is kept.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from mmdslam_ros.mapping.gaussians import (
    LINE,
    POINT,
    STABLE,
    SURFACE,
    WEAK,
    GaussianModel,
    log_scales_for,
    matrix_to_quat,
    unit,
)


def classify(scales: torch.Tensor, line_ratio: float, surface_ratio: float) -> torch.Tensor:
    """Classify Gaussians from their sorted scales [N, 3] -> types [N] int64.

    Line when s_max / s_mid > line_ratio; surface when s_mid / s_min > surface_ratio and not
    a line; point otherwise.
    """
    s = scales.sort(dim=1, descending=True).values
    line = s[:, 0] / s[:, 1].clamp_min(1e-12) > line_ratio
    surf = (s[:, 1] / s[:, 2].clamp_min(1e-12) > surface_ratio) & ~line
    t = torch.full((scales.shape[0],), POINT, dtype=torch.int64, device=scales.device)
    t[line] = LINE
    t[surf] = SURFACE
    return t


def update_tss(model: GaussianModel, line_ratio: float, surface_ratio: float, tss_n: int,
               point_ratio: float = float('inf'), min_seen: int = 0,
               pair_ratio: float = float('inf')) -> int:
    """Reclassify Weak Gaussians, update their TSS and promote those reaching `tss_n`.

    Args:
        point_ratio: a point is promoted only if s_max / s_min is below this. Our addition:
            "point" is the catch-all class, so a Gaussian with both ratios just under the
            line/surface thresholds (s_max / s_min up to their product) would otherwise be
            forced isotropic; such ones stay Weak (their TSS keeps counting).
        min_seen: only Gaussians rendered in at least this many training iterations since
            the last classification take part (our addition): a Gaussian seeded isotropic
            and not optimised yet would otherwise "keep" its point type and be frozen
            before it ever adapted. The others keep type and TSS. `seen` is reset after.
        pair_ratio: a line is promoted only if s_mid / s_min, a surface only if
            s_max / s_mid is below this: eqs. 11-12 give a Stable line a round cross-section
            and a Stable surface equal in-plane scales ("the other two scales are close to
            each other"), so a flat ribbon or an oval would change shape visibly when
            promoted. Such ones stay Weak (TSS keeps counting) until they fit; with SSO
            the shape loss moves them there.

    Returns:
        The number of Gaussians promoted to Stable.
    """
    with torch.no_grad():
        weak = torch.nonzero((model.states == WEAK) & (model.seen >= min_seen))[:, 0]
        model.seen.zero_()
        if weak.numel() == 0:
            return 0
        scales = model.effective_scales()[weak]
        new_t = classify(scales, line_ratio, surface_ratio)
        same = new_t == model.types[weak]
        model.tss[weak] = torch.where(same, model.tss[weak] + 1, torch.zeros_like(new_t))
        model.types[weak] = new_t
        ok = model.tss[weak] >= tss_n
        srt = scales.sort(dim=1, descending=True).values
        ok &= (new_t != POINT) | (srt[:, 0] / srt[:, 2] < point_ratio)
        ok &= (new_t != LINE) | (srt[:, 1] / srt[:, 2] < pair_ratio)
        ok &= (new_t != SURFACE) | (srt[:, 0] / srt[:, 1] < pair_ratio)
        ready = weak[ok]
        model.promote(ready)
        return int(ready.numel())


def _weak_children(rows: dict, means: torch.Tensor, scales: torch.Tensor,
                   quats: torch.Tensor | None = None) -> dict:
    """Turn copied parent rows into Weak children with the given means and scales."""
    out = dict(rows)
    out['means'] = means
    out['log_scales'] = log_scales_for(scales)
    if quats is not None:
        out['quats'] = quats
    out['states'] = torch.full_like(rows['states'], WEAK)
    out['tss'] = torch.zeros_like(rows['tss'])
    out['ratio_n'] = torch.ones_like(rows['ratio_n'])
    out['seen'] = torch.zeros_like(rows['seen'])
    return out


def _repeat_rows(rows: dict, k: int) -> dict:
    return {n: v.repeat_interleave(k, dim=0) for n, v in rows.items()}


def _cat_rows(parts: list[dict]) -> dict | None:
    parts = [p for p in parts if p is not None and p['means'].shape[0] > 0]
    if not parts:
        return None
    return {n: torch.cat([p[n] for p in parts], 0) for n in parts[0]}


@torch.no_grad()
def clone_rows(model: GaussianModel, idx: torch.Tensor) -> dict:
    """Copies of Gaussians `idx`: same type and place, Weak, scales as rendered now."""
    rows = model.rows(idx)
    return _weak_children(rows, rows['means'], model.effective_scales()[idx])


@torch.no_grad()
def split_standard_rows(model: GaussianModel, idx: torch.Tensor,
                        generator: torch.Generator | None = None) -> dict:
    """3DGS split: 2 Weak children sampled from each parent's Gaussian, scales / 1.6."""
    rows = _repeat_rows(model.rows(idx), 2)
    s = model.effective_scales()[idx].repeat_interleave(2, 0)
    R = model.rotations()[idx].repeat_interleave(2, 0)
    z = torch.randn(s.shape, generator=generator, device=s.device) * s
    means = rows['means'] + (R @ z[:, :, None])[:, :, 0]
    return _weak_children(rows, means, s / 1.6)


@torch.no_grad()
def split_line_rows(model: GaussianModel, idx: torch.Tensor, phi: float) -> dict:
    """Split Stable lines `idx` into 2 Weak lines at mu -+ phi u / 2 (eq. 13)."""
    rows = model.rows(idx)
    s = model.effective_scales()[idx]
    u = model.rotations()[idx][:, :, 0] * s[:, :1]
    means = torch.cat([rows['means'] - 0.5 * phi * u, rows['means'] + 0.5 * phi * u], 0)
    child_s = torch.cat([s[:, :1] / (1 + phi), s[:, 1:]], 1).repeat(2, 1)
    both = {n: v.repeat(2, *([1] * (v.dim() - 1))) for n, v in rows.items()}
    return _weak_children(both, means, child_s)


@torch.no_grad()
def split_surface_rows(model: GaussianModel, idx: torch.Tensor, phi: float) -> dict:
    """Split Stable surfaces `idx` into 3 Weak surfaces on an in-plane triangle."""
    rows = model.rows(idx)
    s = model.effective_scales()[idx]
    R = model.rotations()[idx]
    a = s[:, 1:2]
    parts_means = []
    for t in (math.pi / 2, math.pi / 2 + 2 * math.pi / 3, math.pi / 2 + 4 * math.pi / 3):
        v = 0.5 * a * (math.cos(t) * R[:, :, 1] + math.sin(t) * R[:, :, 2])
        parts_means.append(rows['means'] + phi * v)
    means = torch.cat(parts_means, 0)
    child_s = torch.cat([s[:, :1], s[:, 1:] / (1 + phi)], 1).repeat(3, 1)
    three = {n: v.repeat(3, *([1] * (v.dim() - 1))) for n, v in rows.items()}
    return _weak_children(three, means, child_s)


def _groups(keys: torch.Tensor, size: int) -> torch.Tensor:
    """Return [G, size] indices of disjoint runs of `size` members sharing a key."""
    if keys.numel() < size:
        return torch.zeros(0, size, dtype=torch.int64, device=keys.device)
    order = torch.argsort(keys, stable=True)
    k = keys[order]
    start = torch.ones_like(k, dtype=torch.bool)
    start[1:] = k[1:] != k[:-1]
    gid = torch.cumsum(start.long(), 0) - 1
    first = torch.nonzero(start)[:, 0]
    pos = torch.arange(k.numel(), device=k.device) - first[gid]
    lead = torch.nonzero((pos % size == 0))[:, 0]
    lead = lead[lead + size - 1 < k.numel()]
    ok = k[lead + size - 1] == k[lead]
    lead = lead[ok]
    return order[lead[:, None] + torch.arange(size, device=k.device)[None]]


def _voxel_keys(p: torch.Tensor, cell: float) -> torch.Tensor:
    v = torch.floor(p / cell).long()
    return (v[:, 0] * 73856093) ^ (v[:, 1] * 19349663) ^ (v[:, 2] * 83492791)


@torch.no_grad()
def merge_groups(model: GaussianModel, gtype: int, cell: float, max_scale: float,
                 max_merges: int, cos_min: float = math.cos(math.radians(20))):
    """Merge small neighbouring Stable lines (pairs) or surfaces (triples) in voxel cells.

    Line pairs: the new dominant scale is the distance between their centres (at least the
    larger member's, so coincident pairs do not collapse). Surface triples: the in-plane
    scale is the mean pairwise centre distance (at least the members' mean). Everything
    else is the members' mean; the result is Stable of the same type.

    Returns:
        (member indices [G, k] to remove, rows of the merged Gaussians) or (None, None).
    """
    size = 2 if gtype == LINE else 3
    s = model.effective_scales()
    dom = s[:, 0] if gtype == LINE else s[:, 1]
    cand = torch.nonzero((model.states == STABLE) & (model.types == gtype)
                         & (dom < max_scale))[:, 0]
    if cand.numel() < size:
        return None, None
    g = cand[_groups(_voxel_keys(model.means.detach()[cand], cell), size)]
    u = model.rotations()[:, :, 0]
    aligned = torch.ones(g.shape[0], dtype=torch.bool, device=g.device)
    for j in range(1, size):
        aligned &= (u[g[:, 0]] * u[g[:, j]]).sum(1).abs() > cos_min
    g = g[aligned][:max_merges]
    if g.shape[0] == 0:
        return None, None
    rows = model.rows(g.reshape(-1))
    k = g.shape[0]
    mean = {n: v.reshape(k, size, *v.shape[1:]).float().mean(1) for n, v in rows.items()
            if n not in ('quats', 'types', 'states', 'tss', 'anchor')}
    q = rows['quats'].reshape(k, size, 4)
    sign = torch.sign((q * q[:, :1]).sum(-1, keepdim=True))
    sign[sign == 0] = 1
    quats = unit_quat((q * sign).mean(1))
    mu = model.means.detach()[g]
    d = [(mu[:, i] - mu[:, j]).norm(dim=1) for i in range(size) for j in range(i + 1, size)]
    sm = s[g]
    if gtype == LINE:
        s_dir = torch.maximum(d[0], sm[:, :, 0].max(1).values)
        thin = sm[:, :, 1].mean(1)
        n = s_dir / thin
    else:
        s_dir = sm[:, :, 0].mean(1)
        in_plane = torch.maximum(torch.stack(d, 1).mean(1), sm[:, :, 1].mean(1))
        n = in_plane / s_dir
    log_scales = torch.zeros(k, 3, device=s.device)
    log_scales[:, 0] = torch.log(s_dir)
    merged = {'means': mean['means'], 'quats': quats, 'log_scales': log_scales,
              'opacity_logits': mean['opacity_logits'], 'sh_dc': mean['sh_dc'],
              'sh_rest': mean['sh_rest'],
              'types': torch.full((k,), gtype, dtype=torch.int64, device=s.device),
              'states': torch.full((k,), STABLE, dtype=torch.int64, device=s.device),
              'tss': rows['tss'].reshape(k, size)[:, 0],
              'ratio_n': n.clamp_min(1.0),
              'seen': torch.zeros(k, dtype=torch.int64, device=s.device),
              'anchor': rows['anchor'].reshape(k, size)[:, 0],
              'filter_var': mean['filter_var']}
    return g, merged


def unit_quat(q: torch.Tensor) -> torch.Tensor:
    """Normalise quaternions [N, 4]."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def align_axis_quats(direction: torch.Tensor) -> torch.Tensor:
    """Return quaternions [N, 4] whose local x axis is `direction` [N, 3]."""
    x = unit(direction)
    helper = torch.zeros_like(x)
    helper[:, 2] = 1
    near = x[:, 2].abs() > 0.9
    helper[near] = torch.tensor([0.0, 1.0, 0.0], device=x.device)
    y = unit(torch.cross(helper, x, dim=1))
    z = torch.cross(x, y, dim=1)
    return matrix_to_quat(torch.stack([x, y, z], dim=2))


@dataclass
class DefaultStrategy:
    """Plain 3DGS density control: clone small / split large high-gradient ones, prune."""

    densify_interval: int = 100          # iterations between density-control steps
    densify_start: int = 50              # first iteration with density control
    grad_threshold: float = 0.0005       # mean view-space gradient (NDC units) to densify
    percent_dense: float = 0.01          # clone below / split above this times scene extent
    prune_opacity: float = 0.005         # prune below this opacity
    prune_scale: float = 0.5             # prune larger than this times scene extent
    max_gaussians: int = 200000          # never grow beyond this
    seed: int = 0                        # seed of the split sampling
    densify_until: int = 0               # no density control after this iteration (0: never stop)
    # Set while the map settles (`Mapper.settled`): no density control and no conversion,
    # whatever the iteration, as in 3DGS's last iterations.
    frozen: bool = False

    def initialize_state(self, scene_extent: float = 1.0) -> dict:
        """Return the running state: gradient accumulators and the scene extent."""
        g = torch.Generator()
        g.manual_seed(self.seed)
        return {'grad2d': None, 'count': None, 'scene_extent': float(scene_extent),
                'generator': g, 'n_clone': 0, 'n_split': 0, 'n_prune': 0, 'n_merge': 0,
                'n_promoted': 0,
                # Of n_split / n_merge: the typed ones (eq. 13 along a Stable line's axis,
                # in a Stable surface's plane; line pairs, surface triples merged).
                'n_split_line': 0, 'n_split_surface': 0, 'n_merge_line': 0,
                'n_merge_surface': 0}

    def step_pre_backward(self, model: GaussianModel, info, state: dict, step: int) -> None:
        """Keep the gradient of the projected means for the densification statistics."""
        if info.means2d.requires_grad and not info.means2d.is_leaf:
            info.means2d.retain_grad()

    def step_post_backward(self, model: GaussianModel, info, state: dict, step: int) -> None:
        """Accumulate gradient statistics and run density control at its interval."""
        self._accumulate(model, info, state)
        if (step >= self.densify_start and step % self.densify_interval == 0
                and self.editing(step)):
            self.densify(model, state)

    def editing(self, step: int) -> bool:
        """Return whether density control (and conversion) may still edit the map at step."""
        return not self.frozen and (self.densify_until <= 0 or step <= self.densify_until)

    def _accumulate(self, model: GaussianModel, info, state: dict) -> None:
        n = len(model)
        for key in ('grad2d', 'count'):
            acc = state[key]
            if acc is None or acc.shape[0] != n:
                fresh = torch.zeros(n, device=model.device)
                if acc is not None:
                    m = min(n, acc.shape[0])
                    fresh[:m] = acc[:m]
                state[key] = fresh
        grad = info.means2d.grad
        if grad is None or grad.shape[0] != n:
            return
        h, w = info.alpha.shape[:2]
        g = grad.detach().clone()
        g[:, 0] *= w / 2.0
        g[:, 1] *= h / 2.0
        vis = info.radii > 0 if info.radii is not None else torch.ones(n, dtype=torch.bool)
        vis = vis.reshape(n)
        model.seen[vis] += 1
        state['grad2d'][vis] += g[vis].norm(dim=1)
        state['count'][vis] += 1

    @torch.no_grad()
    def densify(self, model: GaussianModel, state: dict) -> None:
        """Clone, split and prune once; reset the gradient statistics."""
        if state['grad2d'] is not None and state['grad2d'].shape[0] == len(model):
            avg = state['grad2d'] / state['count'].clamp_min(1)
            self.clone_and_split(model, state, avg)
        self.prune(model, state)
        state['grad2d'] = None
        state['count'] = None

    def split_rows(self, model: GaussianModel, idx: torch.Tensor, state: dict) -> dict:
        """Children of the Gaussians to split (standard 3DGS)."""
        return split_standard_rows(model, idx, state['generator'])

    def clone_and_split(self, model: GaussianModel, state: dict, avg: torch.Tensor) -> None:
        """Clone small and split large Gaussians whose mean gradient is high."""
        budget = self.max_gaussians - len(model)
        if budget <= 0:
            return
        high = avg > self.grad_threshold
        big = model.effective_scales().max(1).values > self.percent_dense * state['scene_extent']
        clone_idx = torch.nonzero(high & ~big)[:, 0]
        split_idx = torch.nonzero(high & big)[:, 0]
        # Keep the highest-gradient candidates when the cap binds (a split adds up to 2).
        clone_idx = clone_idx[avg[clone_idx].argsort(descending=True)][:budget]
        split_idx = split_idx[avg[split_idx].argsort(descending=True)][
            :max(0, (budget - clone_idx.numel()) // 2)]
        new = _cat_rows([clone_rows(model, clone_idx) if clone_idx.numel() else None,
                         self.split_rows(model, split_idx, state) if split_idx.numel()
                         else None])
        if split_idx.numel():
            mask = torch.zeros(len(model), dtype=torch.bool, device=model.device)
            mask[split_idx] = True
            model.remove(mask)
        if new is not None:
            model.append(new)
        state['n_clone'] += int(clone_idx.numel())
        state['n_split'] += int(split_idx.numel())

    def prune(self, model: GaussianModel, state: dict) -> None:
        """Remove nearly transparent and oversized Gaussians."""
        if len(model) == 0:
            return
        bad = model.opacities() < self.prune_opacity
        bad |= model.effective_scales().max(1).values > self.prune_scale * state['scene_extent']
        state['n_prune'] += int(bad.sum())
        model.remove(bad)


@dataclass
class MultiMetaStrategy(DefaultStrategy):
    """Multi-Meta evolution: DefaultStrategy plus TSS conversion, typed split and merge."""

    conversion_interval: int = 100       # iterations between reclassifications
    tss_n: int = 2                       # promote at TSS = n
    line_ratio: float = 3.0              # line when s_max / s_mid > this
    surface_ratio: float = 3.0           # surface when s_mid / s_min > this
    point_ratio: float = 1.5             # promote a point only if s_max / s_min is below this
    tss_min_seen: int = 10               # renders since the last classification to take part
    pair_ratio: float = float('inf')     # line / surface promoted only if its pair ratio < this
    split_phi: float = 1.0               # phi of eq. 13
    merge_distance: float = 0.02         # voxel size of the merge neighbourhood (metres)
    merge_scale: float = 0.01            # merge only Stable ones with dominant scale below
    max_merges: int = 2000               # merges per density step at most

    def step_post_backward(self, model: GaussianModel, info, state: dict, step: int) -> None:
        """Accumulate, densify at its interval, reclassify at the conversion interval."""
        super().step_post_backward(model, info, state, step)
        if step > 0 and step % self.conversion_interval == 0 and self.editing(step):
            state['n_promoted'] += update_tss(model, self.line_ratio, self.surface_ratio,
                                              self.tss_n, self.point_ratio, self.tss_min_seen,
                                              self.pair_ratio)

    def split_rows(self, model: GaussianModel, idx: torch.Tensor, state: dict) -> dict:
        """Stable lines split along u, Stable surfaces in plane, the rest as 3DGS."""
        stable = model.states[idx] == STABLE
        t = model.types[idx]
        lines = idx[stable & (t == LINE)]
        surfs = idx[stable & (t == SURFACE)]
        rest = idx[~(stable & ((t == LINE) | (t == SURFACE)))]
        state['n_split_line'] += int(lines.numel())
        state['n_split_surface'] += int(surfs.numel())
        return _cat_rows([
            split_line_rows(model, lines, self.split_phi) if lines.numel() else None,
            split_surface_rows(model, surfs, self.split_phi) if surfs.numel() else None,
            split_standard_rows(model, rest, state['generator']) if rest.numel() else None])

    @torch.no_grad()
    def densify(self, model: GaussianModel, state: dict) -> None:
        """Clone, split, prune, then merge small neighbouring Stable lines and surfaces."""
        super().densify(model, state)
        self.merge(model, state)

    @torch.no_grad()
    def merge(self, model: GaussianModel, state: dict) -> None:
        """Merge line pairs and surface triples (bounded by `max_merges`)."""
        for gtype in (LINE, SURFACE):
            groups, merged = merge_groups(model, gtype, self.merge_distance, self.merge_scale,
                                          self.max_merges)
            if groups is None:
                continue
            mask = torch.zeros(len(model), dtype=torch.bool, device=model.device)
            mask[groups.reshape(-1)] = True
            model.remove(mask)
            model.append(merged)
            state['n_merge'] += int(groups.shape[0])
            state['n_merge_line' if gtype == LINE else 'n_merge_surface'] += int(groups.shape[0])


def strategy_from_config(cfg) -> DefaultStrategy:
    """Build the strategy a `MapperConfig` asks for (MMGE on: Multi-Meta, off: 3DGS)."""
    common = dict(densify_interval=cfg.densify_interval, densify_start=cfg.densify_start,
                  grad_threshold=cfg.densify_grad_threshold, percent_dense=cfg.percent_dense,
                  prune_opacity=cfg.prune_opacity, prune_scale=cfg.prune_scale,
                  max_gaussians=cfg.max_gaussians, seed=cfg.seed,
                  densify_until=cfg.densify_until)
    if not cfg.use_multimeta:
        return DefaultStrategy(**common)
    return MultiMetaStrategy(conversion_interval=cfg.conversion_interval, tss_n=cfg.tss_n,
                             line_ratio=cfg.line_ratio, surface_ratio=cfg.surface_ratio,
                             point_ratio=cfg.point_ratio, tss_min_seen=cfg.tss_min_seen,
                             pair_ratio=cfg.pair_ratio,
                             split_phi=cfg.split_phi, merge_distance=cfg.merge_distance,
                             merge_scale=cfg.merge_scale, max_merges=cfg.max_merges, **common)

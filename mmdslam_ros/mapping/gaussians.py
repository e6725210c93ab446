"""Multi-Meta Gaussians: Weak and Stable Point / Line / Surface (§III-B1, eqs. 9-12).

Parameterisation (the choice the design asks to document): one raw log-scale tensor
`log_scales [N, 3]` is the only scale parameter, and `effective_scales()` derives the
[N, 3] scales the rasteriser sees from its free entries:

- Weak: all three entries are free, scales = exp(log_scales) (eq. 9).
- Stable Point: only entry 0 is free, scales = [s, s, s] (isotropic, eq. 10).
- Stable Line: only entry 0 is free, scales = [s, s/n, s/n] along local axes (eq. 11); the
  local x axis (first column of the rotation) is the dominant direction u.
- Stable Surface: only entry 0 is free, scales = [s, s*n, s*n] (eq. 12); local x is the
  normal (the smallest-scale axis).

n is a fixed per-Gaussian ratio measured at promotion (not learnt): a Stable Gaussian then
has exactly one scale degree of freedom, its shape ratio is frozen with its type, and the
shape loss (which only sees ratios) acts on Weak line/surface-typed ones. Entries 1-2 of a
Stable row are never read, so their gradient is exactly zero; their Adam moments are
zeroed at promotion, so Adam never moves them either. `free_parameter_count()` counts what
the optimiser can actually change.

Parameters live in a dict of leaf tensors, one Adam parameter group each (named); the
edit helpers (`append`, `keep`) rebuild the tensors and carry the matching rows of Adam's
`exp_avg` / `exp_avg_sq` along, zero rows for new Gaussians, as gsplat's strategy ops do.
"""
from __future__ import annotations

import torch

from mmdslam_ros.mapping.raster_torch import quat_to_rotmat

POINT, LINE, SURFACE = 0, 1, 2
WEAK, STABLE = 0, 1
TYPE_NAMES = ('point', 'line', 'surface')
STATE_NAMES = ('weak', 'stable')
SH_C0 = 0.28209479177387814
# The rasteriser's conversion is the one source of truth for quaternion -> rotation.
quat_to_matrix = quat_to_rotmat

PARAM_NAMES = ('means', 'quats', 'log_scales', 'opacity_logits', 'sh_dc', 'sh_rest')
BUFFER_NAMES = ('types', 'states', 'tss', 'ratio_n', 'seen', 'anchor', 'filter_var')
NO_ANCHOR = -1


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Convert rotation matrices [N, 3, 3] to unit quaternions [N, 4] (w, x, y, z), w >= 0."""
    m = R.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # Shepperd: pick the largest of 4w^2, 4x^2, 4y^2, 4z^2 to divide by, for stability.
    cand = torch.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], dim=1)
    k = cand.argmax(dim=1)
    q = torch.zeros(m.shape[0], 4, dtype=R.dtype, device=R.device)
    for case in range(4):
        sel = k == case
        if not sel.any():
            continue
        a = m[sel]
        if case == 0:
            s = torch.sqrt((1 + tr[sel]).clamp_min(1e-12)) * 2
            q[sel] = torch.stack([0.25 * s, (a[:, 2, 1] - a[:, 1, 2]) / s,
                                  (a[:, 0, 2] - a[:, 2, 0]) / s, (a[:, 1, 0] - a[:, 0, 1]) / s], 1)
        elif case == 1:
            s = torch.sqrt((1 + a[:, 0, 0] - a[:, 1, 1] - a[:, 2, 2]).clamp_min(1e-12)) * 2
            q[sel] = torch.stack([(a[:, 2, 1] - a[:, 1, 2]) / s, 0.25 * s,
                                  (a[:, 0, 1] + a[:, 1, 0]) / s, (a[:, 0, 2] + a[:, 2, 0]) / s], 1)
        elif case == 2:
            s = torch.sqrt((1 + a[:, 1, 1] - a[:, 0, 0] - a[:, 2, 2]).clamp_min(1e-12)) * 2
            q[sel] = torch.stack([(a[:, 0, 2] - a[:, 2, 0]) / s, (a[:, 0, 1] + a[:, 1, 0]) / s,
                                  0.25 * s, (a[:, 1, 2] + a[:, 2, 1]) / s], 1)
        else:
            s = torch.sqrt((1 + a[:, 2, 2] - a[:, 0, 0] - a[:, 1, 1]).clamp_min(1e-12)) * 2
            q[sel] = torch.stack([(a[:, 1, 0] - a[:, 0, 1]) / s, (a[:, 0, 2] + a[:, 2, 0]) / s,
                                  (a[:, 1, 2] + a[:, 2, 1]) / s, 0.25 * s], 1)
    q = torch.where(q[:, :1] < 0, -q, q)
    return q / q.norm(dim=1, keepdim=True)


def rgb_to_sh_dc(rgb: torch.Tensor) -> torch.Tensor:
    """Convert colours in [0, 1] [N, 3] to SH DC coefficients [N, 3] (3DGS convention)."""
    return (rgb - 0.5) / SH_C0


def inverse_sigmoid(p: torch.Tensor) -> torch.Tensor:
    """Return logit(p) for p in (0, 1)."""
    p = p.clamp(1e-6, 1 - 1e-6)
    return torch.log(p / (1 - p))


class GaussianModel:
    """A set of Multi-Meta Gaussians with their Adam optimiser.

    Attributes:
        params: name -> leaf tensor with requires_grad: means [N, 3], quats [N, 4] (w, x, y,
            z), log_scales [N, 3], opacity_logits [N], sh_dc [N, 3], sh_rest [N, K-1, 3].
        types: [N] int64 (0 point, 1 line, 2 surface), the latest classification.
        states: [N] int64 (0 weak, 1 stable).
        tss: [N] int64 Type Stability Score.
        ratio_n: [N] float n of eqs. 11-12, fixed at promotion (1 for Weak and Points).
        seen: [N] int64 training renders that saw it since the last classification.
        anchor: [N] int64 id of the keyframe whose insertion seeded it (children of a
            clone, split or merge keep their parent's), NO_ANCHOR for a loaded map; a
            pose correction of that keyframe moves it rigidly (`transform_anchored`).
        filter_var: [N] float world variance the 3D low-pass filter adds to each squared
            scale when rendering (`render_scales`, mapping/filter3d.py); 0 = none.
    """

    def __init__(self, sh_degree: int = 0, device: str | torch.device = 'cpu'):
        self.sh_degree = int(sh_degree)
        self.device = torch.device(device)
        k = (self.sh_degree + 1) ** 2
        zeros = {'means': (0, 3), 'quats': (0, 4), 'log_scales': (0, 3),
                 'opacity_logits': (0,), 'sh_dc': (0, 3), 'sh_rest': (0, k - 1, 3)}
        self.params = {n: torch.zeros(s, device=self.device).requires_grad_(True)
                       for n, s in zeros.items()}
        self.types = torch.zeros(0, dtype=torch.int64, device=self.device)
        self.states = torch.zeros(0, dtype=torch.int64, device=self.device)
        self.tss = torch.zeros(0, dtype=torch.int64, device=self.device)
        self.ratio_n = torch.ones(0, device=self.device)
        self.seen = torch.zeros(0, dtype=torch.int64, device=self.device)
        self.anchor = torch.zeros(0, dtype=torch.int64, device=self.device)
        self.filter_var = torch.zeros(0, device=self.device)
        self.optimizer: torch.optim.Adam | None = None
        # Bumped by every edit that can reorder rows, so per-row caches know to refresh.
        self.version = 0

    # ----- construction ---------------------------------------------------------------
    @staticmethod
    def new_rows(means: torch.Tensor, scales: torch.Tensor, colors: torch.Tensor,
                 opacity: float | torch.Tensor = 0.5, quats: torch.Tensor | None = None,
                 sh_degree: int = 0, types: torch.Tensor | None = None,
                 anchor: int = NO_ANCHOR) -> dict:
        """Build the rows of fresh Weak Gaussians.

        Args:
            means: [N, 3] world positions.
            scales: [N, 3] or [N] linear scales.
            colors: [N, 3] RGB in [0, 1].
            opacity: initial opacity (scalar or [N]).
            quats: [N, 4] (w, x, y, z), identity if None.
            sh_degree: SH degree of the model the rows go into.
            types: [N] int64 initial types (point if None).
            anchor: id of the keyframe that seeds them.
        """
        n, dev = means.shape[0], means.device
        scales = scales if scales.dim() == 2 else scales[:, None].expand(-1, 3)
        if quats is None:
            quats = torch.zeros(n, 4, device=dev)
            quats[:, 0] = 1
        op = torch.as_tensor(opacity, dtype=torch.float32, device=dev).expand(n)
        k = (sh_degree + 1) ** 2
        return {
            'means': means.float(), 'quats': quats.float(),
            'log_scales': torch.log(scales.float().clamp_min(1e-7)),
            'opacity_logits': inverse_sigmoid(op.float()), 'sh_dc': rgb_to_sh_dc(colors.float()),
            'sh_rest': torch.zeros(n, k - 1, 3, device=dev),
            'types': (torch.zeros(n, dtype=torch.int64, device=dev) if types is None
                      else types.to(dev, torch.int64)),
            'states': torch.zeros(n, dtype=torch.int64, device=dev),
            'tss': torch.zeros(n, dtype=torch.int64, device=dev),
            'ratio_n': torch.ones(n, device=dev),
            'seen': torch.zeros(n, dtype=torch.int64, device=dev),
            'anchor': torch.full((n,), int(anchor), dtype=torch.int64, device=dev),
            'filter_var': torch.zeros(n, device=dev),
        }

    def create_optimizer(self, lrs: dict[str, float]) -> torch.optim.Adam:
        """Create Adam with one named parameter group per parameter tensor."""
        groups = [{'params': [self.params[n]], 'lr': float(lrs[n]), 'name': n}
                  for n in PARAM_NAMES]
        self.optimizer = torch.optim.Adam(groups, eps=1e-15)
        return self.optimizer

    # ----- derived quantities ---------------------------------------------------------
    def __len__(self) -> int:
        return self.params['means'].shape[0]

    @property
    def means(self) -> torch.Tensor:
        """Centres [N, 3]."""
        return self.params['means']

    def rotations(self) -> torch.Tensor:
        """Rotation matrices [N, 3, 3]; column i is local axis i in world."""
        return quat_to_matrix(self.params['quats'])

    def effective_scales(self, idx: torch.Tensor | None = None) -> torch.Tensor:
        """Build the linear scales [N, 3] (rows `idx` only, if given) from the free
        parameters (eqs. 9-12)."""
        rows = slice(None) if idx is None else idx
        s = torch.exp(self.params['log_scales'][rows])
        s0 = s[:, :1]
        n = self.ratio_n[rows][:, None]
        t = self.types[rows][:, None]
        stable_s = torch.where(t == LINE, torch.cat([s0, s0 / n, s0 / n], 1),
                               torch.where(t == SURFACE, torch.cat([s0, s0 * n, s0 * n], 1),
                                           s0.expand(-1, 3)))
        return torch.where(self.states[rows][:, None] == STABLE, stable_s, s)

    def render_scales(self) -> torch.Tensor:
        """The scales [N, 3] the rasteriser draws: `effective_scales` through the 3D
        low-pass filter, sqrt(s^2 + filter_var)."""
        s = self.effective_scales()
        if not bool((self.filter_var > 0).any()):
            return s
        return torch.sqrt(s * s + self.filter_var[:, None])

    def opacities(self) -> torch.Tensor:
        """Opacities [N] in (0, 1)."""
        return torch.sigmoid(self.params['opacity_logits'])

    def render_colors(self) -> torch.Tensor:
        """Return RGB [N, 3] for degree 0, else SH coefficients [N, K, 3]."""
        if self.sh_degree == 0:
            return (SH_C0 * self.params['sh_dc'] + 0.5).clamp_min(0.0)
        return torch.cat([self.params['sh_dc'][:, None], self.params['sh_rest']], dim=1)

    def dominant_axes(self, idx: torch.Tensor | None = None) -> torch.Tensor:
        """Return unit dominant directions [N, 3] (rows `idx` only, if given; line: longest
        axis, surface: normal).

        Stable ones use local x (set at promotion); Weak ones the axis of their largest
        (line, point) or smallest (surface) current scale. Differentiable in the rotation.
        """
        rows = slice(None) if idx is None else idx
        R = quat_to_matrix(self.params['quats'][rows])
        with torch.no_grad():
            s = self.effective_scales(idx)
            types = self.types[rows]
            axis = torch.where(types == SURFACE, s.argmin(1), s.argmax(1))
            axis = torch.where(self.states[rows] == STABLE, torch.zeros_like(axis), axis)
        return R.gather(2, axis[:, None, None].expand(-1, 3, 1))[:, :, 0]

    def free_mask(self) -> torch.Tensor:
        """Return [N, 3] bool: which log-scale entries the optimiser may change."""
        mask = torch.ones(len(self), 3, dtype=torch.bool, device=self.device)
        mask[self.states == STABLE, 1:] = False
        return mask

    def free_parameter_count(self) -> int:
        """Count the trainable numbers (stable scale constraints removed)."""
        per_row = sum(p[0].numel() for n, p in self.params.items()
                      if n != 'log_scales' and len(self) > 0)
        return per_row * len(self) + int(self.free_mask().sum())

    def counts(self) -> dict[str, int]:
        """Return the number of Gaussians per `<state>_<type>`."""
        out = {}
        for si, sn in enumerate(STATE_NAMES):
            for ti, tn in enumerate(TYPE_NAMES):
                out[f'{sn}_{tn}'] = int(((self.states == si) & (self.types == ti)).sum())
        return out

    def rows(self, idx: torch.Tensor) -> dict:
        """Return detached copies of the rows `idx` (params and buffers)."""
        out = {n: p.detach()[idx].clone() for n, p in self.params.items()}
        out.update({n: getattr(self, n)[idx].clone() for n in BUFFER_NAMES})
        return out

    # ----- edits that keep Adam consistent ---------------------------------------------
    def _replace(self, fn_param, fn_state) -> None:
        """Rebuild each parameter with fn_param(name, old) and its Adam moments with fn_state."""
        opt = self.optimizer
        self.version += 1
        for name in PARAM_NAMES:
            old = self.params[name]
            new = fn_param(name, old.detach()).contiguous().requires_grad_(True)
            self.params[name] = new
            if opt is None:
                continue
            group = next(g for g in opt.param_groups if g['name'] == name)
            state = opt.state.pop(old, None)
            group['params'] = [new]
            if state:
                for key in ('exp_avg', 'exp_avg_sq'):
                    state[key] = fn_state(name, state[key])
                opt.state[new] = state

    def append(self, rows: dict) -> None:
        """Append Gaussians (a dict as `new_rows` builds); their Adam moments start at 0."""
        if rows['means'].shape[0] == 0:
            return
        self._replace(lambda n, p: torch.cat([p, rows[n].to(p)], 0),
                      lambda n, m: torch.cat([m, torch.zeros_like(rows[n], dtype=m.dtype)], 0))
        for n in BUFFER_NAMES:
            setattr(self, n, torch.cat([getattr(self, n), rows[n].to(getattr(self, n))], 0))

    def keep(self, mask: torch.Tensor) -> None:
        """Keep only Gaussians where mask [N] bool is True (rows and Adam moments)."""
        if bool(mask.all()):
            return
        self._replace(lambda n, p: p[mask], lambda n, m: m[mask])
        for n in BUFFER_NAMES:
            setattr(self, n, getattr(self, n)[mask])

    def remove(self, mask: torch.Tensor) -> None:
        """Remove Gaussians where mask [N] bool is True."""
        self.keep(~mask)

    def reset_adam_rows(self, idx: torch.Tensor, names=PARAM_NAMES) -> None:
        """Zero the Adam moments of rows `idx` for the given parameters."""
        if self.optimizer is None:
            return
        for name in names:
            st = self.optimizer.state.get(self.params[name])
            if st:
                st['exp_avg'][idx] = 0
                st['exp_avg_sq'][idx] = 0

    @torch.no_grad()
    def set_rows(self, idx: torch.Tensor, name: str, values: torch.Tensor) -> None:
        """Overwrite parameter rows in place (the tensor object, hence Adam state, stays)."""
        self.params[name][idx] = values.to(self.params[name])

    @torch.no_grad()
    def transform_anchored(self, deltas: dict[int, torch.Tensor]) -> int:
        """Move the Gaussians of each keyframe id in `deltas` by its rigid correction
        [4, 4] (world to world): centres and rotations; scales, colours and Adam state
        stay. One pass over the rows for all keyframes. Return how many moved."""
        if not deltas or len(self) == 0:
            return 0
        ids = torch.tensor(sorted(deltas), dtype=torch.int64, device=self.device)
        D = torch.stack([deltas[int(i)] for i in ids]).to(self.params['means'])
        slot = torch.searchsorted(ids, self.anchor).clamp_max(len(ids) - 1)
        idx = torch.nonzero(ids[slot] == self.anchor)[:, 0]
        if idx.numel() == 0:
            return 0
        d = D[slot[idx]]
        R, t = d[:, :3, :3], d[:, :3, 3]
        self.set_rows(idx, 'means', (R @ self.params['means'][idx][:, :, None])[:, :, 0] + t)
        self.set_rows(idx, 'quats', matrix_to_quat(R @ quat_to_matrix(self.params['quats'][idx])))
        self.version += 1
        return int(idx.numel())

    @torch.no_grad()
    def promote(self, idx: torch.Tensor) -> None:
        """Promote Weak Gaussians `idx` to Stable with their current type (eqs. 10-12).

        The rotation's columns are cyclically permuted (keeps det = +1) so that the dominant
        axis (line: largest scale, surface: smallest scale) becomes local x; the dominant
        scale becomes the one free log-scale and n the fixed ratio of the other two.
        """
        if idx.numel() == 0:
            return
        s = self.effective_scales()[idx]
        R = self.rotations()[idx]
        t = self.types[idx]
        dom = torch.where(t == SURFACE, s.argmin(1), s.argmax(1))
        perm = torch.stack([dom, (dom + 1) % 3, (dom + 2) % 3], 1)
        s_p = s.gather(1, perm)
        R_p = R.gather(2, perm[:, None, :].expand(-1, 3, 3))
        other = torch.sqrt(s_p[:, 1] * s_p[:, 2])
        n = torch.ones_like(other)
        n = torch.where(t == LINE, s_p[:, 0] / other, n)
        n = torch.where(t == SURFACE, other / s_p[:, 0], n)
        s_dir = torch.where(t == POINT, s.prod(1) ** (1.0 / 3.0), s_p[:, 0])
        ls = torch.zeros_like(s)
        ls[:, 0] = torch.log(s_dir)
        self.set_rows(idx, 'log_scales', ls)
        self.set_rows(idx, 'quats', matrix_to_quat(R_p))
        self.ratio_n[idx] = n.clamp_min(1.0)
        self.states[idx] = STABLE
        self.version += 1
        self.reset_adam_rows(idx, ('log_scales', 'quats'))


def log_scales_for(scales: torch.Tensor) -> torch.Tensor:
    """Return log-scales [N, 3] of linear scales [N, 3] (Weak rows)."""
    return torch.log(scales.clamp_min(1e-7))


def unit(v: torch.Tensor) -> torch.Tensor:
    """Normalise vectors [..., 3]."""
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)

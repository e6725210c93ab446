"""Standard 3DGS PLY export and import, plus the Multi-Meta type and state (DESIGN §4).

Binary little-endian vertices with the properties every 3DGS viewer reads:
x y z nx ny nz f_dc_0..2 f_rest_0.. opacity (logit) scale_0..2 (log) rot_0..3 (w x y z),
and extra floats that viewers ignore: mm_type, mm_state, mm_tss, mm_n (the fixed ratio n
of Stable lines and surfaces). Scales are written as the effective (rendered) log-scales,
so the file looks right in any viewer; loading rebuilds the free parameters from them.
f_rest is channel-major (all R coefficients, then G, then B), as 3DGS writes it.

A mapper's map (`save_map` / `load_map`) also keeps, as header comments, the colour model
its keyframes were registered with and the keyframes' exposures, so a loaded map renders
through the same colour camera and exposures as before.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from mmdslam_ros.mapping.gaussians import LINE, NO_ANCHOR, STABLE, SURFACE, GaussianModel
from mmdslam_ros.registration import ColorModel

COLOR_MODEL_TAG = 'mmdslam_color_model'   # header comment: the map's colour camera
EXPOSURE_TAG = 'mmdslam_exposure'         # header comment: one keyframe's stamp, exposure

_TYPES = {'float': 'f4', 'float32': 'f4', 'double': 'f8', 'float64': 'f8', 'uchar': 'u1',
          'uint8': 'u1', 'char': 'i1', 'int8': 'i1', 'ushort': 'u2', 'uint16': 'u2',
          'short': 'i2', 'int16': 'i2', 'uint': 'u4', 'uint32': 'u4', 'int': 'i4', 'int32': 'i4'}
EXTRA = ('mm_type', 'mm_state', 'mm_tss', 'mm_n')


def property_names(sh_degree: int) -> list[str]:
    """Return the vertex property names for SH degree `sh_degree`."""
    k = (sh_degree + 1) ** 2
    return (['x', 'y', 'z', 'nx', 'ny', 'nz'] + [f'f_dc_{i}' for i in range(3)]
            + [f'f_rest_{i}' for i in range(3 * (k - 1))] + ['opacity']
            + [f'scale_{i}' for i in range(3)] + [f'rot_{i}' for i in range(4)] + list(EXTRA))


@torch.no_grad()
def save_ply(model: GaussianModel, path: str | Path, comments: tuple[str, ...] = ()) -> Path:
    """Write the model to a binary little-endian 3DGS PLY file; return the path.

    Args:
        comments: header comment lines (ASCII, one line each), e.g. sensor metadata.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = len(model)
    names = property_names(model.sh_degree)
    arr = np.zeros(n, dtype=[(name, '<f4') for name in names])
    p = {k: v.detach().cpu() for k, v in model.params.items()}
    means = p['means'].numpy()
    for i, c in enumerate('xyz'):
        arr[c] = means[:, i]
    for i in range(3):
        arr[f'f_dc_{i}'] = p['sh_dc'][:, i].numpy()
    rest = p['sh_rest'].transpose(1, 2).reshape(n, -1).numpy()
    for i in range(rest.shape[1]):
        arr[f'f_rest_{i}'] = rest[:, i]
    arr['opacity'] = p['opacity_logits'].numpy()
    # The scales as rendered, the 3D filter baked in, so any 3DGS viewer draws what the
    # mapper does. A Stable row stays in its one-scale form: the filter keeps a line's
    # round cross-section and a surface's round disc, and n is re-read from the result.
    scales = model.render_scales().detach().cpu()
    log_s = torch.log(scales).numpy()
    ratio_n = model.ratio_n.detach().cpu().clone()
    if bool((model.filter_var > 0).any()):
        stable = (model.states == STABLE).cpu()
        line = stable & (model.types == LINE).cpu()
        surface = stable & (model.types == SURFACE).cpu()
        ratio_n[line] = scales[line, 0] / scales[line, 1]
        ratio_n[surface] = scales[surface, 1] / scales[surface, 0]
    q = p['quats'] / p['quats'].norm(dim=1, keepdim=True).clamp_min(1e-12)
    for i in range(3):
        arr[f'scale_{i}'] = log_s[:, i]
    for i in range(4):
        arr[f'rot_{i}'] = q[:, i].numpy()
    arr['mm_type'] = model.types.cpu().numpy()
    arr['mm_state'] = model.states.cpu().numpy()
    arr['mm_tss'] = model.tss.cpu().numpy()
    arr['mm_n'] = ratio_n.numpy()
    header = ['ply', 'format binary_little_endian 1.0']
    header += [f'comment {c}' for c in comments if c and '\n' not in c]
    header += [f'element vertex {n}']
    header += [f'property float {name}' for name in names] + ['end_header']
    write_atomic(path, (('\n'.join(header) + '\n').encode('ascii'), arr.tobytes()))
    return path


def write_atomic(path: Path, chunks) -> None:
    """Write `chunks` (bytes) to a temporary file beside `path`, then rename it over `path`.

    A process killed or failing mid-save (the mapper node's autosave, a full disk) leaves the
    previous file whole instead of a torn map; the rename is atomic on POSIX.
    """
    tmp = path.with_name(f'.{path.name}.{os.getpid()}.tmp')
    try:
        with open(tmp, 'wb') as f:
            for chunk in chunks:
                f.write(chunk)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def read_ply_vertices(path: str | Path) -> np.ndarray:
    """Read the vertex element of a binary little-endian PLY as a structured array.

    Raises:
        ValueError: naming the problem for a missing, truncated or unsupported file.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ValueError(f'{path}: cannot read PLY: {exc}') from None
    end = data.find(b'end_header')
    if not data.startswith(b'ply') or end < 0:
        raise ValueError(f'{path}: not a PLY file (no "ply" magic / end_header)')
    body = data.index(b'\n', end) + 1
    lines = data[:end].decode('ascii', errors='replace').splitlines()
    fmt, count, props, elem = None, None, [], None
    for line in lines:
        words = line.split()
        if not words:
            continue
        if words[0] == 'format':
            fmt = words[1]
        elif words[0] == 'element':
            elem = words[1]
            if elem == 'vertex':
                count = int(words[2])
            elif count is None:
                raise ValueError(f'{path}: element {elem!r} before vertex is not supported')
        elif words[0] == 'property' and elem == 'vertex':
            if words[1] == 'list':
                raise ValueError(f'{path}: list properties on vertices are not supported')
            if words[1] not in _TYPES:
                raise ValueError(f'{path}: unknown property type {words[1]!r}')
            props.append((words[2], '<' + _TYPES[words[1]]))
    if fmt != 'binary_little_endian':
        raise ValueError(f'{path}: PLY format {fmt!r} not supported '
                         '(binary_little_endian only)')
    if count is None:
        raise ValueError(f'{path}: no vertex element')
    dtype = np.dtype(props)
    need = count * dtype.itemsize
    if len(data) - body < need:
        raise ValueError(f'{path}: truncated: {count} vertices need {need} bytes, '
                         f'{len(data) - body} present')
    return np.frombuffer(data, dtype=dtype, count=count, offset=body)


def read_ply_comments(path: str | Path) -> list[str]:
    """Return the header comment lines of a PLY file (without the 'comment ' prefix)."""
    with open(path, 'rb') as f:
        head = f.read(65536)
    end = head.find(b'end_header')
    lines = head[:end if end >= 0 else len(head)].decode('ascii', errors='replace')
    return [line[8:].strip() for line in lines.splitlines() if line.startswith('comment ')]


def load_ply(path: str | Path, device: str | torch.device = 'cpu') -> GaussianModel:
    """Read a 3DGS PLY (ours or any standard one) into a new GaussianModel (no optimiser).

    Files without the mm_* properties load as Weak points.
    """
    v = read_ply_vertices(path)
    names = v.dtype.names
    missing = [n for n in ('x', 'y', 'z', 'f_dc_0', 'f_dc_1', 'f_dc_2', 'opacity', 'scale_0',
                           'scale_1', 'scale_2', 'rot_0', 'rot_1', 'rot_2', 'rot_3')
               if n not in names]
    if missing:
        raise ValueError(f'{path}: not a 3DGS PLY, missing properties {missing}')
    n_rest = sum(1 for n in names if n.startswith('f_rest_'))
    k = n_rest // 3 + 1
    degree = int(round(k ** 0.5)) - 1
    if (degree + 1) ** 2 != k or n_rest % 3:
        raise ValueError(f'{path}: {n_rest} f_rest properties match no SH degree')

    def col(*cols):
        return torch.from_numpy(np.stack([v[c].astype(np.float32) for c in cols], 1))

    n = len(v)
    model = GaussianModel(sh_degree=degree, device=device)
    log_s = col('scale_0', 'scale_1', 'scale_2')
    types = (torch.from_numpy(v['mm_type'].astype(np.int64)) if 'mm_type' in names
             else torch.zeros(n, dtype=torch.int64))
    states = (torch.from_numpy(v['mm_state'].astype(np.int64)) if 'mm_state' in names
              else torch.zeros(n, dtype=torch.int64))
    stable = states == STABLE
    log_s[stable, 1:] = 0.0   # never read: a Stable row's one free scale is entry 0
    rows = {
        'means': col('x', 'y', 'z'), 'quats': col('rot_0', 'rot_1', 'rot_2', 'rot_3'),
        'log_scales': log_s, 'opacity_logits': col('opacity')[:, 0],
        'sh_dc': col('f_dc_0', 'f_dc_1', 'f_dc_2'),
        'sh_rest': (col(*[f'f_rest_{i}' for i in range(n_rest)]).reshape(n, 3, k - 1)
                    .transpose(1, 2).contiguous() if n_rest else torch.zeros(n, 0, 3)),
        'types': types, 'states': states,
        'tss': (torch.from_numpy(v['mm_tss'].astype(np.int64)) if 'mm_tss' in names
                else torch.zeros(n, dtype=torch.int64)),
        'ratio_n': (torch.from_numpy(v['mm_n'].astype(np.float32)) if 'mm_n' in names
                    else torch.ones(n)),
        'seen': torch.zeros(n, dtype=torch.int64),
        # Not saved: a loaded map's keyframes are gone, and new ones reuse their ids.
        'anchor': torch.full((n,), NO_ANCHOR, dtype=torch.int64),
        # A saved map has its 3D filter baked into its scales (`save_ply`).
        'filter_var': torch.zeros(n),
    }
    bad = ~torch.isfinite(torch.cat([rows['means'], rows['log_scales'], rows['quats']], 1)).all(1)
    if bool(bad.any()):
        raise ValueError(f'{path}: {int(bad.sum())} vertices with NaN/inf position, scale '
                         'or rotation')
    model.append({k_: t.to(device) for k_, t in rows.items()})
    return model


def save_map(model: GaussianModel, path: str | Path, color_model: ColorModel,
             stamps: np.ndarray, exposures: np.ndarray) -> Path:
    """Write a mapper's map: the Gaussians, its colour model and keyframe exposures [K, 2, 3]."""
    c = color_model
    fx, fy = c.reference_focal
    note = [f'{COLOR_MODEL_TAG} {c.scale!r} {c.tx!r} {c.ty!r} {fx!r} {fy!r}']
    for stamp, e in zip(stamps, exposures):
        note.append(' '.join([EXPOSURE_TAG, repr(float(stamp))]
                             + [repr(float(x)) for x in e.reshape(-1)]))
    return save_ply(model, path, comments=tuple(note))


def load_map(path: str | Path, device: str | torch.device = 'cpu'):
    """Read a map written by `save_map` (or any 3DGS PLY: identity colour model, no exposures).

    Returns:
        (GaussianModel, ColorModel, (stamps [K], exposures [K, 2, 3]) in time order).
    """
    model = load_ply(path, device)
    color_model = ColorModel()
    exposures = []
    for line in read_ply_comments(path):
        words = line.split()
        if len(words) == 6 and words[0] == COLOR_MODEL_TAG:
            color_model = ColorModel.at_focal(*map(float, words[1:]))
        elif len(words) == 8 and words[0] == EXPOSURE_TAG:
            exposures.append(tuple(map(float, words[1:])))
    exposures.sort()
    table = (np.array([e[0] for e in exposures]),
             np.array([e[1:] for e in exposures]).reshape(-1, 2, 3))
    return model, color_model, table

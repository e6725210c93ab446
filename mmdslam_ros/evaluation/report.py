"""Result reports: trajectory plots, render/ground-truth strips, JSON and text tables (DESIGN §6).

matplotlib and OpenCV are imported inside the functions that draw, so importing this
module (and `mmdslam eval` without `--plot`) stays light.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np

AXIS_NAMES = 'xyz'


def top_view_axes(xyz: np.ndarray) -> tuple[int, int]:
    """Return the two axes (indices, ascending) along which points [N, 3] spread the most.

    A top view of a TUM trajectory is x-z (camera y points down), of a ROS one x-y; taking
    the two largest extents picks the right plane for either convention.
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    extent = xyz.max(axis=0) - xyz.min(axis=0) if len(xyz) else np.zeros(3)
    a, b = sorted(np.argsort(-extent, kind='stable')[:2])
    return int(a), int(b)


def plot_trajectory(gt_xyz: np.ndarray, est_xyz: np.ndarray, path, title: str = 'trajectory',
                    ate_m: float | None = None) -> tuple[int, int]:
    """Draw the estimate over the ground truth, seen along the axis of least extent (PNG).

    Args:
        gt_xyz: [N, 3] ground-truth positions (metres).
        est_xyz: [M, 3] estimated positions, already aligned to the ground truth.
        path: PNG file to write (parent folders are created).
        title: plot title; the ATE RMSE is appended.
        ate_m: ATE RMSE (metres) for the title; when None and N == M, the RMS distance
            between the two position lists is used.

    Returns:
        The (horizontal, vertical) axis indices drawn (0 = x, 1 = y, 2 = z), which are the
        two axes with the largest ground-truth extent.
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    gt_xyz = _as_points(gt_xyz, 'gt_xyz')
    est_xyz = _as_points(est_xyz, 'est_xyz')
    if ate_m is None and len(gt_xyz) == len(est_xyz) and len(gt_xyz):
        ate_m = float(np.sqrt(np.mean(np.sum((gt_xyz - est_xyz) ** 2, axis=1))))
    a, b = top_view_axes(gt_xyz if len(gt_xyz) else est_xyz)
    if ate_m is not None:
        title = f'{title}  (ATE RMSE {ate_m * 100:.2f} cm)'
    fig, ax = plt.subplots(figsize=(6.4, 6.0), dpi=100)
    try:
        ax.plot(gt_xyz[:, a], gt_xyz[:, b], '-', color='0.3', lw=1.5, label='ground truth')
        ax.plot(est_xyz[:, a], est_xyz[:, b], '-', color='tab:blue', lw=1.2,
                label='estimate (aligned)')
        if len(gt_xyz):
            ax.plot(gt_xyz[0, a], gt_xyz[0, b], 'o', color='0.3', ms=5, label='start')
        ax.set_xlabel(f'{AXIS_NAMES[a]} [m]')
        ax.set_ylabel(f'{AXIS_NAMES[b]} [m]')
        ax.set_aspect('equal', adjustable='datalim')
        ax.grid(True, lw=0.3)
        ax.legend(loc='best', fontsize=8)
        ax.set_title(title, fontsize=10)
        fig.tight_layout()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, format='png')
    finally:
        plt.close(fig)
    return a, b


def image_strip(rows, path, labels=None) -> tuple[int, int]:
    """Write a PNG grid with one (rendered | ground truth) pair per row.

    Args:
        rows: list of (rendered [H, W, 3], ground_truth [H, W, 3]) RGB uint8 pairs; every
            image is resized to the first ground truth's size so the grid lines up.
        path: PNG file to write (parent folders are created).
        labels: optional list of one caption per row, drawn on the rendered image.

    Returns:
        (height, width) of the written image.
    """
    import cv2

    rows = list(rows)
    if not rows:
        raise ValueError('image_strip: no image pairs given')
    if labels is not None and len(labels) != len(rows):
        raise ValueError(f'image_strip: {len(labels)} labels for {len(rows)} rows')
    h, w = _rgb_u8(rows[0][1], 'row 0 ground truth').shape[:2]
    tiles = []
    for i, pair in enumerate(rows):
        if len(pair) != 2:
            raise ValueError(f'image_strip: row {i} is not a (rendered, ground_truth) pair')
        rendered = _rgb_u8(pair[0], f'row {i} rendered')
        truth = _rgb_u8(pair[1], f'row {i} ground truth')
        rendered, truth = (im if im.shape[:2] == (h, w)
                           else cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA)
                           for im in (rendered, truth))
        # Copies: the captions are drawn in place and must not touch the caller's images.
        rendered, truth = np.array(rendered), np.array(truth)
        scale = max(0.8, h / 480.0)  # stays legible on reduced-resolution renders
        if labels is not None and labels[i]:
            _put_text(cv2, rendered, str(labels[i]), scale)
        _put_text(cv2, truth, 'ground truth', scale)
        tiles.append(np.concatenate([rendered, truth], axis=1))
    grid = np.concatenate(tiles, axis=0)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR)):
        raise OSError(f'image_strip: could not write {path}')
    return grid.shape[0], grid.shape[1]


def write_results_json(path, data: dict) -> None:
    """Write `data` as indented JSON, converting numpy values, paths and dataclasses.

    Non-finite floats (an infinite PSNR of identical images, say) are written as the
    strings "inf", "-inf" and "nan", so the file stays valid JSON. The file is replaced
    atomically.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(_jsonable(data), indent=2, allow_nan=False)
    tmp = path.with_name(path.name + '.tmp')
    tmp.write_text(text + '\n', encoding='utf-8')
    os.replace(tmp, path)


def format_table(rows: list, columns, float_format: str = '.4g') -> str:
    """Format dict rows as a plain aligned text table.

    Args:
        rows: list of dicts; a missing key prints as '-'.
        columns: keys to print, each a key string or a (key, header) pair.
        float_format: format spec for floats.

    Returns:
        The table: a header line, a rule, one line per row; numbers right-aligned.
    """
    cols = [(c, c) if isinstance(c, str) else (c[0], c[1]) for c in columns]
    cells = []
    for row in rows:
        line = []
        for key, _ in cols:
            v = row.get(key, None)
            if v is None:
                line.append(('-', False))
            elif isinstance(v, (bool, np.bool_)):
                line.append((str(bool(v)), False))
            elif isinstance(v, (int, np.integer)):
                line.append((str(int(v)), True))
            elif isinstance(v, (float, np.floating)):
                line.append((format(float(v), float_format), True))
            else:
                line.append((str(v), False))
        cells.append(line)
    widths = [max([len(h)] + [len(r[j][0]) for r in cells]) for j, (_, h) in enumerate(cols)]
    out = ['  '.join(h.ljust(wd) for (_, h), wd in zip(cols, widths)).rstrip(),
           '  '.join('-' * wd for wd in widths)]
    for r in cells:
        out.append('  '.join(t.rjust(wd) if num else t.ljust(wd)
                             for (t, num), wd in zip(r, widths)).rstrip())
    return '\n'.join(out)


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if math.isfinite(f):
            return f
        return 'nan' if math.isnan(f) else ('inf' if f > 0 else '-inf')
    if isinstance(v, Path):
        return str(v)
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return _jsonable(dataclasses.asdict(v))
    if v is None or isinstance(v, str):
        return v
    raise TypeError(f'write_results_json: cannot store a {type(v).__name__} value')


def _as_points(xyz, name: str) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f'plot_trajectory: {name} must be [N, 3], got {xyz.shape}')
    return xyz


def _rgb_u8(im, name: str) -> np.ndarray:
    im = np.asarray(im)
    if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
        raise ValueError(f'image_strip: {name} must be an [H, W, 3] uint8 RGB image, got '
                         f'{im.shape} {im.dtype}')
    return im


def _put_text(cv2, im: np.ndarray, text: str, scale: float) -> None:
    org = (6, int(22 * scale) + 4)
    thick = max(1, int(round(2 * scale)))
    cv2.putText(im, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, (0, 0, 0), thick + 2,
                cv2.LINE_AA)
    cv2.putText(im, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, (255, 255, 255), thick,
                cv2.LINE_AA)

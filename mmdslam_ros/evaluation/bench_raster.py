"""Benchmark of the rasteriser backends (DESIGN §7): forward+backward rate, forward time.

The scene is a random but map-like one: 80 % of the Gaussians lie on the five visible
faces of a 4 m x 3 m x 5 m room seen from 0.5 m inside its open side (back wall 4.5 m
ahead), 20 % float inside it; scales log-uniform in 1-5 cm, random orientations, opacity
uniform in [0.3, 1), random colours. The camera is TUM-like (fx = fy = 525 at 640x480,
scaled to each resolution). Per-tile list lengths are printed so that runs compare.

Run as `python -m mmdslam_ros.evaluation.bench_raster` (short defaults); the mapping
benchmark calls `bench_rasterizer`. `--breakdown` adds, for the cpp backend, the process
CPU time of each stage of one training render: projection, depth sort + tile lists,
blending, the backward pass (blend and projection together) and what remains (Python
and autograd overhead), so a profile says where the time goes.
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
import torch

from mmdslam_ros.camera import Camera
from mmdslam_ros.mapping import raster_cpp
from mmdslam_ros.mapping.raster_torch import intersect_tiles, project_gaussians
from mmdslam_ros.mapping.rasterizer import available_backends, render

BASE_CAMERA = Camera(fx=525.0, fy=525.0, cx=319.5, cy=239.5, width=640, height=480)


def room_scene(n: int, seed: int = 0, device: str = 'cpu', dtype=torch.float32) -> dict:
    """Return `render` keyword arguments of `n` Gaussians in a room (see module docstring)."""
    g = torch.Generator().manual_seed(seed)

    def rand(*shape):
        return torch.rand(*shape, generator=g, dtype=torch.float64)

    n_surf = int(0.8 * n)
    face = torch.randint(0, 5, (n_surf,), generator=g)
    u, v = rand(n_surf), rand(n_surf)
    x = -2.0 + 4.0 * u
    y = -1.5 + 3.0 * u
    z = -0.5 + 5.0 * v
    pts = torch.stack([x, -1.5 + 3.0 * v, torch.full_like(u, 4.5)], dim=1)  # back wall
    floor = torch.stack([x, torch.full_like(u, 1.5), z], dim=1)
    ceiling = torch.stack([x, torch.full_like(u, -1.5), z], dim=1)
    left = torch.stack([torch.full_like(u, -2.0), y, z], dim=1)
    right = torch.stack([torch.full_like(u, 2.0), y, z], dim=1)
    for k, p in enumerate((floor, ceiling, left, right), start=1):
        pts = torch.where((face == k)[:, None], p, pts)
    free = torch.stack([-2.0 + 4.0 * rand(n - n_surf), -1.5 + 3.0 * rand(n - n_surf),
                        0.5 + 4.0 * rand(n - n_surf)], dim=1)
    means = torch.cat([pts, free])
    scales = torch.exp(math.log(0.01) + math.log(5.0) * rand(n, 3))
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    opacities = 0.3 + 0.7 * rand(n)
    colors = rand(n, 3)
    out = {k: t.to(device=device, dtype=dtype) for k, t in (
        ('means', means), ('quats', quats), ('scales', scales), ('opacities', opacities),
        ('colors', colors))}
    return out


def _list_stats(scene: dict, camera: Camera) -> tuple[float, int]:
    eye = torch.eye(4, dtype=scene['means'].dtype, device=scene['means'].device)
    with torch.no_grad():
        proj = project_gaussians(**scene, camera=camera, T_wc=eye)
        tiles = intersect_tiles(proj, camera)
    lengths = (tiles.ranges[:, 1] - tiles.ranges[:, 0]).float()
    return lengths.mean().item(), int(lengths.max().item())


def _time(fn, iters: int, warm_up: bool = True) -> tuple[float, float]:
    """Return wall and process-CPU seconds per call (CPU time reads true on a busy machine)."""
    if warm_up:  # first-use compilation, allocator
        fn()
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(iters):
        fn()
    return (time.perf_counter() - t0) / iters, (time.process_time() - c0) / iters


def bench_rasterizer(resolutions=((320, 240), (640, 480)), counts=(20000, 100000),
                     backends=None, iters: int = 3, device: str = 'cpu',
                     seed: int = 0, verbose: bool = True) -> list[dict]:
    """Time every backend on the room scene; return one dict per (resolution, count, backend).

    Each dict holds backend, width, height, n, fwd_bwd_its (forward+backward iterations per
    second, wall clock), fwd_ms (forward only, no autograd), fwd_bwd_cpu_ms (process CPU
    time per forward+backward, all threads), mean_list / max_list (Gaussians per tile).
    """
    if backends is None:
        backends = [b for b in available_backends()
                    if (b == 'gsplat') == (device.startswith('cuda'))]
    rows = []
    for (w, h) in resolutions:
        camera = BASE_CAMERA.resized(w, h)
        T_wc = np.eye(4)
        for n in counts:
            base = room_scene(n, seed, device)
            mean_list, max_list = _list_stats(base, camera)
            for backend in backends:
                params = {k: t.clone().requires_grad_(True) for k, t in base.items()}

                def fwd_bwd():
                    out = render(**params, camera=camera, T_wc=T_wc, backend=backend)
                    (out.color.mean() + 0.1 * out.depth.mean()).backward()
                    sync_device(device)

                def fwd():
                    with torch.no_grad():
                        render(**base, camera=camera, T_wc=T_wc, backend=backend)
                    sync_device(device)

                # The torch reference compiles nothing; its slow large cases skip the warm-up.
                warm = backend != 'torch'
                t_fb, cpu_fb = _time(fwd_bwd, iters, warm)
                t_f, _ = _time(fwd, iters, warm)
                row = {'backend': backend, 'width': w, 'height': h, 'n': n,
                       'fwd_bwd_its': 1.0 / t_fb, 'fwd_ms': 1e3 * t_f,
                       'fwd_bwd_cpu_ms': 1e3 * cpu_fb,
                       'mean_list': mean_list, 'max_list': max_list,
                       'threads': torch.get_num_threads(),
                       'kernel_threads': raster_cpp._threads() if backend == 'cpp' else 0}
                rows.append(row)
                if verbose:
                    print(_format_row(row), flush=True)
    return rows


def stage_breakdown(resolutions=((640, 480),), counts=(20000,), iters: int = 3,
                    seed: int = 0, verbose: bool = True) -> list[dict]:
    """Return per-stage CPU milliseconds of a cpp forward+backward render (see module doc).

    Each dict holds width, height, n, project_ms, sort_ms (depth argsort and tile lists),
    blend_ms, backward_ms, other_ms (the full step minus those) and total_ms.
    """
    from mmdslam_ros.mapping.raster_torch import TILE_SIZE
    if not raster_cpp.is_available():
        raise RuntimeError(f'the cpp backend is not available: {raster_cpp.why()}')
    rows = []
    for (w, h) in resolutions:
        camera = BASE_CAMERA.resized(w, h)
        T = torch.eye(4)
        for n in counts:
            base = room_scene(n, seed)
            bg = torch.zeros(3)
            acc = dict.fromkeys(('project_ms', 'sort_ms', 'blend_ms', 'backward_ms',
                                 'total_ms'), 0.0)
            for it in range(iters + 1):       # the first run warms up (build, allocator)
                params = {k: t.clone().requires_grad_(True) for k, t in base.items()}
                c0 = time.process_time()
                proj = raster_cpp.project_gaussians_cpp(**params, camera=camera, T_wc=T,
                                                        tile_size=TILE_SIZE)
                c1 = time.process_time()
                tiles = raster_cpp.intersect_tiles_cpp(proj, camera, TILE_SIZE)
                c2 = time.process_time()
                color, depth, _ = raster_cpp.blend_tiles_cpp(proj, tiles, camera, bg)
                c3 = time.process_time()
                (color.mean() + 0.1 * depth.mean()).backward()
                c4 = time.process_time()
                render(**params, camera=camera, T_wc=T, backend='cpp')   # the full call
                c5 = time.process_time()
                if it == 0:
                    continue
                acc['project_ms'] += c1 - c0
                acc['sort_ms'] += c2 - c1
                acc['blend_ms'] += c3 - c2
                acc['backward_ms'] += c4 - c3
                acc['total_ms'] += (c4 - c0) + max(0.0, (c5 - c4) - (c3 - c0))
            row = {'width': w, 'height': h, 'n': n,
                   **{k: 1e3 * v / iters for k, v in acc.items()}}
            row['other_ms'] = row['total_ms'] - sum(row[k] for k in (
                'project_ms', 'sort_ms', 'blend_ms', 'backward_ms'))
            rows.append(row)
            if verbose:
                print(f"cpp stages {w}x{h} N={n}: project {row['project_ms']:.1f} ms, "
                      f"sort+tiles {row['sort_ms']:.1f}, blend {row['blend_ms']:.1f}, "
                      f"backward {row['backward_ms']:.1f}, other {row['other_ms']:.1f} "
                      f"(total {row['total_ms']:.1f} ms CPU)", flush=True)
    return rows


def sync_device(device: str) -> None:
    """Wait for a CUDA device's queued work (timings), nothing on the CPU."""
    if device.startswith('cuda'):
        torch.cuda.synchronize()


HEADER = (f"{'backend':8s} {'res':>9s} {'N':>7s} {'list mean/max':>14s} "
          f"{'fwd+bwd it/s':>13s} {'fwd ms':>9s} {'f+b cpu ms':>11s} {'thr':>4s} {'kthr':>4s}")


def _format_row(r: dict) -> str:
    return (f"{r['backend']:8s} {r['width']:>4d}x{r['height']:<4d} {r['n']:>7d} "
            f"{r['mean_list']:>8.0f}/{r['max_list']:<5d} {r['fwd_bwd_its']:>13.2f} "
            f"{r['fwd_ms']:>9.1f} {r['fwd_bwd_cpu_ms']:>11.1f} {r['threads']:>4d} "
            f"{r['kernel_threads']:>4d}")


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split('x')
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f'resolution must look like 640x480, got {text!r}')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the benchmark's options to `parser`."""
    parser.add_argument('--resolutions', nargs='+', type=_resolution,
                        default=[(320, 240), (640, 480)], help='WxH, several allowed')
    parser.add_argument('--counts', nargs='+', type=int, default=[20000, 100000],
                        help='numbers of Gaussians')
    parser.add_argument('--backends', nargs='+', default=None,
                        help='torch, cpp, gsplat (default: all available for the device)')
    parser.add_argument('--iters', type=int, default=2, help='timed iterations per case')
    parser.add_argument('--threads', type=int, default=None,
                        help='torch intra-op threads (the cpp kernels follow them unless '
                             'MMDSLAM_RASTER_THREADS is set)')
    parser.add_argument('--device', default='cpu', help='cpu or cuda')
    parser.add_argument('--breakdown', action='store_true',
                        help='also print CPU ms per stage of the cpp backend')


def run(args: argparse.Namespace) -> int:
    """Run the benchmark from parsed `args` and print the table."""
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.device.startswith('cuda') and not torch.cuda.is_available():
        print('bench_raster: --device cuda but CUDA is not available', file=sys.stderr)
        return 2
    print(HEADER, flush=True)
    bench_rasterizer(args.resolutions, args.counts, args.backends, args.iters, args.device)
    if args.breakdown:
        stage_breakdown(args.resolutions, args.counts, args.iters)
    return 0


if __name__ == '__main__':
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(ap)
    sys.exit(run(ap.parse_args()))

"""`mmdslam bench mapping`: mapper quality and speed, the MMGE / SSO ablation (Table III).

Ground-truth poses stand in for the tracker: every k-th frame becomes a keyframe with its
true pose, map points sampled from its depth and (synthetic scenes) the scene's true 3D
edges, structural and painted, as line segments. Each ablation row trains the same number
of iterations, spread over the keyframes as they arrive (as in SLAM):

- 3DGS: MMGE off, SSO off (plain 3DGS density control, all Gaussians Weak);
- +MMGE: Multi-Meta evolution on, structural losses off;
- +MMGE+SSO: the full method.

The last `--refine` iterations of every row run without density control or type
conversion, so what is scored is an optimised map, not one edited a step before.

Held-out views are every 5th frame with the keyframes excluded, rendered at the training
resolution against the ground-truth image resized to it; PSNR masks pixels without valid
depth (DESIGN §6), SSIM uses the whole image. Every row is the mean over `--seeds`. Also
printed: iterations/s, Gaussians by type and state, peak memory, and the rasteriser speed
table (`bench_raster`).
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch

from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.mapping.config import MapperConfig

ROWS = (('3DGS', False, False), ('+MMGE', True, False), ('+MMGE+SSO', True, True))


def sample_depth_points(frame, n: int, rng: np.random.Generator):
    """Return (points_w [n, 3], colours [n, 3] uint8) back-projected from random valid pixels."""
    vs, us = np.nonzero(frame.depth > 0)
    if len(vs) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    pick = rng.choice(len(vs), min(n, len(vs)), replace=False)
    u, v = us[pick], vs[pick]
    pc = frame.camera.backproject(np.stack([u, v], 1).astype(np.float64),
                                  frame.depth[v, u].astype(np.float64))
    T = frame.gt_pose
    return pc @ T[:3, :3].T + T[:3, 3], frame.color[v, u]


def split_frames(n: int, kf_every: int, eval_every: int = 5):
    """Return (keyframe indices, held-out indices: every eval_every-th, keyframes excluded)."""
    kfs = list(range(0, n, kf_every))
    held = [i for i in range(0, n, eval_every) if i not in set(kfs)]
    return kfs, held


def eval_view(mapper, frame, scale: float):
    """Render a held-out frame at the training resolution; return (render, gt, mask)."""
    from mmdslam_ros.evaluation.image_metrics import psnr, ssim
    w = max(1, int(round(frame.camera.width * scale)))
    h = max(1, int(round(frame.camera.height * scale)))
    cam = frame.camera.resized(w, h)
    gt = cv2.resize(frame.color, (w, h), interpolation=cv2.INTER_AREA)
    mask = cv2.resize(frame.depth, (w, h), interpolation=cv2.INTER_NEAREST) > 0
    color, _, _ = mapper.render(cam, frame.gt_pose)
    return color, gt, psnr(color, gt, mask=mask if mask.any() else None), ssim(color, gt)


def peak_rss_mb() -> float:
    """Return this process's peak resident memory in MiB (Linux ru_maxrss is KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_row(name: str, cfg: MapperConfig, frames, kf_idx, held_idx, lines, iterations: int,
            points_per_kf: int, device: str | None, seed: int) -> tuple[dict, object]:
    """Train one ablation row; return its result dict and the trained mapper."""
    from mmdslam_ros.mapping.mapper import Mapper
    rng = np.random.default_rng(seed)
    mapper = Mapper(cfg, device=device)
    if mapper.device.type == 'cuda':
        torch.cuda.reset_peak_memory_stats()
    per_kf = np.full(len(kf_idx), iterations // len(kf_idx))
    per_kf[-1] += iterations - per_kf.sum()
    train_s = 0.0
    for k, i in enumerate(kf_idx):
        f = frames[i]
        pts, cols = sample_depth_points(f, points_per_kf, rng)
        line_ids = np.arange(len(lines)) if len(lines) else np.zeros(0, np.int64)
        mapper.add_keyframe(Keyframe(int(i), f.stamp, f.color, f.depth, f.camera, f.gt_pose,
                                     np.arange(len(pts)), pts, cols, line_ids, lines))
        t0 = time.perf_counter()
        mapper.apply_pending()
        mapper.train(int(per_kf[k]))
        train_s += time.perf_counter() - t0
    stats = mapper.stats()
    ps, ss = [], []
    for i in held_idx:
        _, _, p, s = eval_view(mapper, frames[i], cfg.train_scale)
        ps.append(p)
        ss.append(s)
    res = {'row': name, 'psnr': float(np.mean(ps)), 'ssim': float(np.mean(ss)),
           'its_per_s': stats['iterations'] / train_s if train_s else 0.0,
           'iterations': stats['iterations'], 'n_gaussians': stats['n_gaussians'],
           'counts': stats['counts'], 'density': stats['density'],
           'peak_rss_mb': peak_rss_mb(), 'param_mb': stats['param_bytes'] / 2 ** 20}
    if mapper.device.type == 'cuda':
        res['cuda_peak_mb'] = torch.cuda.max_memory_allocated() / 2 ** 20
    return res, mapper


def load_sequence(args, scene: str | None):
    """Return (name, frames, lines [M, 2, 3]) for a synthetic scene or the --tum folder."""
    if scene is not None:
        from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence
        seq = SyntheticSequence(SyntheticConfig(scene=scene, width=args.width,
                                                height=args.height, n_frames=args.frames,
                                                seed=args.seed))
        # Painted edges too: a line tracker (EDLines + LBD) maps door, window and poster
        # outlines as well as room corners, so both are what the mapper would be given.
        return (scene, [seq[i] for i in range(len(seq))],
                seq.line_segments_world(include_painted=True))
    from mmdslam_ros.datasets.sources import open_source
    seq = open_source(args.tum)
    n = min(len(seq), args.frames)
    frames = [seq[i] for i in range(n)]
    if any(f.gt_pose is None for f in frames):
        raise ValueError(f'{args.tum}: frames without ground-truth pose; the mapping bench '
                         'needs groundtruth.txt covering the frames')
    return Path(args.tum).name, frames, np.zeros((0, 2, 3))


def mean_over_seeds(runs: list[dict]) -> dict:
    """Average the numbers of one row's per-seed results; keep each seed's PSNR / SSIM."""
    out = dict(runs[-1])
    for key in ('psnr', 'ssim', 'its_per_s', 'n_gaussians', 'param_mb'):
        out[key] = float(np.mean([r[key] for r in runs]))
    out['n_gaussians'] = int(round(out['n_gaussians']))
    for key in ('counts', 'density'):
        out[key] = {k: int(round(np.mean([r[key][k] for r in runs]))) for k in runs[0][key]}
    out['peak_rss_mb'] = max(r['peak_rss_mb'] for r in runs)
    out['seeds'] = [r['seed'] for r in runs]
    out['psnr_per_seed'] = [r['psnr'] for r in runs]
    out['ssim_per_seed'] = [r['ssim'] for r in runs]
    out['psnr_std'] = float(np.std(out['psnr_per_seed']))
    return out


_SEQUENCES: dict = {}


def config_overrides(args) -> MapperConfig:
    """Return MapperConfig with the --set KEY=VALUE overrides (ValueError naming a bad one)."""
    from mmdslam_ros.config import config_from_dict
    values = {}
    for item in args.set or []:
        key, sep, value = item.partition('=')
        if not sep or not key:
            raise ValueError(f'--set {item!r}: expected KEY=VALUE')
        values[key.strip()] = value.strip()
    return config_from_dict(MapperConfig, values)


def _cached_sequence(args, scene: str | None):
    """load_sequence, once per process (pool workers keep it between their tasks)."""
    key = (scene, args.tum, args.frames, args.width, args.height, args.seed)
    if key not in _SEQUENCES:
        _SEQUENCES.clear()
        _SEQUENCES[key] = load_sequence(args, scene)
    return _SEQUENCES[key]


def run_task(args, scene: str | None, row: str, mmge: bool, sso: bool, seed: int,
             keep_outputs: bool) -> tuple[dict, list]:
    """Train one (row, seed) of a sequence; with keep_outputs write its PLY under --out.

    Returns:
        (result dict, [(render, ground truth, label)] of the first held-out views, empty
        unless keep_outputs).
    """
    if args.threads:
        torch.set_num_threads(args.threads)
    name, frames, lines = _cached_sequence(args, scene)
    kf_idx, held_idx = split_frames(len(frames), args.kf_every)
    # The map is scored right after training stops; a clone / split / conversion in the
    # very last steps would be scored before the optimiser could settle it (3DGS, too,
    # stops density control well before its end), so the last --refine iterations only
    # optimise. Same for every row.
    cfg = replace(config_overrides(args), train_scale=args.train_scale, device=args.device,
                  backend=args.backend, densify_until=max(0, args.iterations - args.refine),
                  use_multimeta=mmge, use_structural_losses=sso, seed=seed)
    res, mapper = run_row(row, cfg, frames, kf_idx, held_idx, lines, args.iterations,
                          args.points, args.device, seed)
    res['seed'] = seed
    strips = []
    if keep_outputs and args.out:
        out = Path(args.out) / name
        for i in held_idx[:3]:
            color, gt, p, _ = eval_view(mapper, frames[i], cfg.train_scale)
            strips.append((color, gt, f'{row} frame {i}: {p:.2f} dB'))
        mapper.save_ply(out / ('map.ply' if sso else
                               f"map_{row.strip('+').replace('+', '_')}.ply"))
    return res, strips


def bench_sequence(args, scene: str | None, pool=None) -> list[dict]:
    """Run every ablation row on one sequence; write its PLY and renders under --out.

    Each row is trained once per mapper seed (`--seeds`: sampling of views, map points and
    seeding grids; the scene itself is fixed by `--seed`) and reported as the mean, since
    one run's held-out PSNR varies by several tenths of a dB with the seed alone. With a
    process pool the (row, seed) runs go to its workers, one torch thread each; every
    run is independent and seeded, so the numbers do not depend on the pool.
    """
    name, frames, _ = _cached_sequence(args, scene)
    if not split_frames(len(frames), args.kf_every)[1]:
        raise ValueError(f'{name}: {len(frames)} frames leave no held-out view')
    seeds = list(args.seeds) if args.seeds else [args.seed]
    tasks = [(row, mmge, sso, seed, seed == seeds[0])
             for row, mmge, sso in ROWS for seed in seeds]
    if pool is None:
        done = [run_task(args, scene, *t) for t in tasks]
    else:
        futures = [pool.submit(run_task, args, scene, *t) for t in tasks]
        done = [f.result() for f in futures]
    results, strips = [], []
    for row, _, _ in ROWS:
        runs = [r for (r, _), t in zip(done, tasks) if t[0] == row]
        strips += [s for (_, st), t in zip(done, tasks) if t[0] == row for s in st]
        res = mean_over_seeds(runs)
        res['sequence'] = name
        results.append(res)
        c = res['counts']
        per_seed = ' '.join(f'{p:.2f}' for p in res['psnr_per_seed'])
        print(f"  {name:14s} {row:10s} PSNR {res['psnr']:6.2f} ({per_seed})  "
              f"SSIM {res['ssim']:.3f}  {res['its_per_s']:6.1f} it/s  N {res['n_gaussians']:6d}"
              f"  stable P/L/S {c['stable_point']}/{c['stable_line']}/{c['stable_surface']}"
              f"  weak P/L/S {c['weak_point']}/{c['weak_line']}/{c['weak_surface']}",
              flush=True)
    if args.out and strips:
        from mmdslam_ros.evaluation.report import image_strip
        image_strip([s[:2] for s in strips], Path(args.out) / name / 'renders.png',
                    labels=[s[2] for s in strips])
    return results


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the bench's options."""
    parser.add_argument('--scenes', nargs='*', default=['atlanta_room', 'office_boxes'],
                        help='synthetic scenes (none with --tum only)')
    parser.add_argument('--tum', default=None, help='a TUM RGB-D folder with groundtruth.txt')
    parser.add_argument('--frames', type=int, default=60, help='frames per sequence')
    parser.add_argument('--width', type=int, default=320, help='synthetic image width')
    parser.add_argument('--height', type=int, default=240, help='synthetic image height')
    parser.add_argument('--train-scale', type=float, default=0.5,
                        help='training / evaluation resolution as a fraction of the input')
    # Table III compares trained maps: at 800 its the held-out PSNR is still ~34 dB and
    # rising fast (the newest keyframes are under-fitted), at 3000 it is ~39 dB. 3000 its x
    # 2 seeds x 3 rows x 2 scenes is about 11 minutes on 2 quiet cores (--jobs 2; 4 seeds 21).
    parser.add_argument('--iterations', type=int, default=3000,
                        help='training iterations per ablation row (same for every row)')
    parser.add_argument('--refine', type=int, default=100,
                        help='last iterations without density control or conversion')
    parser.add_argument('--kf-every', type=int, default=4, help='keyframe every k frames')
    parser.add_argument('--points', type=int, default=500,
                        help='map points sampled from each keyframe depth')
    parser.add_argument('--device', default='auto', help="'auto', 'cpu' or 'cuda'")
    parser.add_argument('--backend', default='auto', help='rasteriser backend')
    parser.add_argument('--threads', type=int, default=None,
                        help='torch threads per run (1 when --jobs > 1)')
    parser.add_argument('--jobs', type=int, default=min(2, os.cpu_count() or 1),
                        help='(row, seed) runs trained in parallel processes')
    parser.add_argument('--seed', type=int, default=0, help='seed of the synthetic scene')
    parser.add_argument('--seeds', type=int, nargs='*', default=[0, 1],
                        help='mapper seeds; each row is trained once per seed and averaged')
    parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                        help='override a MapperConfig field in every row (repeatable); the '
                             "rows' MMGE / SSO switches and the schedule still apply")
    parser.add_argument('--skip-raster', action='store_true',
                        help='do not run the rasteriser speed table')
    parser.add_argument('--out', default=None, help='write results.json, PLYs and PNGs here')


def run(args: argparse.Namespace) -> int:
    """Run the bench; print the ablation table; return 0, or 2 on bad input."""
    from mmdslam_ros.evaluation.report import format_table, write_results_json
    if args.jobs > 1 and not args.threads:
        args.threads = 1     # one torch thread per worker: the workers share the cores
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.iterations < 1 or args.frames < 2 or args.kf_every < 1 or args.jobs < 1:
        print('bench mapping: --iterations, --frames, --kf-every and --jobs must be positive',
              file=sys.stderr)
        return 2
    try:
        config_overrides(args)
    except ValueError as exc:
        print(f'bench mapping: {exc}', file=sys.stderr)
        return 2
    sources = [(s, None) for s in (args.scenes or [])] + ([(None, args.tum)] if args.tum else [])
    if not sources:
        print('bench mapping: nothing to run (no --scenes and no --tum)', file=sys.stderr)
        return 2
    print(f'mapping bench: {args.frames} frames, keyframe every {args.kf_every}, '
          f'{args.iterations} iterations per row, train scale {args.train_scale}, '
          f'mapper seeds {args.seeds or [args.seed]} (mean reported), '
          f'torch threads {torch.get_num_threads()} per run, {args.jobs} parallel runs'
          + (f", overrides {' '.join(args.set)}" if args.set else ''),
          flush=True)
    results = []
    t0 = time.perf_counter()
    pool = None
    if args.jobs > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        pool = ProcessPoolExecutor(args.jobs, mp_context=multiprocessing.get_context('spawn'))
    try:
        for scene, _ in sources:
            results += bench_sequence(args, scene, pool)
    except (ValueError, OSError) as exc:
        print(f'bench mapping: {exc}', file=sys.stderr)
        return 2
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    cols = ['sequence', 'row', 'psnr', 'psnr_std', 'ssim', 'its_per_s', 'n_gaussians',
            'peak_rss_mb']
    print()
    print(format_table(results, cols))
    raster = []
    if not args.skip_raster:
        from mmdslam_ros.evaluation.bench_raster import bench_rasterizer
        w = int(round(args.width * args.train_scale))
        h = int(round(args.height * args.train_scale))
        print(f'\nrasteriser speed at the training resolution {w}x{h}:')
        raster = bench_rasterizer(resolutions=((w, h),), counts=(20000,), iters=2,
                                  device='cuda' if torch.cuda.is_available()
                                  and args.device != 'cpu' else 'cpu')
    print(f'\nbench wall time {time.perf_counter() - t0:.0f} s')
    if args.out:
        write_results_json(Path(args.out) / 'results.json',
                           {'args': {k: v for k, v in vars(args).items()
                                     if not k.startswith('_')},
                            'mapping': results, 'raster': raster,
                            'notes': 'PSNR masks pixels without valid depth; SSIM is plain '
                                     'single-scale over the whole image; held-out views are '
                                     'every 5th frame, keyframes excluded, at the training '
                                     'resolution'})
        print(f'wrote {args.out}/results.json')
    return 0


if __name__ == '__main__':
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(ap)
    sys.exit(run(ap.parse_args()))

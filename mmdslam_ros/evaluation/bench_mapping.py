"""`mmdslam bench mapping`: mapper quality and speed from the tracker's output (Table III).

The mapper gets what the mapper node gets: the tracker core (local mapping inline, so a
run is deterministic) runs on the sequence, and its Keyframe records (tracked pose, the
map points and 3D lines the keyframe sees, full-resolution images) and its keyframe-pose
corrections after bundle adjustment are fed to the mapper in the order they appear.
Every ablation row trains the same number of iterations, spread over the keyframes as
they arrive:

- 3DGS: MMGE off, SSO off (plain 3DGS density control, all Gaussians Weak);
- +MMGE: Multi-Meta evolution on, structural losses off;
- +MMGE+SSO: the full method.

`--rows` runs a subset of them (`3dgs`, `mmge`, `full`).
Each row runs under every `--presets` entry: `default` (the package defaults) and
`paper` (config/presets/paper.yaml: the paper's conversion, promotion, eq. 18 and
initialisation rules), so the table shows both side by side. With `--oracle` one more
row per preset trains the full method on ground-truth inputs (true poses at the same
keyframes, points sampled from depth, the scene's true 3D edges), labelled `oracle`.

Held-out views are every 5th frame with the keyframes excluded, rendered at the full
input resolution at the tracked pose (as MonoGS evaluates) and at the ground-truth pose
aligned into the map frame (`render_eval`); PSNR masks pixels without valid depth, SSIM
uses the whole image. A map trained below the input resolution (`--train-scale` < 1) is
also scored at its training resolution (`psnr_train_res`, tracked pose): the gap between
the two shows how much of a row's score depends on Gaussians thinner than a training
pixel. The last `--refine` iterations run without density control or type conversion, so
what is scored is an optimised map.

Scenes are split: `dev` (the synthetic scenes the package defaults were tuned on) and
`test` (synthetic layouts and seeds never used for tuning, with Kinect-like noise, plus
the real 7-Scenes and Replica pieces of ../shared/data, skipped with a note when absent).
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import time
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.mapping.config import MapperConfig

ROWS = (('3DGS', False, False), ('+MMGE', True, False), ('+MMGE+SSO', True, True))
# `--rows` names of the rows, in ROWS order.
ROW_KEYS = ('3dgs', 'mmge', 'full')
# The synthetic scenes whose views chose the package defaults (mapping/config.py cites
# bench numbers on them): report nothing but development numbers on these.
DEV_SCENES = ('atlanta_room@0', 'office_boxes@0')
# Never used for tuning: other seeds (textures, box layouts, trajectories), a third
# layout, and sensor noise. `scene@seed[+noise]`.
TEST_SCENES = ('atlanta_room@11+noise', 'office_boxes@12+noise', 'lowtex_lines@13+noise')
REAL_PIECES = ('7scenes_redkitchen_0000_0299', 'replica_room0_0000_0019')


def default_data_dir() -> Path:
    """Return ../shared/data beside the source checkout, else beside the working directory."""
    beside_repo = Path(__file__).resolve().parents[3] / 'shared' / 'data'
    beside_cwd = Path.cwd().parent / 'shared' / 'data'
    return beside_repo if beside_repo.is_dir() or not beside_cwd.is_dir() else beside_cwd


# --- sequences -----------------------------------------------------------------------
def parse_scene(spec: str, default_seed: int = 0) -> tuple[str, int, bool]:
    """Split `scene[@seed][+noise]` into (scene, seed, noise).

    Raises:
        ValueError: on a malformed seed.
    """
    noise = spec.endswith('+noise')
    body = spec[:-len('+noise')] if noise else spec
    scene, sep, seed = body.partition('@')
    if not sep:
        return scene, default_seed, noise
    try:
        return scene, int(seed), noise
    except ValueError:
        raise ValueError(f'scene {spec!r}: expected scene@seed[+noise], seed an integer'
                         ) from None


def split_sources(args) -> tuple[list[tuple[str, str]], list[str]]:
    """Return ([(kind 'synthetic' | 'folder', spec or path)], notes on skipped pieces)."""
    split = args.split
    scenes = args.scenes if args.scenes is not None else (
        list(DEV_SCENES if split == 'dev' else TEST_SCENES if split == 'test'
             else DEV_SCENES + TEST_SCENES))
    real = args.real if args.real is not None else (
        [] if split == 'dev' else list(REAL_PIECES))
    sources = [('synthetic', s) for s in scenes]
    notes = []
    for name in real:
        path = Path(args.data_dir) / name
        if path.is_dir():
            sources.append(('folder', str(path)))
        else:
            notes.append(f'{name}: skipped, {path} not found (the shared real pieces are '
                         'not on this machine)')
    if args.tum:
        sources.append(('folder', args.tum))
    return sources, notes


def load_frames(kind: str, spec: str, args):
    """Return (name, frames, camera, true 3D edges [M, 2, 3] or empty) of one source."""
    if kind == 'synthetic':
        from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
        scene, seed, noise = parse_scene(spec, args.seed)
        cfg = SyntheticConfig(scene=scene, width=args.width, height=args.height,
                              n_frames=args.frames, seed=seed)
        seq = SyntheticSequence(noisy(cfg) if noise else cfg)
        # Painted edges too: a line tracker maps door, window and poster outlines as well
        # as room corners, so an oracle is given both.
        return (spec, [seq[i] for i in range(len(seq))], seq.camera,
                seq.line_segments_world(include_painted=True))
    from mmdslam_ros.datasets.sources import open_source
    seq = open_source(spec)
    n = min(len(seq), args.frames)
    frames = [seq[i] for i in range(n)]
    if sum(f.gt_pose is not None for f in frames) < 3:
        raise ValueError(f'{spec}: fewer than 3 frames with a ground-truth pose; the '
                         'mapping bench needs ground truth to align and score')
    return Path(spec).name, frames, seq.camera, np.zeros((0, 2, 3))


@dataclass
class Prepared:
    """One sequence ready for the mapper: the tracker's stream, the oracle's, the views."""

    name: str
    split: str
    events: list                 # [(keyframes [Keyframe], pose corrections dict | None)]
    views: list                  # [EvalView] held-out views (render_eval)
    tracking: dict               # keyframes, frames tracked, ATE, states
    oracle: list = field(default_factory=list)   # ground-truth stream, same keyframes


def track_sequence(frames, camera, tracker_cfg) -> dict:
    """Run the tracker core on `frames`; return what the mapper node would be sent.

    Returns:
        events: per frame that produced any, ([Keyframe], corrections {id: T_wc} | None),
        in order; the last one carries the final keyframe poses. Also stamps / poses of
        the tracked frames (after BA), keyframe stamps and frame indices, and states.
    """
    from mmdslam_ros.tracking.tracker import Tracker
    tracker = Tracker(camera, tracker_cfg.replace(local_mapping_thread=False))
    events, kf_index, states = [], [], {}
    for i, frame in enumerate(frames):
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            result = tracker.track(frame)
        states[result.state] = states.get(result.state, 0) + 1
        kfs = tracker.pop_keyframes()
        corrections = tracker.pop_pose_corrections()
        kf_index += [i] * len(kfs)
        if kfs or corrections:
            events.append((kfs, corrections or None))
    if hasattr(tracker, 'optimize_global'):
        tracker.optimize_global()
    tracker.close()
    final = {k: T for k, (_, T) in tracker.keyframe_poses().items()}
    if final:
        events.append(([], final))
    stamps, poses = tracker.trajectory()
    kf_stamps = [kf.stamp for kfs, _ in events for kf in kfs]
    return {'events': events, 'stamps': stamps, 'poses': poses, 'kf_stamps': kf_stamps,
            'kf_index': kf_index, 'states': states, 'stats': dict(tracker.stats)}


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


def oracle_events(frames, kf_index, lines, A_inv, points: int, seed: int) -> list:
    """Ground-truth stream at the tracker's keyframes, in the map frame of the views.

    True poses (moved by A_inv into the tracker's map frame, so the same held-out views
    score both streams), points sampled from depth and the true 3D edges.
    """
    rng = np.random.default_rng(seed)
    lines_m = (np.asarray(lines, np.float64).reshape(-1, 3) @ A_inv[:3, :3].T
               + A_inv[:3, 3]).reshape(-1, 2, 3)
    events = []
    for k, i in enumerate(kf_index):
        f = frames[i]
        if f.gt_pose is None:
            continue
        pts, cols = sample_depth_points(f, points, rng)
        pts = pts @ A_inv[:3, :3].T + A_inv[:3, 3]
        events.append(([Keyframe(k, f.stamp, f.color, f.depth, f.camera, A_inv @ f.gt_pose,
                                 np.arange(len(pts)), pts, cols, np.arange(len(lines_m)),
                                 lines_m)], None))
    return events


def prepare(kind: str, spec: str, args, tracker_cfg) -> Prepared:
    """Load a source, track it, build its held-out views (and the oracle stream)."""
    from mmdslam_ros.evaluation.ate import ate_rmse
    from mmdslam_ros.evaluation.render_eval import held_out_views
    name, frames, camera, lines = load_frames(kind, spec, args)
    tr = track_sequence(frames, camera, tracker_cfg)
    if not tr['kf_stamps']:
        raise ValueError(f'{name}: the tracker made no keyframe')
    views, A = held_out_views(frames, tr['stamps'], tr['poses'], tr['kf_stamps'])
    if not views:
        raise ValueError(f'{name}: {len(frames)} frames leave no held-out view')
    gt = [(f.stamp, f.gt_pose) for f in frames if f.gt_pose is not None]
    ate = ate_rmse(np.array([s for s, _ in gt]), np.array([T for _, T in gt]),
                   tr['stamps'], tr['poses'])
    split = ('dev' if spec in DEV_SCENES else 'test') if kind == 'synthetic' else 'real'
    if kind == 'synthetic' and spec not in DEV_SCENES + TEST_SCENES:
        split = 'custom'
    oracle = (oracle_events(frames, tr['kf_index'], lines, np.linalg.inv(A), args.points,
                            args.seed) if args.oracle else [])
    tracking = {'keyframes': len(tr['kf_stamps']), 'frames': len(frames),
                'frames_tracked': int(len(tr['stamps'])), 'ate_rmse_m': ate.rmse,
                'states': tr['states'], 'lines_in_keyframes': int(sum(
                    len(kf.lines_w) for kfs, _ in tr['events'] for kf in kfs))}
    return Prepared(name, split, tr['events'], views, tracking, oracle)


# --- training one row ----------------------------------------------------------------
def peak_rss_mb() -> float:
    """Return this process's peak resident memory in MiB (Linux ru_maxrss is KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def count_marks(iterations: int, n: int) -> list[int]:
    """Return `n` iteration marks spread evenly up to `iterations` (the last one included)."""
    return sorted({max(1, round(iterations * k / n)) for k in range(1, n + 1)}) if n > 0 else []


def snapshot(mapper) -> dict:
    """Return the map's type x state counts and the evolution counters now."""
    return {'iteration': mapper.iteration, 'counts': mapper.model.counts(),
            'density': {k: v for k, v in mapper.strategy_state.items() if k.startswith('n_')}}


def train_marked(mapper, iterations: int, marks: list[int], history: list) -> None:
    """`mapper.train(iterations)`, appending a `snapshot` to `history` at each mark passed.

    `Mapper.train(a)` then `train(b)` runs the same steps as `train(a + b)` (each step
    applies the queued input first), so stopping at the marks does not change training.
    """
    end = mapper.iteration + int(iterations)
    while mapper.iteration < end:
        nxt = min([m for m in marks if m > mapper.iteration] + [end])
        before = mapper.iteration
        mapper.train(nxt - before)
        if mapper.iteration in marks:
            history.append(snapshot(mapper))
        if mapper.iteration == before:      # nothing to train (empty map): stop
            break


def train_on_stream(cfg: MapperConfig, events: list, iterations: int, device=None,
                    tail: int = 0, marks: list[int] = (), history: list | None = None):
    """Feed a keyframe stream to a fresh mapper, training as the keyframes arrive.

    The iteration budget less `tail` is spread evenly over the keyframes (the last one
    takes the remainder); pose corrections are queued as the node would and applied
    before the next step. The last `tail` iterations come after the stream and train
    every keyframe alike (`Mapper.refine_all_keyframes`), as the mapper node's tail in `mmdslam
    run`. At each iteration of `marks` a `snapshot` is appended to `history`.
    Returns (mapper, training seconds).
    """
    from mmdslam_ros.mapping.mapper import Mapper
    mapper = Mapper(cfg, device=device)
    tail = min(max(0, int(tail)), iterations)
    iterations -= tail
    n_kf = sum(len(kfs) for kfs, _ in events)
    per_kf = np.full(max(n_kf, 1), iterations // max(n_kf, 1))
    per_kf[-1] += iterations - per_kf.sum()
    k, train_s = 0, 0.0
    history = [] if history is None else history
    for kfs, poses in events:
        for kf in kfs:
            mapper.add_keyframe(kf)
        if poses:
            mapper.update_poses(poses)
        if kfs:
            t0 = time.perf_counter()
            mapper.apply_pending()
            train_marked(mapper, int(per_kf[k:k + len(kfs)].sum()), marks, history)
            train_s += time.perf_counter() - t0
            k += len(kfs)
    mapper.apply_pending()        # corrections after the last step (final poses)
    if tail:
        t0 = time.perf_counter()
        mapper.refine_all_keyframes = True
        train_marked(mapper, tail, marks, history)
        train_s += time.perf_counter() - t0
    return mapper, train_s


def run_task(prep: Prepared, preset: str, row: str, mmge: bool, sso: bool, seed: int,
             inputs: str, opts: dict) -> dict:
    """Train and score one (preset, row, seed, inputs) run of a prepared sequence.

    Args:
        opts: iterations, refine, train_scale, device, backend, threads, set (overrides),
            out (folder or None), keep (views to keep as renders).
    """
    from mmdslam_ros.evaluation.render_eval import score_views
    from mmdslam_ros.evaluation.type_coverage import in_out_psnr, view_coverage
    from mmdslam_ros.mapping.presets import load_preset
    if opts.get('threads'):
        torch.set_num_threads(opts['threads'])
    iterations = opts['iterations']
    cfg = load_preset(preset, **opts.get('set', {}))
    # The map is scored right after training stops; a clone / split / conversion in the
    # very last steps would be scored before the optimiser could settle it (3DGS, too,
    # stops density control well before its end), so the last `refine` iterations only
    # optimise. Same for every row.
    cfg = replace(cfg, densify_until=max(0, iterations - opts['refine']),
                  use_multimeta=mmge, use_structural_losses=sso, seed=seed,
                  device=opts['device'], backend=opts['backend'],
                  **({'train_scale': opts['train_scale']} if opts.get('train_scale') else {}))
    events = prep.oracle if inputs == 'oracle' else prep.events
    history = []
    mapper, train_s = train_on_stream(cfg, events, iterations, opts['device'],
                                      tail=round(iterations * opts.get('tail_share', 0.0)),
                                      marks=count_marks(iterations, opts.get('marks', 0)),
                                      history=history)
    stats = mapper.stats()
    scores = score_views(mapper, prep.views, keep=opts.get('keep', 0))
    # Per view at the tracked pose: error map, valid pixels, this map's structure mask
    # (type_coverage); bench_sequence also scores every row inside the full row's mask.
    coverage = view_coverage(mapper, prep.views, scores.pop('track_colors'))
    if inputs == 'oracle':
        # Its input poses are ground truth: the pose it "tracked" is the aligned GT one.
        scores.update(psnr_track=scores['psnr_gt'], ssim_track=scores['ssim_gt'])
    # Trained below the input resolution, a map is also scored at the resolution it saw:
    # Gaussians thinner than a training pixel render there through the rasteriser's
    # low-pass dilation but shrink away at the finer scoring resolution.
    low = (score_views(mapper, views_at_scale(prep.views, cfg.train_scale))
           if cfg.train_scale < 1 else scores)
    pose = 'gt' if inputs == 'oracle' else 'track'   # the oracle "tracked" the GT pose
    scores.update(psnr_track_train_res=low[f'psnr_{pose}'],
                  ssim_track_train_res=low[f'ssim_{pose}'])
    res = {'sequence': prep.name, 'split': prep.split, 'inputs': inputs, 'preset': preset,
           'row': row, 'seed': seed,
           **{k: v for k, v in scores.items() if k != 'renders'},
           'its_per_s': stats['iterations'] / train_s if train_s else 0.0,
           'iterations': stats['iterations'], 'n_gaussians': stats['n_gaussians'],
           'counts': stats['counts'], 'density': stats['density'], 'history': history,
           **{f'{k}_own': v for k, v in in_out_psnr(coverage).items()},
           'coverage': coverage,
           'keyframe_poses': {int(i): v.T_wc.copy() for i, v in mapper.views.items()},
           'peak_rss_mb': peak_rss_mb(), 'param_mb': stats['param_bytes'] / 2 ** 20}
    if mapper.device.type == 'cuda':
        res['cuda_peak_mb'] = torch.cuda.max_memory_allocated() / 2 ** 20
    if opts.get('out'):
        out = Path(opts['out']) / prep.name.replace('@', '_').replace('+', '_')
        # A preset given as a YAML file is named by its stem (its path made folders).
        name = Path(preset).stem if preset.endswith(('.yaml', '.yml')) else preset
        tag = f"{name}_{inputs}_{row.strip('+').replace('+', '_')}_s{seed}"
        mapper.save_ply(out / f'map_{tag}.ply')
        res['renders'] = [(c, g, f'{preset} {row} ({inputs}) {lbl}')
                          for c, g, lbl in scores['renders']]
    return res


def views_at_scale(views: list, scale: float) -> list:
    """The held-out views at `scale`, resized as the mapper resizes its training images."""
    from mmdslam_ros.mapping.views import resize
    out = []
    for v in views:
        cam, color, depth = resize(v.color, v.depth, v.camera, scale)
        out.append(replace(v, camera=cam, depth=depth,
                           color=np.clip(color * 255.0 + 0.5, 0, 255).astype(np.uint8)))
    return out


IN_OUT = ('psnr_in', 'psnr_out', 'psnr_all', 'structure_share')


def _mean_or_none(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def score_in_full_mask(done: list[dict], tasks: list[tuple]) -> None:
    """Add `<psnr_in ...>_full` to every run: its error inside / outside the structure mask
    of the full method's map (same preset, seed and inputs), so that every row is scored
    on the same pixels; then drop the per-view arrays."""
    from mmdslam_ros.evaluation.type_coverage import in_out_psnr
    full = {(t[0], t[4], t[5]): r for r, t in zip(done, tasks) if t[1] == ROWS[-1][0]}
    for r, t in zip(done, tasks):
        ref = full.get((t[0], t[4], t[5]))
        if ref is not None:
            masks = [c['structure'] for c in ref['coverage']]
            r.update({f'{k}_full': v for k, v in in_out_psnr(r['coverage'], masks).items()})
    for r in done:
        r.pop('coverage', None)


def mean_history(runs: list[dict]) -> list[dict]:
    """Average the runs' count snapshots mark by mark (the marks are the same in every run)."""
    out = []
    for snaps in zip(*[r.get('history', []) for r in runs]):
        out.append({'iteration': snaps[0]['iteration'],
                    **{key: {k: int(round(np.mean([s[key][k] for s in snaps])))
                             for k in snaps[0][key]} for key in ('counts', 'density')}})
    return out


def format_history(history: list[dict]) -> str:
    """One line of counts over time: `it: weak P/L/S | stable P/L/S` per mark."""
    def pls(c, state):
        return '/'.join(str(c[f'{state}_{t}']) for t in ('point', 'line', 'surface'))
    return ', '.join(f"{h['iteration']}: {pls(h['counts'], 'weak')}|"
                     f"{pls(h['counts'], 'stable')}" for h in history)


def format_density(d: dict) -> str:
    """The evolution counters of one row in words."""
    return (f"promoted {d['n_promoted']}, split {d['n_split']} (line {d['n_split_line']}, "
            f"surface {d['n_split_surface']}), merged {d['n_merge']} (line pairs "
            f"{d['n_merge_line']}, surface triples {d['n_merge_surface']}), cloned "
            f"{d['n_clone']}, pruned {d['n_prune']}")


def format_in_out(res: dict) -> str:
    """PSNR inside / outside the line+surface pixels, own map's mask and the full row's."""
    def f(v):
        return '  -  ' if v is None else f'{v:5.2f}'
    parts = []
    for tag, name in (('own', 'own mask'), ('full', 'full-row mask')):
        if f'psnr_in_{tag}' in res:
            share = res[f'structure_share_{tag}']
            parts.append(f"{name} ({100 * share:.0f}% of pixels): in {f(res[f'psnr_in_{tag}'])}"
                         f" / out {f(res[f'psnr_out_{tag}'])}")
    return 'PSNR line+surface ' + '; '.join(parts)


def mean_over_seeds(runs: list[dict]) -> dict:
    """Average the numbers of one row's per-seed results; keep each seed's PSNR / SSIM."""
    out = {k: v for k, v in runs[-1].items() if k not in ('renders', 'coverage')}
    for key in [f'{k}_{tag}' for k in IN_OUT for tag in ('own', 'full')]:
        if key in out:
            out[key] = _mean_or_none([r.get(key) for r in runs])
    out['history'] = mean_history(runs)
    for key in ('psnr_track', 'ssim_track', 'psnr_gt', 'ssim_gt', 'psnr_track_train_res',
                'ssim_track_train_res', 'its_per_s', 'param_mb'):
        out[key] = float(np.mean([r[key] for r in runs]))
    out['n_gaussians'] = int(round(np.mean([r['n_gaussians'] for r in runs])))
    for key in ('counts', 'density'):
        out[key] = {k: int(round(np.mean([r[key][k] for r in runs]))) for k in runs[0][key]}
    out['peak_rss_mb'] = max(r['peak_rss_mb'] for r in runs)
    out['seeds'] = [r['seed'] for r in runs]
    for key in ('psnr_track', 'psnr_gt', 'ssim_track', 'ssim_gt'):
        out[f'{key}_per_seed'] = [r[key] for r in runs]
    out['psnr_std'] = float(np.std(out['psnr_track_per_seed']))
    out.pop('keyframe_poses', None)
    return out


# --- the bench ---------------------------------------------------------------------------
def set_overrides(args) -> dict:
    """Return the --set KEY=VALUE overrides, checked against MapperConfig (ValueError)."""
    from mmdslam_ros.config import config_from_dict, parse_overrides
    values = parse_overrides(args.set)
    config_from_dict(MapperConfig, values)
    return values


def config_overrides(args) -> MapperConfig:
    """Return MapperConfig with the --set KEY=VALUE overrides (ValueError naming a bad one)."""
    from mmdslam_ros.config import config_from_dict
    return config_from_dict(MapperConfig, set_overrides(args))


def task_list(args) -> list[tuple]:
    """Return the (preset, row, mmge, sso, seed, inputs) runs of one sequence."""
    seeds = list(args.seeds) if args.seeds else [args.seed]
    tasks = [(p, row, mmge, sso, s, 'tracker')
             for p in args.presets for key, (row, mmge, sso) in zip(ROW_KEYS, ROWS)
             if key in args.rows for s in seeds]
    if args.oracle:
        tasks += [(p, ROWS[-1][0], True, True, s, 'oracle') for p in args.presets
                  for s in seeds]
    return tasks


def run_opts(args) -> dict:
    """Return the options every run of the bench shares."""
    return {'iterations': args.iterations, 'refine': args.refine, 'tail_share': args.tail_share,
            'train_scale': args.train_scale, 'device': args.device, 'backend': args.backend,
            'threads': args.threads, 'set': set_overrides(args), 'out': args.out, 'keep': 3,
            'marks': args.marks}


def bench_sequence(args, prep: Prepared, pool=None) -> list[dict]:
    """Run every (preset, row) of one prepared sequence; print its rows; write its PNGs.

    Each row is trained once per mapper seed (`--seeds`) and reported as the mean, since
    one run's held-out PSNR varies by tenths of a dB with the seed alone. With a pool the
    runs go to its workers (a fresh process each, so peak RSS is per run); every run is
    independent and seeded, so the numbers do not depend on the pool.
    """
    tasks = task_list(args)
    opts = run_opts(args)
    t0, finished = time.perf_counter(), 0

    def report(task, res):
        # A 10 000-iteration table takes an hour or more: say which run ended, and when.
        nonlocal finished
        finished += 1
        print(f"    run {finished}/{len(tasks)} done after {time.perf_counter() - t0:.0f} s: "
              f"{task[0]} {task[1]} ({task[5]}) seed {task[4]}, PSNR track "
              f"{res['psnr_track']:.2f}", flush=True)
        return res

    if pool is None:
        done = [report(t, run_task(prep, *t, {**opts, 'keep': 3 if t[4] == tasks[0][4] else 0}))
                for t in tasks]
    else:
        from concurrent.futures import as_completed
        futures = {pool.submit(run_task, prep, *t,
                               {**opts, 'keep': 3 if t[4] == tasks[0][4] else 0}): i
                   for i, t in enumerate(tasks)}
        done = [None] * len(tasks)
        for f in as_completed(futures):
            i = futures[f]
            done[i] = report(tasks[i], f.result())
    score_in_full_mask(done, tasks)
    results, strips = [], []
    for key in dict.fromkeys((t[0], t[1], t[5]) for t in tasks):
        runs = [r for r, t in zip(done, tasks) if (t[0], t[1], t[5]) == key]
        strips += [s for r in runs for s in r.get('renders', [])]
        res = mean_over_seeds(runs)
        results.append(res)
        c = res['counts']
        print(f"  {prep.name:22s} {res['preset']:8s} {res['row']:10s} {res['inputs']:7s} "
              f"PSNR track {res['psnr_track']:6.2f} / GT {res['psnr_gt']:6.2f}  "
              f"SSIM {res['ssim_track']:.3f} / {res['ssim_gt']:.3f}  "
              f"at training res {res['psnr_track_train_res']:6.2f} / "
              f"{res['ssim_track_train_res']:.3f}  "
              f"{res['its_per_s']:6.1f} it/s  N {res['n_gaussians']:6d}  "
              f"RSS {res['peak_rss_mb']:5.0f} MiB  stable P/L/S "
              f"{c['stable_point']}/{c['stable_line']}/{c['stable_surface']}", flush=True)
        print(f"      counts over time (it: weak P/L/S|stable P/L/S): "
              f"{format_history(res['history'])}", flush=True)
        print(f"      {format_density(res['density'])}", flush=True)
        print(f"      {format_in_out(res)}", flush=True)
    if args.out and strips:
        from mmdslam_ros.evaluation.report import image_strip
        folder = Path(args.out) / prep.name.replace('@', '_').replace('+', '_')
        image_strip([s[:2] for s in strips], folder / 'renders.png',
                    labels=[s[2] for s in strips])
    return results


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the bench's options."""
    parser.add_argument('--split', choices=('test', 'dev', 'all'), default='test',
                        help='test: untuned synthetic scenes + real pieces (the headline); '
                             'dev: the scenes the defaults were tuned on; all: both')
    parser.add_argument('--scenes', nargs='*', default=None,
                        help='synthetic scenes scene[@seed][+noise] instead of the split\'s')
    parser.add_argument('--real', nargs='*', default=None,
                        help=f'real pieces under --data-dir (default for test/all: '
                             f'{" ".join(REAL_PIECES)}; none for dev)')
    parser.add_argument('--data-dir', default=str(default_data_dir()),
                        help='folder holding the real pieces (../shared/data)')
    parser.add_argument('--tum', default=None,
                        help='one more dataset folder or bag with ground truth')
    parser.add_argument('--frames', type=int, default=60, help='frames per sequence (at most)')
    parser.add_argument('--width', type=int, default=320, help='synthetic image width')
    parser.add_argument('--height', type=int, default=240, help='synthetic image height')
    parser.add_argument('--train-scale', type=float, default=None,
                        help="training resolution as a fraction of the input (the preset's "
                             'train_scale when omitted); evaluation is at full resolution')
    # Two classifications at the paper's 1000-iteration interval need > 2000 iterations
    # (below 1000 the paper preset's MMGE rows never convert and equal 3DGS). Slow on a
    # CPU: `--frames 30 --iterations 600 --oracle --real 7scenes...` (skipped) took 52 min
    # for the 3 test scenes on 2 cores shared with other jobs (--jobs 2, 1-7 it/s).
    parser.add_argument('--iterations', type=int, default=2100,
                        help='training iterations per run (same for every row)')
    parser.add_argument('--marks', type=int, default=6,
                        help='type x state counts and evolution counters are recorded at this '
                             'many iterations, evenly spread (printed under each row)')
    parser.add_argument('--refine', type=int, default=100,
                        help='last iterations without density control or conversion')
    parser.add_argument('--tail-share', type=float, default=0.0,
                        help='share of the iterations trained after the last keyframe over '
                             'every keyframe alike (the tail of `mmdslam run`)')
    parser.add_argument('--presets', nargs='+', default=['default', 'paper'],
                        help="mapper presets side by side: 'default', 'paper' or a YAML file")
    parser.add_argument('--rows', nargs='+', choices=ROW_KEYS, default=list(ROW_KEYS),
                        help='ablation rows to run: 3dgs, mmge (+MMGE), full (+MMGE+SSO)')
    parser.add_argument('--oracle', action='store_true',
                        help='add the full method on ground-truth inputs (labelled oracle)')
    parser.add_argument('--points', type=int, default=500,
                        help='oracle: map points sampled from each keyframe depth')
    parser.add_argument('--tracker-params', default=None,
                        help='tracker YAML (tracker: ros__parameters:)')
    parser.add_argument('--device', default='auto', help="'auto', 'cpu' or 'cuda'")
    parser.add_argument('--backend', default='auto', help='rasteriser backend')
    parser.add_argument('--threads', type=int, default=None,
                        help='torch threads per run (1 when --jobs > 1)')
    parser.add_argument('--jobs', type=int, default=min(2, os.cpu_count() or 1),
                        help='runs trained in parallel processes')
    parser.add_argument('--seed', type=int, default=0,
                        help='scene seed of a --scenes entry without @seed; oracle sampling')
    parser.add_argument('--seeds', type=int, nargs='*', default=[0],
                        help='mapper seeds; each row is trained once per seed and averaged')
    parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                        help='override a MapperConfig field in every row (repeatable), on '
                             "top of the preset; the rows' MMGE / SSO switches still apply")
    parser.add_argument('--skip-raster', action='store_true',
                        help='do not run the rasteriser speed table')
    parser.add_argument('--out', default=None, help='write results.json, PLYs and PNGs here')


def _check_args(args) -> str | None:
    if (args.iterations < 1 or args.frames < 2 or args.jobs < 1 or args.refine < 0
            or args.marks < 0):
        return ('--iterations, --frames and --jobs must be positive, --refine and --marks '
                'not negative')
    if not 0.0 <= args.tail_share < 1.0:
        return f'--tail-share must be in [0, 1), got {args.tail_share}'
    try:
        set_overrides(args)
        from mmdslam_ros.mapping.presets import load_preset
        for p in args.presets:
            load_preset(p)
        for spec in args.scenes or []:
            parse_scene(spec)
    except ValueError as exc:
        return str(exc)
    return None


def run(args: argparse.Namespace) -> int:
    """Run the bench; print the ablation table; return 0, or 2 on bad input."""
    from mmdslam_ros.evaluation.report import format_table, write_results_json
    if args.jobs > 1 and not args.threads:
        args.threads = 1     # one torch thread per worker: the workers share the cores
    if args.threads:
        torch.set_num_threads(args.threads)
    problem = _check_args(args)
    if problem:
        print(f'bench mapping: {problem}', file=sys.stderr)
        return 2
    from mmdslam_ros.config import load_core_config
    from mmdslam_ros.tracking.config import TrackerConfig
    try:
        tracker_cfg = load_core_config(TrackerConfig, args.tracker_params, 'tracker')
    except ValueError as exc:
        print(f'bench mapping: {exc}', file=sys.stderr)
        return 2
    sources, notes = split_sources(args)
    if not sources:
        print('bench mapping: nothing to run (no scenes, real pieces or --tum)',
              file=sys.stderr)
        return 2
    print(f'mapping bench ({args.split}): up to {args.frames} frames, tracker keyframes, '
          f'{args.iterations} iterations per run, presets {" ".join(args.presets)}, '
          f'mapper seeds {args.seeds or [args.seed]} (mean reported), '
          f'torch threads {torch.get_num_threads()} per run, {args.jobs} parallel runs'
          + (f", overrides {' '.join(args.set)}" if args.set else ''), flush=True)
    for note in notes:
        print(f'  {note}')
    results, tracking = [], {}
    t0 = time.perf_counter()
    pool = None
    if args.jobs > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        pool = ProcessPoolExecutor(args.jobs, mp_context=multiprocessing.get_context('spawn'),
                                   max_tasks_per_child=1)
    try:
        for kind, spec in sources:
            try:
                prep = prepare(kind, spec, args, tracker_cfg)
            except (ValueError, OSError) as exc:
                if kind == 'folder' and spec == args.tum:
                    raise
                notes.append(f'{spec}: skipped, {exc}')
                print(f'  {notes[-1]}', flush=True)
                continue
            tr = prep.tracking
            tracking[prep.name] = tr
            print(f"  {prep.name} ({prep.split}): tracker {tr['frames_tracked']}/"
                  f"{tr['frames']} frames, {tr['keyframes']} keyframes, ATE "
                  f"{100 * tr['ate_rmse_m']:.2f} cm; {len(prep.views)} held-out views at "
                  f'{prep.views[0].camera.width}x{prep.views[0].camera.height}', flush=True)
            results += bench_sequence(args, prep, pool)
    except (ValueError, OSError) as exc:
        print(f'bench mapping: {exc}', file=sys.stderr)
        return 2
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    cols = ['sequence', 'split', 'inputs', 'preset', 'row', 'psnr_track', 'ssim_track',
            'psnr_gt', 'ssim_gt', ('psnr_track_train_res', 'psnr_train_res'), 'psnr_std',
            'psnr_in_full', 'psnr_out_full', 'structure_share_full', 'its_per_s',
            'n_gaussians', 'peak_rss_mb']
    print()
    print(format_table(results, cols))
    if args.jobs == 1:
        print('(peak_rss_mb with --jobs 1 is the whole process so far; with --jobs >= 2 '
              'each run has its own process)')
    raster = []
    if not args.skip_raster:
        from mmdslam_ros.evaluation.bench_raster import bench_rasterizer
        scale = args.train_scale or MapperConfig().train_scale
        w, h = int(round(args.width * scale)), int(round(args.height * scale))
        print(f'\nrasteriser speed at the synthetic training resolution {w}x{h}:')
        raster = bench_rasterizer(resolutions=((w, h),), counts=(20000,), iters=2,
                                  device='cuda' if torch.cuda.is_available()
                                  and args.device != 'cpu' else 'cpu')
    print(f'\nbench wall time {time.perf_counter() - t0:.0f} s')
    if args.out:
        write_results_json(Path(args.out) / 'results.json',
                           {'args': {k: v for k, v in vars(args).items()
                                     if not k.startswith('_')},
                            'mapping': results, 'tracking': tracking, 'raster': raster,
                            'skipped': notes,
                            'notes': 'inputs=tracker: keyframes, poses, points and lines from '
                                     'the tracker; psnr_track at the tracked pose, psnr_gt at '
                                     'the aligned ground-truth pose; PSNR masks pixels without '
                                     'valid depth; SSIM single-scale over the whole image; '
                                     'held-out views every 5th frame, keyframes excluded, at '
                                     'the full input resolution'})
        print(f'wrote {args.out}/results.json')
    return 0


if __name__ == '__main__':
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(ap)
    sys.exit(run(ap.parse_args()))

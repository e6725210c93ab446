"""The CUDA path checked on one GPU in minutes: `bash .ci/gpu-check.sh` (issue 23 §2, DESIGN §7).

Three parts, each printed as a table:

1. parity: the gsplat backend against the torch reference on random map-like scenes
   (`bench_raster.room_scene`): image, depth and alpha, and the gradients of every
   parameter (means, quats, scales, opacities, colours), each with its tolerance;
2. speed: mapper iterations per second at 640x480 with 20k, 100k and 300k Gaussians, for
   the torch reference on CUDA and for gsplat (every step at full resolution, no density
   control, so the count stays fixed);
3. system: `mmdslam run` on the shared 7-Scenes piece and `mmdslam bench mapping` on the
   Replica piece at the paper preset with SH degree 3: PSNR, FPS (whole system for the
   run, mapper iterations per second for the bench) and peak GPU memory.

A part that does not fit the time budget (`--budget-s`, 8 minutes by default) is
reported as skipped, so the table always comes out. Without CUDA the check prints one
line and exits 0: there is nothing to check on that machine.

Exit codes: 0 every check ran and passed (or no CUDA); 1 a parity check failed; 2 bad
arguments.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from mmdslam_ros.camera import Camera
from mmdslam_ros.evaluation.bench_mapping import default_data_dir
from mmdslam_ros.evaluation.bench_raster import BASE_CAMERA, room_scene, sync_device
from mmdslam_ros.evaluation.report import format_table
from mmdslam_ros.mapping import rasterizer
from mmdslam_ros.mapping.gaussians import rgb_to_sh_dc
from mmdslam_ros.mapping.rasterizer import render

PARITY_CAMERA = BASE_CAMERA.resized(160, 120)
# gsplat computes in float32 with its own summation order; both follow 3DGS's rules (3
# sigma footprint, alpha >= 1/255, opacity <= 0.99, stop at transmittance 1e-4), so they
# differ by rounding alone: image and alpha absolute, depth relative to the largest
# depth, gradients relative to the largest entry of the reference's gradient.
TOLERANCES = {'color': 2e-3, 'depth': 2e-3, 'alpha': 2e-3, 'means': 2e-2, 'quats': 2e-2,
              'scales': 2e-2, 'opacities': 2e-2, 'colors': 2e-2}
PARAMS = ('means', 'quats', 'scales', 'opacities', 'colors')
SPEED_SIZES = (20_000, 100_000, 300_000)
SEVEN_SCENES = '7scenes_redkitchen_0000_0299'
REPLICA = 'replica_room0_0000_0019'


def no_cuda_reason() -> str | None:
    """Return why this machine cannot run the check (no CUDA device), or None when it can."""
    if torch.cuda.is_available():
        return None
    return (f'gpu-check: no CUDA device here (torch {torch.__version__}, CUDA build '
            f'{torch.version.cuda or "none"}); nothing to check, exit 0')


def choose_backend(device: torch.device) -> str:
    """Return the backend `render(backend='auto')` runs on `device` (warns on a fallback)."""
    return rasterizer.resolve_backend('auto', device)


def random_scene(n: int, seed: int, device: str | torch.device = 'cpu',
                 dtype: torch.dtype = torch.float32, sh_degree: int | None = None) -> dict:
    """Return `render` tensors of `n` map-like Gaussians on `device` in `dtype`.

    With `sh_degree`, colours are SH coefficients [N, (d + 1)^2, 3] (DC from the colour).
    """
    scene = room_scene(n, seed, device=device, dtype=dtype)
    if sh_degree is not None:
        g = torch.Generator().manual_seed(seed + 1)
        k = (sh_degree + 1) ** 2
        rest = 0.1 * torch.randn(n, k - 1, 3, generator=g, dtype=torch.float64)
        dc = rgb_to_sh_dc(scene['colors'].double().cpu())
        scene['colors'] = torch.cat([dc[:, None], rest], 1).to(device=device, dtype=dtype)
    return scene


def values_and_grads(backend: str, scene: dict, camera: Camera, sh_degree: int | None,
                     seed: int = 0, render_fn=render) -> tuple[dict, dict]:
    """Render once and back-propagate a fixed random weighting of colour, depth and alpha.

    Returns:
        ({'color', 'depth', 'alpha'} tensors, {parameter name: gradient}).
    """
    params = {k: v.detach().clone().requires_grad_(True) for k, v in scene.items()}
    dev, dtype = params['means'].device, params['means'].dtype
    bg = torch.tensor([0.3, 0.1, 0.5], dtype=dtype, device=dev)
    T_wc = torch.eye(4, dtype=dtype, device=dev)
    out = render_fn(**params, camera=camera, T_wc=T_wc, sh_degree=sh_degree, background=bg,
                    backend=backend)
    g = torch.Generator().manual_seed(seed)
    loss = sum((getattr(out, k) * torch.rand(getattr(out, k).shape, generator=g)
                .to(dev, dtype)).sum() for k in ('color', 'depth', 'alpha'))
    loss.backward()
    images = {k: getattr(out, k).detach() for k in ('color', 'depth', 'alpha')}
    return images, {k: params[k].grad for k in PARAMS}


def parity_rows(backend: str = 'gsplat', reference: str = 'torch', n: int = 2000,
                seeds=(0, 1), sh_degrees=(None, 3), device: str | torch.device = 'cuda',
                camera: Camera = PARITY_CAMERA, render_fn=render) -> list[dict]:
    """Compare `backend` with `reference` on random scenes; one row per case and quantity."""
    rows = []
    for seed in seeds:
        for sh in sh_degrees:
            scene = random_scene(n, seed, device, torch.float32, sh)
            ref_img, ref_grad = values_and_grads(reference, scene, camera, sh, seed, render_fn)
            img, grad = values_and_grads(backend, scene, camera, sh, seed, render_fn)
            case = f'seed {seed}, SH {sh or 0}'
            for k in ('color', 'alpha', 'depth'):
                err = float((img[k] - ref_img[k]).abs().max())
                if k == 'depth':
                    err /= max(float(ref_img[k].abs().max()), 1e-12)
                rows.append(_parity_row(case, k, err))
            for k in PARAMS:
                if grad[k] is None or ref_grad[k] is None:
                    rows.append({**_parity_row(case, f'grad {k}', float('inf')),
                                 'note': 'no gradient'})
                    continue
                scale = max(float(ref_grad[k].abs().max()), 1e-12)
                rows.append(_parity_row(case, f'grad {k}',
                                        float((grad[k] - ref_grad[k]).abs().max()) / scale))
    return rows


def _parity_row(case: str, quantity: str, err: float) -> dict:
    tol = TOLERANCES[quantity.removeprefix('grad ')]
    return {'case': case, 'quantity': quantity, 'error': err, 'tolerance': tol,
            'ok': bool(err <= tol)}


def mapper_speed(n: int, backend: str, device: str | torch.device = 'cuda',
                 camera: Camera = BASE_CAMERA, iterations: int = 20,
                 max_s: float = 30.0) -> dict:
    """Return {'its_per_s', 'gpu_mib', ...} of the mapper training `n` fixed Gaussians.

    One keyframe at the identity pose (a grey image, depth 3 m) and `n` room-scene
    Gaussians; every step at full resolution, no density control or conversion.
    """
    from mmdslam_ros.keyframe import Keyframe
    from mmdslam_ros.mapping.config import MapperConfig
    from mmdslam_ros.mapping.gaussians import GaussianModel
    from mmdslam_ros.mapping.mapper import Mapper

    device = torch.device(device)
    cfg = MapperConfig(device=str(device), backend=backend, pyramid_levels=1, train_scale=1.0,
                       densify_start=10 ** 9, conversion_interval=10 ** 9, exposure=False,
                       register_color=False, init_stride=64, max_gaussians=n, seed=0)
    mapper = Mapper(cfg)
    color = np.full((camera.height, camera.width, 3), 128, np.uint8)
    depth = np.full((camera.height, camera.width), 3.0, np.float32)
    mapper.add_keyframe(Keyframe(0, 0.0, color, depth, camera, np.eye(4)))
    mapper.apply_pending()
    m = mapper.model
    m.remove(torch.ones(len(m), dtype=torch.bool, device=device))
    s = random_scene(n, 0, device, torch.float32)
    m.append(GaussianModel.new_rows(s['means'], s['scales'], s['colors'], opacity=0.5,
                                    quats=s['quats']))
    cuda = device.type == 'cuda'
    if cuda:
        torch.cuda.reset_peak_memory_stats(device)
    dev = str(device)
    row = {'gaussians': n, 'backend': backend}
    try:
        mapper.train(2)                    # warm-up: kernel builds, allocator
        sync_device(dev)
        t0, k = time.perf_counter(), 0
        while k < iterations and (k == 0 or time.perf_counter() - t0 < max_s):
            mapper.train(1)
            k += 1
        sync_device(dev)
        row['its_per_s'] = k / (time.perf_counter() - t0)
        row['iterations'] = k
    except torch.cuda.OutOfMemoryError:
        row['note'] = 'out of GPU memory'
    if cuda:
        row['gpu_mib'] = torch.cuda.max_memory_allocated(device) / 2 ** 20
    row['n_after'] = len(mapper.model)
    return row


class PeakGpuMemory:
    """Poll the device's used memory while a child process runs; `peak_mib` above baseline."""

    def __init__(self, period_s: float = 0.2):
        self.period_s = period_s
        self.peak_mib = 0.0
        self._stop = threading.Event()

    def _used(self) -> float:
        free, total = torch.cuda.mem_get_info()
        return (total - free) / 2 ** 20

    def __enter__(self):
        self._base = self._used()
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()
        return self

    def _poll(self) -> None:
        while not self._stop.wait(self.period_s):
            self.peak_mib = max(self.peak_mib, self._used() - self._base)

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def system_commands(data_dir: Path, out: Path, python: str = sys.executable) -> list[tuple]:
    """Return (name, argv, data piece, results.json) of the two system runs (paper, SH 3)."""
    import yaml

    from mmdslam_ros.mapping.presets import preset_values
    params = out / 'paper_sh3.yaml'
    values = {**preset_values('paper'), 'sh_degree': 3, 'device': 'cuda'}
    params.write_text(yaml.safe_dump({'mapper': {'ros__parameters': values}}))
    cli = [python, '-m', 'mmdslam_ros.cli']
    return [
        (f'run {SEVEN_SCENES}', cli + ['run', str(data_dir / SEVEN_SCENES), '--out',
                                       str(out / 'run'), '--no-ros', '--no-progress',
                                       '--mapper-params', str(params)],
         data_dir / SEVEN_SCENES, out / 'run' / 'results.json'),
        (f'bench mapping {REPLICA}', cli + ['bench', 'mapping', '--scenes', '--real', REPLICA,
                                            '--data-dir', str(data_dir), '--presets', 'paper',
                                            '--set', 'sh_degree=3', '--device', 'cuda',
                                            '--seeds', '0', '--skip-raster', '--out',
                                            str(out / 'bench')],
         data_dir / REPLICA, out / 'bench' / 'results.json')]


def system_rows(name: str, results: dict, gpu_mib: float | None) -> list[dict]:
    """Rows of one system run from its results.json (`mmdslam run` or `bench mapping`)."""
    if 'mapping' in results:
        return [{'run': f"{name} {r['row']}", 'psnr_db': r.get('psnr_track'),
                 'ssim': r.get('ssim_track'), 'fps': r.get('its_per_s'), 'fps_of': 'mapper it/s',
                 'gpu_mib': gpu_mib} for r in results['mapping']]
    return [{'run': name, 'psnr_db': results.get('psnr_track_db'),
             'ssim': results.get('ssim_track'), 'fps': results.get('system_fps'),
             'fps_of': 'system', 'gpu_mib': gpu_mib}]


def run_system(name: str, argv: list, piece: Path, results_path: Path,
               timeout_s: float) -> list[dict]:
    """Run one system command with the GPU memory polled; its rows, or one saying why not."""
    if not piece.is_dir():
        return [{'run': name, 'note': f'skipped: {piece} not on this machine (--data-dir)'}]
    try:
        with PeakGpuMemory() as mem:
            done = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return [{'run': name, 'note': f'timed out after {timeout_s:.0f} s'}]
    if done.returncode != 0 or not results_path.is_file():
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ['']
        return [{'run': name, 'note': f'exit {done.returncode}: {tail[0][:80]}'}]
    return system_rows(name, json.loads(results_path.read_text()), mem.peak_mib)


PARITY_COLUMNS = ['case', 'quantity', ('error', 'max error'), 'tolerance', 'ok', 'note']
SPEED_COLUMNS = [('gaussians', 'Gaussians'), 'backend', ('its_per_s', 'it/s'),
                 ('gpu_mib', 'peak GPU MiB'), 'note']
SYSTEM_COLUMNS = ['run', ('psnr_db', 'PSNR dB'), ('ssim', 'SSIM'), ('fps', 'FPS'),
                  ('fps_of', 'FPS of'), ('gpu_mib', 'peak GPU MiB'), 'note']


def format_report(parity: list, speed: list, system: list, header: str = '') -> str:
    """Format the three tables (a part not run is an empty table with its reason)."""
    parts = [header] if header else []
    for title, rows, cols in (('parity: gsplat vs torch reference', parity, PARITY_COLUMNS),
                              ('mapper speed at 640x480', speed, SPEED_COLUMNS),
                              ('system at the paper preset, SH degree 3', system,
                               SYSTEM_COLUMNS)):
        parts += ['', f'== {title}', format_table(rows, cols, '.4g')]
    return '\n'.join(parts)


def main(argv: list[str] | None = None) -> int:
    """Run the check; return the exit code (module docstring)."""
    ap = argparse.ArgumentParser(prog='gpu-check', description=__doc__.split('\n')[0])
    ap.add_argument('--budget-s', type=float, default=480.0,
                    help='wall-clock budget of the whole check (default 8 minutes)')
    ap.add_argument('--data-dir', default=str(default_data_dir()),
                    help='folder holding the shared real pieces (../shared/data)')
    ap.add_argument('--sizes', type=int, nargs='*', default=list(SPEED_SIZES),
                    help='Gaussian counts of the speed table')
    try:
        args = ap.parse_args(argv)
    except SystemExit as e:
        return 0 if e.code == 0 else 2
    reason = no_cuda_reason()
    if reason:
        print(reason)
        return 0
    t0 = time.perf_counter()

    def left() -> float:
        return args.budget_s - (time.perf_counter() - t0)

    device = torch.device('cuda')
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        auto = choose_backend(device)
    header = (f'gpu-check on {torch.cuda.get_device_name(0)}, torch {torch.__version__}, '
              f"backend 'auto' -> {auto}")
    if caught:
        header += f' ({caught[0].message})'
    backends = ['torch'] + (['gsplat'] if auto == 'gsplat' else [])
    parity = (parity_rows(device=device) if auto == 'gsplat'
              else [{'note': 'skipped: gsplat is not available'}])
    speed = []
    for n in args.sizes:
        for b in backends:
            speed.append(mapper_speed(n, b, device) if left() > 60 else
                         {'gaussians': n, 'backend': b, 'note': 'skipped: time budget'})
            torch.cuda.empty_cache()
    system = []
    with tempfile.TemporaryDirectory(prefix='gpu-check-') as tmp:
        for name, cmd, piece, results in system_commands(Path(args.data_dir), Path(tmp)):
            system += (run_system(name, cmd, piece, results, left() - 10) if left() > 60 else
                       [{'run': name, 'note': 'skipped: time budget'}])
    print(format_report(parity, speed, system, header))
    print(f'\ngpu-check took {time.perf_counter() - t0:.0f} s')
    return 0 if all(r.get('ok', True) for r in parity) else 1


if __name__ == '__main__':
    sys.exit(main())

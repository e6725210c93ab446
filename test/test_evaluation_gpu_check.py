"""The GPU check (`.ci/gpu-check.sh`, evaluation/gpu_check.py): what of it runs on the CPU.

Device placement, dtype, the backend choice and its fallback with a warning, the parity
check itself (cpp against torch on the CPU, and a wrong backend caught), the speed probe,
and the table of a faked run. The check proper needs a CUDA GPU.
"""
import subprocess
import warnings
from pathlib import Path

import pytest
import torch
import yaml

from mmdslam_ros.evaluation import gpu_check as gc
from mmdslam_ros.mapping import raster_cpp, raster_gsplat, rasterizer
from mmdslam_ros.mapping.presets import preset_values

ROOT = Path(__file__).resolve().parents[1]
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason='this machine has CUDA')


@no_cuda
def test_without_cuda_the_script_prints_one_line_and_exits_0():
    done = subprocess.run(['bash', str(ROOT / '.ci' / 'gpu-check.sh')], capture_output=True,
                          text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 1 and 'no CUDA device' in lines[0], done.stdout


@pytest.mark.parametrize('dtype', [torch.float32, torch.float64])
def test_random_scene_is_on_the_device_in_the_dtype(dtype):
    plain = gc.random_scene(50, 0, 'cpu', dtype)
    sh = gc.random_scene(50, 0, 'cpu', dtype, sh_degree=3)
    for scene in (plain, sh):
        assert set(scene) == set(gc.PARAMS)
        assert all(t.device.type == 'cpu' and t.dtype == dtype for t in scene.values())
    assert plain['colors'].shape == (50, 3) and sh['colors'].shape == (50, 16, 3)
    assert torch.equal(plain['means'], sh['means'])


def test_auto_on_cuda_without_gsplat_falls_back_to_torch_with_one_warning(monkeypatch):
    monkeypatch.setattr(raster_gsplat, 'is_available', lambda: False)
    monkeypatch.setattr(rasterizer, '_warned_cuda_fallback', False)
    cuda = torch.device('cuda')        # only the device's type is read: no CUDA needed
    with pytest.warns(RuntimeWarning, match='gsplat is not installed'):
        assert gc.choose_backend(cuda) == 'torch'
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        assert gc.choose_backend(cuda) == 'torch'      # once per process
    assert not caught, [str(w.message) for w in caught]
    monkeypatch.setattr(raster_gsplat, 'is_available', lambda: True)
    assert gc.choose_backend(cuda) == 'gsplat'
    cpu = 'cpp' if raster_cpp.is_available() else 'torch'
    assert gc.choose_backend(torch.device('cpu')) == cpu


@no_cuda
def test_the_gsplat_backend_by_name_says_what_is_missing():
    scene = gc.random_scene(10, 0)
    with pytest.raises(RuntimeError, match='missing CUDA'):
        rasterizer.render(**scene, camera=gc.PARITY_CAMERA, T_wc=torch.eye(4),
                          backend='gsplat')


def _small(**kw):
    cam = gc.PARITY_CAMERA.resized(48, 36)
    return gc.parity_rows(n=300, seeds=(0,), device='cpu', camera=cam, **kw)


@pytest.mark.skipif(not raster_cpp.is_available(), reason='cpp backend unavailable')
def test_parity_of_cpp_against_torch_passes_every_row():
    rows = _small(backend='cpp', reference='torch')
    quantities = ['color', 'alpha', 'depth'] + [f'grad {p}' for p in gc.PARAMS]
    assert [r['quantity'] for r in rows] == quantities * 2       # SH 0 and SH 3
    assert all(r['ok'] for r in rows), [r for r in rows if not r['ok']]
    assert all(r['error'] < 1e-3 for r in rows)


def test_parity_catches_a_wrong_image_and_a_missing_gradient():
    def fake(backend, colors, **kw):
        if backend == 'no-colour-grad':
            colors = colors.detach()
        out = rasterizer.render(colors=colors, backend='torch', **kw)
        if backend == 'shifted':
            out.color = out.color + 0.01        # gradients untouched by a constant
        return out

    shifted = {r['quantity']: r for r in _small(backend='shifted', render_fn=fake,
                                                sh_degrees=(None,))}
    assert not shifted['color']['ok']
    assert shifted['color']['error'] == pytest.approx(0.01, rel=1e-4)
    assert all(r['ok'] for q, r in shifted.items() if q != 'color')
    missing = {r['quantity']: r for r in _small(backend='no-colour-grad', render_fn=fake,
                                                sh_degrees=(3,))}
    assert not missing['grad colors']['ok'] and missing['grad colors']['note'] == 'no gradient'
    assert missing['grad means']['ok'] and missing['color']['ok']


def test_mapper_speed_trains_a_fixed_count_on_the_device():
    row = gc.mapper_speed(400, 'torch', 'cpu', camera=gc.BASE_CAMERA.resized(160, 120),
                          iterations=2)
    assert row['its_per_s'] > 0 and row['iterations'] == 2
    assert row['n_after'] == 400 and 'gpu_mib' not in row      # no density control


def test_system_commands_run_the_paper_preset_at_sh_degree_3(tmp_path):
    cmds = gc.system_commands(tmp_path / 'data', tmp_path)
    (run_name, run, run_piece, run_res), (bench_name, bench, bench_piece, _) = cmds
    params = yaml.safe_load((tmp_path / 'paper_sh3.yaml').read_text())['mapper'][
        'ros__parameters']
    assert params == {**preset_values('paper'), 'sh_degree': 3, 'device': 'cuda'}
    assert run[run.index('--mapper-params') + 1] == str(tmp_path / 'paper_sh3.yaml')
    assert run_piece == tmp_path / 'data' / gc.SEVEN_SCENES and '--no-ros' in run
    assert ['--presets', 'paper'] == bench[bench.index('--presets'):][:2]
    assert 'sh_degree=3' in bench and bench_piece == tmp_path / 'data' / gc.REPLICA
    assert gc.run_system(run_name, run, run_piece, run_res, 10)[0]['note'].startswith(
        'skipped:')


def test_main_prints_the_three_tables_of_a_faked_run(monkeypatch, capsys):
    monkeypatch.setattr(gc, 'no_cuda_reason', lambda: None)
    monkeypatch.setattr(gc, 'choose_backend', lambda device: 'gsplat')
    monkeypatch.setattr(torch.cuda, 'get_device_name', lambda i=0: 'Fake GPU')
    monkeypatch.setattr(torch.cuda, 'empty_cache', lambda: None)
    monkeypatch.setattr(gc, 'parity_rows', lambda device: [
        gc._parity_row('seed 0, SH 0', 'color', 1e-4),
        gc._parity_row('seed 0, SH 0', 'grad means', 0.5)])
    monkeypatch.setattr(gc, 'mapper_speed', lambda n, b, d: {
        'gaussians': n, 'backend': b, 'its_per_s': 1e6 / n, 'gpu_mib': n / 1000})
    results = {'run': {'psnr_track_db': 23.5, 'ssim_track': 0.8, 'system_fps': 12.0},
               'bench': {'mapping': [{'row': '3DGS', 'psnr_track': 31.2, 'ssim_track': 0.9,
                                      'its_per_s': 80.0}]}}
    monkeypatch.setattr(gc, 'run_system', lambda name, cmd, piece, res, t: gc.system_rows(
        name, results['run' if name.startswith('run') else 'bench'], 900.0))
    assert gc.main(['--sizes', '20000', '100000']) == 1       # grad means off by 50 %
    out = capsys.readouterr().out
    assert 'Fake GPU' in out and "backend 'auto' -> gsplat" in out
    for title in ('== parity', '== mapper speed at 640x480', '== system at the paper preset'):
        assert title in out
    lines = out.splitlines()
    assert any('grad means' in ln and 'False' in ln for ln in lines)
    assert any(ln.split()[:3] == ['20000', 'torch', '50'] for ln in lines)
    assert any(ln.split()[:3] == ['100000', 'gsplat', '10'] for ln in lines)
    assert any('23.5' in ln and 'system' in ln for ln in lines)
    assert any('3DGS' in ln and '31.2' in ln and 'mapper it/s' in ln for ln in lines)
    # Out of budget: every part that has not run says so, and the table still comes out.
    assert gc.main(['--budget-s', '0', '--sizes', '20000']) == 1
    out = capsys.readouterr().out
    assert out.count('skipped: time budget') == 4                # 2 speed rows, 2 runs

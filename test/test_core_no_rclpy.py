"""The core never imports rclpy, and tracking and mapping never import each other (DESIGN §1).

Every module under the core packages is discovered from the file system (no imports in
this process), so new modules are covered without editing this test.
"""
import json
import os
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / 'mmdslam_ros'
CORE_TOP_LEVEL = ['mmdslam_ros', 'mmdslam_ros.camera', 'mmdslam_ros.geometry',
                  'mmdslam_ros.frame', 'mmdslam_ros.keyframe', 'mmdslam_ros.config',
                  'mmdslam_ros.ros_env', 'mmdslam_ros.cli']
CORE_PACKAGES = ['tracking', 'mapping', 'datasets', 'evaluation']

# Imports each module in turn and reports, for each, the watched modules it pulled in.
PROBE = r'''
import importlib, json, sys
watched = sys.argv[1].split(',')
report = {}
for name in sys.argv[2:]:
    try:
        importlib.import_module(name)
    except Exception as exc:
        report[name] = {'error': f'{type(exc).__name__}: {exc}'}
        continue
    report[name] = {'loaded': sorted(m for m in sys.modules
                                     if any(m == w or m.startswith(w + '.') for w in watched))}
print(json.dumps(report))
'''


def modules_under(subpackage: str) -> list[str]:
    """List a subpackage and every module below it, found on disk without importing."""
    found = [f'mmdslam_ros.{subpackage}']

    def walk(path: Path, prefix: str):
        for info in pkgutil.iter_modules([str(path)]):
            name = f'{prefix}.{info.name}'
            found.append(name)
            if info.ispkg:
                walk(path / info.name, name)

    walk(PACKAGE / subpackage, f'mmdslam_ros.{subpackage}')
    return found


def probe(modules: list[str], watched: list[str]) -> dict:
    """Import `modules` in a fresh interpreter; return {module: loaded watched modules}."""
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join([str(ROOT), env.get('PYTHONPATH', '')])
    env.setdefault('OMP_NUM_THREADS', '1')
    proc = subprocess.run([sys.executable, '-c', PROBE, ','.join(watched), *modules],
                          capture_output=True, text=True, env=env, cwd=str(ROOT), timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    errors = {m: r['error'] for m, r in report.items() if 'error' in r}
    assert not errors, f'core modules failed to import: {errors}'
    return {m: r['loaded'] for m, r in report.items()}


def test_discovery_finds_the_core_modules():
    found = modules_under('evaluation')
    assert 'mmdslam_ros.evaluation.ate' in found
    assert 'mmdslam_ros.evaluation.image_metrics' in found


def test_no_core_module_imports_rclpy():
    modules = CORE_TOP_LEVEL + [m for p in CORE_PACKAGES for m in modules_under(p)]
    loaded = probe(modules, ['rclpy'])
    # Modules are imported in order, so the first one reporting rclpy is the culprit.
    culprits = [m for m in modules if loaded[m]]
    assert not culprits, f'{culprits[0]} imports rclpy (core must stay ROS-free)'


@pytest.mark.parametrize('package, forbidden', [('tracking', 'mapping'),
                                                ('mapping', 'tracking')])
def test_tracking_and_mapping_do_not_import_each_other(package, forbidden):
    modules = modules_under(package)
    loaded = probe(modules, [f'mmdslam_ros.{forbidden}', 'rclpy'])
    culprits = [m for m in modules if loaded[m]]
    assert not culprits, (f'{culprits[0]} pulls in {loaded[culprits[0]]}; '
                          f'{package}/ must not import {forbidden}/ (they share only '
                          'mmdslam_ros.keyframe)')

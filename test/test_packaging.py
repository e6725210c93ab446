"""The ament_python package: package.xml and a colcon build of a copy of the repository."""
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = 'mmdslam_ros'
EXEC_DEPENDS = {'rclpy', 'sensor_msgs', 'geometry_msgs', 'visualization_msgs', 'nav_msgs',
                'std_msgs', 'std_srvs', 'rosgraph_msgs', 'diagnostic_msgs', 'tf2_ros', 'launch',
                'launch_ros', 'ament_index_python'}
EXECUTABLES = ['tracker', 'mapper', 'replay', 'mmdslam']
# Build outputs, caches and local results (as .gitignore) stay out of the copy.
NOT_COPIED = ('.venv', '.git', 'build', 'install', 'log', 'results', '.pytest_cache',
              '.ruff_cache', '__pycache__', '*.egg-info', '*.pyc')


def test_package_xml_is_a_format_3_ament_python_package():
    root = ET.parse(ROOT / 'package.xml').getroot()
    assert root.tag == 'package' and root.get('format') == '3'
    assert root.findtext('name') == PACKAGE
    assert root.findtext('version')
    assert root.find('maintainer') is not None and root.findtext('license')
    assert root.findtext('export/build_type') == 'ament_python'
    exec_depends = {e.text.strip() for e in root.findall('exec_depend')}
    assert EXEC_DEPENDS <= exec_depends, f'missing exec_depend: {EXEC_DEPENDS - exec_depends}'
    assert (ROOT / 'resource' / PACKAGE).is_file()


@pytest.fixture(scope='module')
def colcon_install(tmp_path_factory):
    """Build a copy of the repository with colcon; return the install base."""
    try:
        import colcon_core  # noqa: F401
        import colcon_ros  # noqa: F401
    except ImportError as exc:
        pytest.skip(f'colcon is not installed ({exc}); pip install colcon-core colcon-ros '
                    'colcon-python-setup-py')
    colcon = Path(sys.executable).with_name('colcon')
    if not colcon.exists():
        pytest.skip(f'colcon importable but its command is not next to {sys.executable}')
    work = tmp_path_factory.mktemp('colcon')
    src = work / 'src' / PACKAGE
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(*NOT_COPIED))
    env = dict(os.environ)
    env.pop('PYTHONPATH', None)
    env['COLCON_HOME'] = str(work / 'colcon_home')  # no user colcon defaults or mixins
    cmd = [str(colcon), 'build', '--base-paths', str(work / 'src'),
           '--build-base', str(work / 'build'), '--install-base', str(work / 'install'),
           '--event-handlers', 'console_direct-']
    try:  # the build of this small package takes a few seconds; bound the whole test
        proc = subprocess.run(cmd, cwd=str(work), env=env, capture_output=True, text=True,
                              timeout=50)
    except subprocess.TimeoutExpired:
        pytest.fail(f'colcon build took more than 50 s: {" ".join(cmd)}')
    log = (proc.stdout + proc.stderr)[-4000:]
    assert proc.returncode == 0, f'colcon build failed:\n{log}'
    return work / 'install'


def test_colcon_build_installs_executables_and_shared_files(colcon_install):
    base = colcon_install / PACKAGE
    for name in EXECUTABLES:
        exe = base / 'lib' / PACKAGE / name
        assert exe.is_file(), f'{exe} not installed (setup.cfg install_scripts?)'
        assert os.access(exe, os.X_OK), f'{exe} is not executable'
    share = base / 'share' / PACKAGE
    assert (share / 'package.xml').is_file()
    assert (share / 'config' / 'fastdds_localhost.xml').is_file()
    for name in ('slam.launch.py', 'realsense.launch.py', 'bag.launch.py'):
        assert (share / 'launch' / name).is_file(), f'launch/{name} not installed'
    assert (share / 'rviz' / 'mmdslam.rviz').is_file()
    assert (base / 'share' / 'ament_index' / 'resource_index' / 'packages' / PACKAGE).is_file()


def test_installed_mmdslam_command_runs(colcon_install):
    base = colcon_install / PACKAGE
    site = base / 'lib' / f'python{sys.version_info.major}.{sys.version_info.minor}' \
        / 'site-packages'
    assert (site / PACKAGE / '__init__.py').is_file()
    # Data the code loads at run time: loop closing's vocabulary, the C++ rasteriser sources,
    # and the paper preset.
    assert (site / PACKAGE / 'tracking' / 'data' / 'orb_vocabulary.npz').is_file()
    assert list((site / PACKAGE / 'mapping' / 'csrc').glob('*.cpp'))
    assert (base / 'share' / PACKAGE / 'config' / 'presets' / 'paper.yaml').is_file()
    env = dict(os.environ)
    env['PYTHONPATH'] = str(site)
    proc = subprocess.run([str(base / 'lib' / PACKAGE / 'mmdslam'), '--help'], env=env,
                          capture_output=True, text=True, timeout=30, cwd=str(colcon_install))
    assert proc.returncode == 0, proc.stderr
    assert 'eval' in proc.stdout
    # The command ran the installed copy, not the source tree.
    where = subprocess.run([sys.executable, '-c',
                            'import mmdslam_ros; print(mmdslam_ros.__file__)'],
                           env=env, capture_output=True, text=True, timeout=30,
                           cwd=str(colcon_install))
    assert Path(where.stdout.strip()).resolve().is_relative_to(site.resolve())

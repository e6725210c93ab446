"""`mmdslam bench reference`: Open3D's trackers on the bench sequences, and its absence."""
import sys

import numpy as np
import pytest

from mmdslam_ros import cli
from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence
from mmdslam_ros.evaluation import bench_reference
from mmdslam_ros.evaluation.ate import ate_rmse


def test_without_open3d_the_command_names_the_install_and_exits_2(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, 'open3d', None)    # `import open3d` raises ImportError
    assert cli.main(['bench', 'reference', '--scenes', 'atlanta_room', '--frames', '3']) == 2
    err = capsys.readouterr().err
    assert 'Open3D is not available' in err and 'open3d-cpu==0.20.0' in err


def _open3d():
    o3d, problem = bench_reference._import_open3d()
    if o3d is None:
        pytest.skip(f'open3d is not installed here ({problem}); it is an optional '
                    'benchmark reference, not a dependency')
    return o3d


@pytest.fixture(scope='module')
def frames():
    seq = SyntheticSequence(SyntheticConfig(scene='office_boxes', width=320, height=240,
                                            n_frames=30))
    return [seq[i] for i in range(len(seq))], seq.camera


@pytest.mark.parametrize('method', ['odometry', 'tsdf'])
def test_open3d_methods_follow_the_synthetic_camera(method, frames):
    o3d = _open3d()
    frames, camera = frames
    if method == 'odometry':
        poses, failed = bench_reference.odometry(o3d, frames, camera)
    else:
        poses, failed = bench_reference.tsdf_tracking(o3d, frames, camera, voxel=0.01)
    stamps = np.array([f.stamp for f in frames])
    gt = np.array([f.gt_pose for f in frames])
    ate = ate_rmse(stamps, gt, stamps, poses).rmse
    standing = ate_rmse(stamps, gt, stamps, np.tile(np.eye(4), (len(frames), 1, 1))).rmse
    assert failed == 0
    # The camera moves several centimetres; a method that follows it is far closer than a
    # camera standing still (a wrongly chained or inverted step is not).
    assert standing > 0.02
    if method == 'tsdf':
        # Open3D's TSDF tracker follows these flat-walled rooms poorly at 320x240 (1.1 cm
        # ATE against 0.3 for the odometry, measured; its first-to-last motion is off by most
        # of the motion), so only the aligned error is checked. A step chained inverted
        # fails it.
        assert ate < 0.6 * standing
        return
    assert ate < 0.2 * standing
    # First-to-last motion in the first camera's frame (no alignment that could mirror it):
    # an inverted step fails here, where the aligned ATE can hide it.
    gt_motion = np.linalg.inv(gt[0]) @ gt[-1]
    est_motion = np.linalg.inv(poses[0]) @ poses[-1]
    error = np.linalg.norm(est_motion[:3, 3] - gt_motion[:3, 3])
    assert error < 0.2 * np.linalg.norm(gt_motion[:3, 3])


def test_the_command_prints_a_row_and_writes_the_trajectory(tmp_path, capsys):
    _open3d()
    assert cli.main(['bench', 'reference', '--scenes', 'office_boxes', '--frames', '4',
                     '--tum', '--methods', 'odometry', '--width', '160', '--height', '120',
                     '--out', str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert 'office_boxes  odometry' in out
    lines = (tmp_path / 'office_boxes-odometry' / 'trajectory.txt').read_text().splitlines()
    assert len([ln for ln in lines if ln and not ln.startswith('#')]) == 4

"""`mmdslam bench reference`: our tracker, ORB-SLAM3 and Open3D side by side; missing peers."""
import json
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from mmdslam_ros import cli
from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
from mmdslam_ros.evaluation import bench_reference
from mmdslam_ros.evaluation import orb_vocabulary as ov
from mmdslam_ros.evaluation.ate import ate_rmse

SMALL = ['--scenes', 'office_boxes', '--frames', '6', '--tum', '--width', '160',
         '--height', '120']


def test_a_peer_asked_for_but_missing_names_its_install_and_exits_2(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, 'open3d', None)    # `import open3d` raises ImportError
    monkeypatch.setitem(sys.modules, 'pyorbslam3', None)
    for method, needles in (('odometry', ('Open3D is not available', 'open3d-cpu==0.20.0')),
                            ('orbslam3', ('ORB-SLAM3 is not available',
                                          'pyorbslam3==0.1.1'))):
        assert cli.main(['bench', 'reference', *SMALL, '--methods', method]) == 2
        err = capsys.readouterr().err
        assert all(n in err for n in needles) and 'Traceback' not in err


def test_by_default_missing_peers_are_named_and_ours_still_runs(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, 'open3d', None)
    monkeypatch.setitem(sys.modules, 'pyorbslam3', None)
    assert cli.main(['bench', 'reference', *SMALL]) == 0
    captured = capsys.readouterr()
    assert 'odometry and tsdf left out' in captured.err and 'open3d-cpu' in captured.err
    assert 'orbslam3 left out' in captured.err
    assert 'office_boxes  mmdslam' in captured.out
    assert 'jump cm' in captured.out and 'target <= 3 cm' in captured.out


def test_orbslam3_without_a_vocabulary_says_how_to_get_one(capsys):
    if _orbslam3_missing():
        pytest.skip('pyorbslam3 is not installed here (optional)')
    assert cli.main(['bench', 'reference', *SMALL, '--methods', 'orbslam3']) == 2
    assert '--orbslam3-vocabulary' in capsys.readouterr().err


def _orbslam3_missing():
    from mmdslam_ros.evaluation.orbslam3_ref import import_orbslam3
    return import_orbslam3()[0] is None


def _images(folder, n, seed=0):
    import cv2
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        img = cv2.GaussianBlur(rng.integers(0, 256, (120, 160, 3), dtype=np.uint8), (3, 3), 0)
        cv2.imwrite(str(folder / f'{i:03d}.png'), img)


def test_training_leaves_out_the_images_of_a_sequence_in_the_bench(tmp_path, capsys):
    _images(tmp_path / 'data' / 'seq' / 'rgb', 3)            # the sequence evaluated
    _images(tmp_path / 'data' / 'other', 2, seed=1)          # images not in the bench
    seq = SimpleNamespace(path=tmp_path / 'data' / 'seq')
    args = SimpleNamespace(orbslam3_vocabulary=None, orbslam3_train=[tmp_path / 'data'],
                           orbslam3_max_images=50, out=tmp_path / 'out')
    path, label, digests = bench_reference.prepare_vocabulary(args, [(seq, 0)])
    record = json.loads(ov.record_path(path).read_text())
    assert [p.split('/')[-2] for p in record['images']] == ['other', 'other']
    assert '3 training images left out' in capsys.readouterr().out
    assert 'trained here' in label and len(digests) == 2
    # The vocabulary's record is checked when it is given back for the same sequence...
    given = SimpleNamespace(orbslam3_vocabulary=path, orbslam3_train=None)
    assert 'trained here on 2 images' in bench_reference.prepare_vocabulary(given,
                                                                            [(seq, 0)])[1]
    # ... and refused for a bench that evaluates the images it saw.
    seen = SimpleNamespace(path=tmp_path / 'data' / 'other')
    with pytest.raises(ValueError, match='trained on 2 images of a sequence in this bench'):
        bench_reference.prepare_vocabulary(given, [(seen, 0)])
    # A file without a record is taken and labelled so (the official ORBvoc.txt).
    plain = tmp_path / 'ORBvoc.txt'
    plain.write_text(path.read_text())
    label = bench_reference.prepare_vocabulary(
        SimpleNamespace(orbslam3_vocabulary=plain, orbslam3_train=None), [(seen, 0)])[1]
    assert 'training images unknown' in label
    only_seq = SimpleNamespace(orbslam3_vocabulary=None, out=None, orbslam3_max_images=50,
                               orbslam3_train=[tmp_path / 'data' / 'seq'])
    with pytest.raises(ValueError, match='no ORB-SLAM3 training image left'):
        bench_reference.prepare_vocabulary(only_seq, [(seq, 0)])


def test_orbslam3_row_beside_ours_and_refused_on_frames_its_vocabulary_saw(tmp_path,
                                                                          capsys):
    if _orbslam3_missing():
        pytest.skip('pyorbslam3 is not installed here (optional)')
    import cv2
    # Training images: the very frames the bench will render for atlanta_room.
    seq = SyntheticSequence(noisy(SyntheticConfig('atlanta_room', 320, 240, 6)))
    (tmp_path / 'frames').mkdir()
    for i in range(len(seq)):
        cv2.imwrite(str(tmp_path / 'frames' / f'{i}.png'),
                    cv2.cvtColor(seq[i].color, cv2.COLOR_RGB2BGR))
    assert cli.main(['bench', 'reference', '--scenes', 'atlanta_room', 'office_boxes',
                     '--frames', '6', '--tum', '--width', '320', '--height', '240',
                     '--methods', 'mmdslam', 'orbslam3', '--orbslam3-train',
                     str(tmp_path / 'frames'), '--out', str(tmp_path / 'out')]) == 0
    captured = capsys.readouterr()
    assert 'atlanta_room orbslam3: no row: its vocabulary was trained on 6 frames' \
        in captured.err
    table = captured.out.split('\n\n')[-1]
    assert 'office_boxes  orbslam3' in table and 'office_boxes  mmdslam' in table
    assert 'atlanta_room  mmdslam' in table and 'atlanta_room  orbslam3' not in table
    assert 'orbslam3 vocabulary: trained here' in captured.out
    rows = json.loads((tmp_path / 'out' / 'results.json').read_text())['rows']
    ours, orb = (next(r for r in rows if r['sequence'] == 'office_boxes'
                      and r['method'] == m) for m in ('mmdslam', 'orbslam3'))
    assert orb['lost'] == 0 and orb['untracked'] == 0
    assert ours['fps_x_orb3'] == pytest.approx(ours['fps'] / orb['fps'])
    assert ours['ate_x_orb3'] == pytest.approx(ours['ate_cm'] / orb['ate_cm'])
    assert orb['fps_x_orb3'] == pytest.approx(1.0)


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


def test_runs_repeat_each_method_and_print_the_median(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, 'open3d', None)
    assert cli.main(['bench', 'reference', *SMALL, '--methods', 'mmdslam', '--runs', '0']) == 2
    assert '--runs must be >= 1' in capsys.readouterr().err
    assert cli.main(['bench', 'reference', *SMALL, '--methods', 'mmdslam', '--runs', '2',
                     '--out', str(tmp_path)]) == 0
    assert 'median over 2 runs' in capsys.readouterr().out
    data = json.loads((tmp_path / 'results.json').read_text())
    runs = data['runs']
    assert [r['run'] for r in runs] == [0, 1] and len(data['rows']) == 1
    summary = data['rows'][0]
    assert summary['runs'] == 2 and summary['method'] == 'mmdslam'
    ates = sorted(r['ate_cm'] for r in runs)
    assert summary['ate_cm'] == pytest.approx(np.median(ates))
    assert summary['ate_cm_min'] == pytest.approx(ates[0])

"""ORB-SLAM3 as a bench peer: it follows a synthetic camera, and a wrong depth scale fails it.

Skipped without the optional `pyorbslam3==0.1.1` wheel; the vocabulary is trained here on
frames of another synthetic scene than the one tracked.
"""
import numpy as np
import pytest

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence
from mmdslam_ros.evaluation import orb_vocabulary as ov
from mmdslam_ros.evaluation import orbslam3_ref
from mmdslam_ros.evaluation.ate import ate_rmse


def test_settings_follow_the_tum_rgbd_examples():
    cam = SyntheticSequence(SyntheticConfig('office_boxes', 320, 240, 2)).camera
    text = orbslam3_ref.settings_text(cam, fps=30, depth_map_factor=1.0)
    for line in ('ORBextractor.nFeatures: 1000', 'ORBextractor.scaleFactor: 1.2',
                 'ORBextractor.nLevels: 8', 'ORBextractor.iniThFAST: 20',
                 'ORBextractor.minThFAST: 7', 'Stereo.ThDepth: 40.0',
                 'RGBD.DepthMapFactor: 1.0', f'Camera1.fx: {float(cam.fx)!r}',
                 f'Stereo.b: {40.0 / cam.fx!r}', 'Camera.width: 320'):
        assert line in text.splitlines()


@pytest.fixture(scope='module')
def setup(tmp_path_factory):
    orb, problem = orbslam3_ref.import_orbslam3()
    if orb is None:
        pytest.skip(f'pyorbslam3 is not installed here ({problem}); it is an optional '
                    'benchmark reference, not a dependency')
    train = SyntheticSequence(SyntheticConfig('atlanta_room', 320, 240, 40, seed=3))
    per_image = [ov.descriptors(train[i].color) for i in range(0, 40, 4)]
    vocabulary = tmp_path_factory.mktemp('voc') / 'voc.txt'
    ov.train(per_image).write(vocabulary)
    seq = SyntheticSequence(SyntheticConfig('office_boxes', 320, 240, 30))
    return orb, vocabulary, [seq[i] for i in range(len(seq))], seq.camera


def _errors(frames, result):
    stamps = np.array([f.stamp for f in frames])
    gt = np.array([f.gt_pose for f in frames])
    ate = ate_rmse(stamps, gt, result['stamps'], result['poses']).rmse
    standing = ate_rmse(stamps, gt, stamps, np.tile(np.eye(4), (len(frames), 1, 1))).rmse
    # First-to-last motion in the first camera's frame: no alignment that could hide it.
    gt_motion = np.linalg.inv(gt[0]) @ gt[-1]
    est_motion = np.linalg.inv(result['poses'][0]) @ result['poses'][-1]
    motion_error = np.linalg.norm(est_motion[:3, 3] - gt_motion[:3, 3])
    return ate, standing, motion_error / np.linalg.norm(gt_motion[:3, 3])


def test_orbslam3_follows_the_synthetic_camera(setup):
    orb, vocabulary, frames, camera = setup
    result = orbslam3_ref.track(orb, frames, camera, vocabulary)
    ate, standing, motion = _errors(frames, result)
    assert len(result['stamps']) == len(frames) and result['lost'] == 0
    assert standing > 0.02              # the camera moves a few centimetres
    assert ate < 0.4 * standing and motion < 0.3, (ate, standing, motion)


def test_a_wrong_depth_scale_fails_it(setup):
    orb, vocabulary, frames, camera = setup
    # DepthMapFactor 1000 reads metres as millimetres: every point 1000 times too close.
    result = orbslam3_ref.track(orb, frames, camera, vocabulary, depth_map_factor=1000.0)
    if len(result['stamps']) < 3:
        return                           # lost from the start: failed as it should
    ate, standing, motion = _errors(frames, result)
    assert ate > 0.7 * standing or motion > 0.5, (ate, standing, motion)


def test_a_crash_in_orbslam3_is_a_named_error(setup, tmp_path):
    _, _, frames, camera = setup
    bad = tmp_path / 'not_a_vocabulary.txt'
    bad.write_text('hello\n')
    # ORB-SLAM3 ends its process on such a file; the child's end is reported instead.
    with pytest.raises(RuntimeError, match='ORB-SLAM3 stopped without a trajectory'):
        orbslam3_ref.track_isolated(frames[:3], camera, bad)

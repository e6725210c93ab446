"""The per-frame jump metric: |estimated motion − true motion| between consecutive frames."""
import numpy as np
import pytest

from mmdslam_ros.evaluation.jumps import TARGET_M, frame_jumps
from mmdslam_ros.geometry import so3_exp


def _trajectory(n=40):
    t = np.arange(n) / 30.0
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        poses[i, :3, :3] = so3_exp(np.array([0.0, 0.02 * i, 0.01 * i]))
        poses[i, :3, 3] = [0.01 * i, 0.002 * i ** 1.5, 0.0]
    return t, poses


def _moved(poses):
    """The same trajectory in another world frame (what an estimate without alignment is)."""
    W = np.eye(4)
    W[:3, :3] = so3_exp(np.array([0.3, -1.1, 0.7]))
    W[:3, 3] = [2.0, -1.0, 0.5]
    return W @ poses


def test_a_perfect_estimate_in_any_world_frame_has_no_jump():
    t, gt = _trajectory()
    result = frame_jumps(t, gt, t, _moved(gt))
    assert len(result.jumps) == len(t) - 1
    assert result.max < 1e-9
    np.testing.assert_allclose(result.true_motion[0], 0.01 * np.hypot(1, 0.2), rtol=1e-6)


def test_a_planted_jump_is_found_with_its_size_and_stamp():
    t, gt = _trajectory()
    est = _moved(gt)
    est[17, :3, 3] += [0.0, 0.05, 0.0]        # one frame 5 cm off, in the world
    result = frame_jumps(t, gt, t, est)
    assert result.max == pytest.approx(0.05, rel=1e-6)
    assert result.at in (t[17], t[18])        # into the bad frame and back out of it
    worst = list(t[1:]).index(result.at)      # the true motion of that very pair
    assert result.true_at == pytest.approx(result.true_motion[worst])
    assert result.over(TARGET_M) == 2 and result.over(0.06) == 0
    assert np.sum(result.jumps > 1e-9) == 2


def test_a_lost_frame_pairs_its_neighbours_and_unassociated_stamps_give_nothing():
    t, gt = _trajectory()
    keep = np.ones(len(t), bool)
    keep[10:13] = False                       # three frames without a pose
    result = frame_jumps(t, gt, t[keep], _moved(gt)[keep])
    assert len(result.jumps) == keep.sum() - 1 and result.max < 1e-9
    assert result.true_motion.max() > 2.5 * np.median(result.true_motion)
    none = frame_jumps(t, gt, t + 5.0, gt)
    assert len(none.jumps) == 0 and none.max == 0.0
    with pytest.raises(ValueError, match='frame_jumps'):
        frame_jumps(t, gt, t[:3], gt)

"""Training schedule: wall-clock budget with bounded lag, pyramid levels, Mapper.train_for."""
import numpy as np
import pytest
import torch

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence
from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.mapping import schedule
from mmdslam_ros.mapping.config import MapperConfig
from mmdslam_ros.mapping.mapper import Mapper


def test_budget_grants_per_keyframe_and_spends():
    b = schedule.TrainBudget(per_keyframe_s=0.5, max_lag_keyframes=3)
    assert b.done()
    b.add_keyframe()
    assert b.owed_s == pytest.approx(0.5) and not b.done()
    b.spend(0.2)
    assert b.owed_s == pytest.approx(0.3)
    b.spend(1.0)             # training beyond what is owed is free time
    assert b.done() and b.owed_s == 0.0 and b.spent_s == pytest.approx(1.2)


def test_budget_lag_is_bounded_when_keyframes_come_faster_than_training():
    b = schedule.TrainBudget(per_keyframe_s=1.0, max_lag_keyframes=3)
    worst = 0.0
    for _ in range(50):          # a keyframe every step, 0.25 s of training in between
        b.add_keyframe()
        worst = max(worst, b.lag_keyframes())
        b.spend(0.25)
    assert worst <= 3.0 + 1e-9
    # What is owed never exceeds the cap, so the tail after the last keyframe is bounded.
    assert b.owed_s <= b.cap_s
    assert b.dropped_s == pytest.approx(b.keyframes * 1.0 - b.granted_s)
    assert b.granted_s - b.spent_s == pytest.approx(b.owed_s)


def test_a_correction_grant_reowes_moved_keyframes_within_the_cap():
    b = schedule.TrainBudget(per_keyframe_s=0.5, max_lag_keyframes=4)
    b.add_keyframe()
    b.spend(0.5)
    b.grant(3)                    # three keyframes moved
    assert b.owed_s == pytest.approx(1.5) and b.keyframes == 1
    b.grant(40)                   # the whole trajectory moved: still at most the cap
    assert b.owed_s == pytest.approx(b.cap_s) == pytest.approx(2.0)
    assert b.granted_s - b.spent_s == pytest.approx(b.owed_s)


def test_budget_rejects_bad_values():
    with pytest.raises(ValueError, match='max_lag_keyframes'):
        schedule.TrainBudget(1.0, 0)
    with pytest.raises(ValueError, match='per_keyframe_s'):
        schedule.TrainBudget(-1.0, 2)


def test_pyramid_goes_coarse_to_fine_then_mostly_one_level_below_full():
    rng = np.random.default_rng(0)
    first = [schedule.pyramid_level(k, 3, 2, 0.25, rng) for k in range(4)]
    assert first == [2, 2, 1, 1]
    later = np.array([schedule.pyramid_level(k, 3, 2, 0.25, rng) for k in range(4, 4004)])
    assert set(later.tolist()) == {0, 1}
    assert abs((later == 0).mean() - 0.25) < 0.03
    assert schedule.pyramid_level(0, 1, 2, 0.25, rng) == 0       # no pyramid
    assert schedule.pyramid_scales(1.0, 3) == [1.0, 0.5, 0.25]


@pytest.fixture(scope='module')
def seq():
    torch.set_num_threads(1)
    return SyntheticSequence(SyntheticConfig(scene='atlanta_room', width=64, height=48,
                                             n_frames=10, seed=0))


def _kf(seq, i):
    f = seq[i]
    return Keyframe(i, f.stamp, f.color, f.depth, f.camera, f.gt_pose)


def test_train_for_spends_the_keyframe_budget_and_stops(seq):
    mapper = Mapper(MapperConfig(keyframe_budget_s=0.3, max_lag_keyframes=2), device='cpu')
    for i in (0, 3, 6):              # 0.9 s granted, but the cap keeps 0.6 s at most
        mapper.add_keyframe(_kf(seq, i))
    n = mapper.train_for(60.0)
    st = mapper.stats()
    assert n > 0 and mapper.budget_done()
    assert st['budget_left_s'] == 0.0
    # Inserting the three at once owes at most max_lag_keyframes * budget.
    assert st['budget_granted_s'] <= 0.6 + 1e-9 and st['budget_dropped_s'] >= 0.3 - 1e-9
    assert st['budget_spent_s'] >= st['budget_granted_s']
    assert sum(st['iterations_per_level']) == st['iterations'] == n
    assert mapper.train_for(60.0) == 0       # nothing owed: returns at once
    assert mapper.train_for(0.05, idle=True) >= 1   # idle time trains anyway


def test_time_the_trainer_is_off_the_cpu_is_not_charged_to_the_budget(seq, monkeypatch):
    """A mapper niced below the live tracker waits for a core; that wait is not training,
    so it must stay owed (and be trained later) instead of using up the budget."""
    import time

    from mmdslam_ros.mapping import training
    mapper = Mapper(MapperConfig(keyframe_budget_s=0.3, max_lag_keyframes=2), device='cpu')
    mapper.add_keyframe(_kf(seq, 0))
    step = training.train_step

    def preempted(*args, **kwargs):
        time.sleep(0.1)            # off the CPU, as when the scheduler runs the tracker
        return step(*args, **kwargs)
    monkeypatch.setattr(training, 'train_step', preempted)
    t0 = time.perf_counter()
    n = mapper.train_for(0.35)
    wall = time.perf_counter() - t0
    st = mapper.stats()
    assert n >= 3 and wall >= 0.3
    assert st['budget_spent_s'] < 0.5 * wall and st['budget_left_s'] > 0
    assert not mapper.budget_done()


def test_pyramid_levels_are_half_size_each(seq):
    mapper = Mapper(MapperConfig(train_scale=1.0, pyramid_levels=3), device='cpu')
    mapper.add_keyframe(_kf(seq, 0))
    mapper.apply_pending()
    sizes = [tuple(c.shape[:2]) for _, c, _ in mapper.views[0].pyramid]
    assert sizes == [(48, 64), (24, 32), (12, 16)]
    cams = [cam for cam, _, _ in mapper.views[0].pyramid]
    assert cams[1].fx == pytest.approx(cams[0].fx / 2)

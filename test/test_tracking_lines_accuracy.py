"""Lines make the tracker more accurate where points are scarce (paper §III-A, Table III PLFC).

A low-texture room (plain walls, a few posters and painted lines) tracked end to end,
local mapping inline and seeds fixed so that each run is repeatable: the ATE with the
line terms (eqs. 3-6) must be clearly below the ATE of the same tracker with lines off,
summed over four seeds (one 2 s run is noisy; four of them are not).
"""
import numpy as np
import pytest

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
from mmdslam_ros.evaluation.ate import ate_rmse
from mmdslam_ros.evaluation.bench_tracking import seed_everything, tracker_config
from mmdslam_ros.tracking.tracker import Tracker

N_FRAMES = 60
SEEDS = (0, 1, 2, 3)


def track_ate(seq, frames, use_lines):
    seed_everything(0)
    tracker = Tracker(seq.camera, tracker_config([], use_lines, deterministic=True))
    try:
        results = [tracker.track(f) for f in frames]
    finally:
        tracker.close()
    assert all(r.state in ('initialised', 'ok') for r in results)
    stamps, poses = tracker.trajectory()
    ate = ate_rmse(seq.stamps, seq.gt_poses, stamps, poses)
    assert ate.n_matched == len(frames)
    return ate.rmse, tracker.stats


@pytest.fixture(scope='module')
def ates():
    out = {}
    for seed in SEEDS:
        seq = SyntheticSequence(noisy(SyntheticConfig('lowtex_lines', 320, 240, N_FRAMES,
                                                      seed=seed)))
        frames = [seq[i] for i in range(len(seq))]
        on, stats_on = track_ate(seq, frames, True)
        off, stats_off = track_ate(seq, frames, False)
        assert stats_on['line_residuals'] > 10 * N_FRAMES and stats_off['lines_matched'] == 0
        out[seed] = (on, off)
    return out


def test_lines_lower_the_ate_on_a_low_texture_room(ates):
    # Measured (320x240, 60 frames, inline local BA), cm with / without lines: seed 0
    # 0.33 / 0.42, seed 1 0.24 / 0.40, seed 2 0.44 / 0.38, seed 3 0.34 / 0.48; summed
    # 1.35 / 1.68 (ratio 0.80). With the line terms weighted 0 the ratio is 1. (Before
    # the motion prior: summed 1.95 / 2.93; the prior helps the point-only fit most.)
    on = np.array([ates[s][0] for s in SEEDS])
    off = np.array([ates[s][1] for s in SEEDS])
    report = ', '.join(f'seed {s}: {100 * a:.3f} / {100 * b:.3f} cm'
                       for s, a, b in zip(SEEDS, on, off))
    assert on.sum() < 0.88 * off.sum(), report
    assert np.median(on / off) < 0.9, report
    assert on.max() < 0.01, report  # and the tracker stays accurate

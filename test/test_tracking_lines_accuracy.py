"""Lines make the tracker more accurate where points are scarce (paper §III-A, Table III PLFC).

A low-texture room (plain walls, a few posters and painted lines) tracked end to end,
local mapping inline and seeds fixed so that each run is repeatable: the ATE with the
line terms (eqs. 3-6) must be clearly below the ATE of the same tracker with lines off,
on every seed and on average.
"""
import numpy as np
import pytest

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
from mmdslam_ros.evaluation.ate import ate_rmse
from mmdslam_ros.evaluation.bench_tracking import seed_everything, tracker_config
from mmdslam_ros.tracking.tracker import Tracker

N_FRAMES = 60
SEEDS = (0, 1)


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
    # Measured (320x240, 60 frames, inline local BA): seed 0 0.62 vs 1.05 cm, seed 1 0.38
    # vs 0.74 cm, i.e. lines remove ~40% of the error; losing the line terms or breaking
    # them (pairing, image term) brings the two together.
    ratios = []
    for seed, (on, off) in ates.items():
        assert on < 0.85 * off, f'seed {seed}: ATE {100 * on:.3f} cm with lines, ' \
                                f'{100 * off:.3f} cm without'
        ratios.append(on / off)
    assert np.mean(ratios) < 0.75
    assert max(on for on, _ in ates.values()) < 0.01  # and the tracker stays accurate

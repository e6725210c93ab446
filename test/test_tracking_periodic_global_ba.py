"""Global BA without a loop, on a growing map (LoopConfig.global_ba_growth)."""
from types import SimpleNamespace

import pytest

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
from mmdslam_ros.tracking.config import LoopConfig, TrackerConfig
from mmdslam_ros.tracking.loop_closing import LoopCloser
from mmdslam_ros.tracking.tracker import Tracker


def _due(growth, min_kf, last, kf_id):
    fake = SimpleNamespace(cfg=LoopConfig(global_ba_growth=growth,
                                          global_ba_min_keyframes=min_kf),
                           _last_gba_kf=last)
    return LoopCloser._global_ba_due(fake, kf_id)


def test_the_schedule_is_geometric_with_a_least_gap_and_off_at_zero():
    assert not _due(1.5, 20, 0, 19) and _due(1.5, 20, 0, 20)
    assert not _due(1.5, 20, 20, 39) and _due(1.5, 20, 20, 40)
    assert not _due(1.5, 20, 100, 149) and _due(1.5, 20, 100, 150)   # growth, not the gap
    assert not _due(0.0, 20, 0, 1000)


@pytest.mark.parametrize('growth', [1.5, 0.0])
def test_a_map_without_loops_gets_global_bas_as_it_grows(growth):
    seq = SyntheticSequence(noisy(SyntheticConfig('office_boxes', 320, 240, 90)))
    cfg = TrackerConfig().replace(local_mapping_thread=False, global_ba_growth=growth,
                                  global_ba_min_keyframes=4)
    tracker = Tracker(seq.camera, cfg)
    for i in range(len(seq)):
        tracker.track(seq[i])
    tracker.close()
    stats = tracker.backend.stats()
    assert stats['loops_accepted'] == 0
    n_kf = tracker.stats['keyframes']
    assert n_kf >= 9                      # due at keyframes 4 and 8
    if growth == 0.0:
        assert stats['global_ba_count'] == 0
        return
    expected, last = 0, 0
    for kf_id in range(n_kf):
        if kf_id >= max(last + 4, growth * last):
            expected, last = expected + 1, kf_id
    assert stats['global_ba_count'] == expected >= 2
    assert stats['global_ba_ms'] > 0

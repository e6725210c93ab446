"""`mmdslam run --no-ros` (pipeline.plain): the final global BA runs and is reported."""
import pytest

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
from mmdslam_ros.pipeline.plain import run_slam
from mmdslam_ros.tracking.config import TrackerConfig


@pytest.mark.parametrize('final_ba', [True, False])
def test_final_global_ba_after_the_last_frame(tmp_path, final_ba):
    seq = SyntheticSequence(noisy(SyntheticConfig(width=160, height=120, n_frames=30,
                                                  fps=10.0)))
    res = run_slam(seq, TrackerConfig(), None, tmp_path, use_mapper=False, progress=False,
                   final_ba=final_ba)
    assert res['frames_tracked'] == 30 and res['keyframes'] >= 2
    ba = res['final_global_ba']
    if not final_ba:
        assert ba is None and res['tracker_stats']['global_ba_count'] == 0
        return
    assert ba['ok'] and ba['keyframes'] == res['keyframes'], ba
    assert ba['final_cost'] <= ba['initial_cost']
    assert res['tracker_stats']['global_ba_count'] >= 1
    assert res['ate_rmse_m'] < 0.05

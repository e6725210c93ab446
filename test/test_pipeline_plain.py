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


def test_refinement_trains_every_keyframe_for_the_given_time_after_the_budget(tmp_path):
    from mmdslam_ros.mapping.config import MapperConfig
    seq = SyntheticSequence(noisy(SyntheticConfig(width=160, height=120, n_frames=12,
                                                  fps=10.0)))
    cfg = MapperConfig(keyframe_budget_s=0.0, iterations_per_keyframe=2)
    runs = {s: run_slam(seq, TrackerConfig(), cfg, tmp_path / f'r{s}', progress=False,
                        final_ba=False, refine_s=s) for s in (0.0, 1.5)}
    plain, refined = runs[0.0], runs[1.5]
    assert 'refine_iterations' not in plain
    assert refined['refine_iterations'] > 0 and refined['refine_s'] >= 1.5
    assert refined['mapper_iterations'] == plain['mapper_iterations']   # the budget alike
    assert refined['psnr_db'] > plain['psnr_db']


def test_the_end_of_the_refinement_settles_the_map():
    # --settle-share: the refinement's last share neither adds nor removes Gaussians.
    from mmdslam_ros.pipeline.plain import _refine

    class Recorder:
        refine_all_keyframes = settled = False

        def __init__(self):
            self.calls = []

        def train_for(self, seconds, idle=False):
            self.calls.append((round(seconds, 6), self.settled, self.refine_all_keyframes))
            return 3
    for share, calls in ((0.0, [(2.0, False, True)]),
                         (0.25, [(1.5, False, True), (0.5, True, True)]),
                         (1.0, [(2.0, True, True)])):
        mapper, timing = Recorder(), {}
        _refine(mapper, 2.0, timing, share)
        assert mapper.calls == calls and timing['refine_iterations'] == 3 * len(calls)

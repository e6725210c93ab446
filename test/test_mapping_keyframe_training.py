"""`schedule.KeyframeTraining`: the one training-budget rule of the plain and node paths."""
import math

from mmdslam_ros.mapping.config import MapperConfig
from mmdslam_ros.mapping.schedule import KeyframeTraining


class _Mapper:
    """Records what it is asked to train; `done` stands for the wall-clock budget."""

    def __init__(self):
        self.calls, self.done = [], True

    def train(self, n):
        self.calls.append(('train', n))

    def train_for(self, max_s, idle=False):
        self.calls.append(('train_for', max_s, idle))
        return 3

    def budget_done(self):
        return self.done


def test_iteration_budget_is_owed_per_keyframe_and_paid_in_chunks_or_at_once():
    t = KeyframeTraining(MapperConfig(keyframe_budget_s=0.0, iterations_per_keyframe=5))
    m = _Mapper()
    assert t.iterations_for(3) == 15 and t.owed(m) == 0
    t.keyframe_added()
    t.keyframe_added()
    assert t.owed(m) == 10
    assert t.train(m, chunk=4) == 4 and t.owed(m) == 6          # the node: a chunk
    assert t.train(m) == 6 and t.owed(m) == 0                    # the plain path: all
    assert t.train(m, chunk=4) == 0                              # nothing owed, not idle
    assert t.train(m, chunk=4, idle=True) == 4 and t.owed(m) == 0   # free time
    assert t.train(m, idle=True) == 0                            # no chunk: nothing free
    assert m.calls == [('train', 4), ('train', 6), ('train', 4)]
    assert t.iterations == 14


def test_wall_clock_budget_is_the_mappers_own_account():
    t, m = KeyframeTraining(MapperConfig(keyframe_budget_s=0.5)), _Mapper()
    t.keyframe_added()                  # the mapper books the seconds, not this rule
    assert t.iterations_for(4) == 0 and t.owed(m) == 0
    m.done = False
    assert t.owed(m) == 1
    assert t.train(m, chunk=7, max_s=0.25, idle=True) == 3
    assert t.train(m) == 3
    assert m.calls == [('train_for', 0.25, True), ('train_for', math.inf, False)]
    assert t.iterations == 6

"""`mmdslam run`'s wait for the mapper's tail: a lost keyframe path is sent again; the
refinement after the budget lasts its time and ends on a dead mapper."""
import time

import pytest

from mmdslam_ros.pipeline.ros import _wait_budget, _wait_refine


class FakeMapper:
    """Stands in for MapperProcess: stats with a budget spent and paths counted."""

    def __init__(self, paths_received: int):
        self.s = {'counts': {'iterations': 10, 'paths_received': paths_received},
                  'path_pending': False, 'budget_left': 0}

    def wait_stats(self, predicate, timeout_s):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if predicate(self.s):
                return True
            time.sleep(0.01)
        return False

    def count(self, name):
        return self.s['counts'].get(name, 0)

    def stats(self):
        return self.s

    def set_parameters(self, values):
        self.s.setdefault('set', []).append((time.monotonic(), values))
        return True


def test_a_lost_keyframe_path_is_sent_again_and_the_wait_ends():
    mp = FakeMapper(paths_received=5)      # the tracker sent 6: one never arrived
    sent = []

    def resend():
        sent.append(1)
        mp.s['counts']['paths_received'] += 1     # this time it arrives
    with pytest.warns(UserWarning, match='sent again 1 time'):
        n = _wait_budget(mp, 0, 6, time.monotonic() + 10, False, resend=resend,
                         resend_after_s=0.2)
    assert n == 1 and sent == [1]


def test_nothing_is_resent_while_the_mapper_still_owes_training():
    mp = FakeMapper(paths_received=5)
    mp.s['budget_left'] = 1
    sent = []
    with pytest.raises(TimeoutError, match='did not reach'):
        _wait_budget(mp, 0, 6, time.monotonic() + 1.0, False, resend=lambda: sent.append(1),
                     resend_after_s=0.2)
    assert sent == []



def test_a_mapper_that_stops_training_ends_the_wait_with_its_warnings():
    # Every step failing: the iterations stop while training is owed. The wait ends
    # after stall_s, not at the run's timeout, and says why.
    mp = FakeMapper(paths_received=6)
    mp.s['budget_left'] = 1
    mp.s['warnings'] = {'mapper_error': 12}
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match=r"stopped training at 10 of 50 .*mapper_error"):
        _wait_budget(mp, 50, 6, time.monotonic() + 30, False, stall_s=0.5)
    assert 0.5 <= time.monotonic() - t0 < 3.0

def test_all_paths_taken_needs_no_resend():
    mp = FakeMapper(paths_received=6)
    assert _wait_budget(mp, 0, 6, time.monotonic() + 5, False,
                        resend=lambda: pytest.fail('resent')) == 0


def test_the_refinement_waits_its_seconds_while_the_mapper_trains():
    mp = FakeMapper(paths_received=0)
    t0 = time.monotonic()
    _wait_refine(mp, 0.6, False)
    assert 0.6 <= time.monotonic() - t0 < 1.5
    t0 = time.monotonic()
    _wait_refine(mp, 0.0, False)
    assert time.monotonic() - t0 < 0.05



@pytest.mark.parametrize('share', [0.0, 0.5, 1.0])
def test_the_last_share_of_the_refinement_settles_the_map(share):
    mp = FakeMapper(paths_received=0)
    t0 = time.monotonic()
    _wait_refine(mp, 0.6, False, share)
    assert 0.6 <= time.monotonic() - t0 < 1.5
    sets = mp.s.get('set', [])
    if share == 0:
        assert sets == []                                  # edits to the end
        return
    (t, values), = sets                                    # settled once, on time
    assert values == {'settle': True}
    assert 0.6 * (1 - share) <= t - t0 < 0.6 * (1 - share) + 0.1

def test_a_mapper_dying_during_the_refinement_ends_it():
    class Died(Exception):
        pass

    class Dying(FakeMapper):
        def wait_stats(self, predicate, timeout_s):
            raise Died('exit code -9')
    t0 = time.monotonic()
    with pytest.raises(Died):
        _wait_refine(Dying(0), 30.0, False)
    assert time.monotonic() - t0 < 1.0


def test_a_time_budget_top_up_reports_its_iterations_not_a_zero_total(capsys):
    # keyframe_budget_s: no iteration total. The report counts the top-up's iterations
    # and the seconds still owed, where it once read "0/0 it".
    class Training(FakeMapper):
        def wait_stats(self, predicate, timeout_s):
            self.s['counts']['iterations'] += 5
            self.s['budget_left'] = max(0.0, self.s['budget_left'] - 1.0)
            return predicate(self.s)
    mp = Training(paths_received=1)
    mp.s['budget_left'] = 3.0
    _wait_budget(mp, 0, 1, time.monotonic() + 5, True)
    err = capsys.readouterr().err
    assert 'mapper training (top-up): 15 it in' in err and 'owed_s 0.0' in err, err
    assert '/0 it' not in err

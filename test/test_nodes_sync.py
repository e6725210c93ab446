"""Colour/depth synchroniser (exact and approximate) and parameter declaration."""
import dataclasses

import numpy as np
import pytest

from mmdslam_ros.nodes.sync import StampSynchronizer

MS = 1_000_000


def test_exact_pairs_equal_stamps_only():
    s = StampSynchronizer(approximate=False, queue_size=5)
    assert s.add_color(100 * MS, 'c1') == []
    assert s.add_depth(101 * MS, 'd_off') == []
    assert s.add_depth(100 * MS, 'd1') == [(100 * MS, 'c1', 'd1')]
    assert s.counters.matched == 1


def test_approximate_pairs_within_slop_rejects_outside():
    s = StampSynchronizer(approximate=True, max_interval_s=0.02, queue_size=5)
    assert s.add_color(1000 * MS, 'c') == []
    assert s.add_depth(1030 * MS, 'd_far') == []          # 30 ms > 20 ms slop
    assert s.add_depth(1012 * MS, 'd') == [(1000 * MS, 'c', 'd')]
    # The far depth stays queued, unpaired, until the bounded queue pushes it out.
    assert s.pending() == (0, 1)


def test_approximate_picks_nearest_partner_whatever_the_arrival_order():
    rng = np.random.default_rng(0)
    color = [(i * 33 * MS, f'c{i}') for i in range(30)]
    depth = [(i * 33 * MS + int(rng.integers(-8, 9)) * MS, f'd{i}') for i in range(30)]
    events = [('c', t, x) for t, x in color] + [('d', t, x) for t, x in depth]
    for seed in range(5):
        order = np.random.default_rng(seed).permutation(len(events))
        s = StampSynchronizer(approximate=True, max_interval_s=0.015, queue_size=60)
        pairs = []
        for k in order:
            kind, t, x = events[k]
            pairs += (s.add_color if kind == 'c' else s.add_depth)(t, x)
        matched = {c: d for _, c, d in pairs}
        # Every colour pairs with its own depth (offsets < half the frame spacing).
        assert len(matched) == 30, seed
        assert all(d[1:] == c[1:] for c, d in matched.items()), seed
        # Nothing handed out twice, and every message is matched, dropped or pending.
        pending_c, pending_d = s.pending()
        assert len(matched) + s.counters.dropped_color + pending_c == 30
        assert len(matched) + s.counters.dropped_depth + pending_d == 30


def test_in_order_streams_with_depth_lagging_lose_nothing():
    s = StampSynchronizer(approximate=True, max_interval_s=0.01, queue_size=10)
    pairs = []
    for i in range(20):
        pairs += s.add_color(i * 33 * MS, i)
        if i >= 3:      # depth arrives three frames late
            pairs += s.add_depth((i - 3) * 33 * MS + 2 * MS, i - 3)
    for i in range(17, 20):
        pairs += s.add_depth(i * 33 * MS + 2 * MS, i)
    assert [c for _, c, _ in pairs] == list(range(20))
    assert all(c == d for _, c, d in pairs)
    assert s.counters.dropped_color == 0 and s.counters.dropped_depth == 0


def test_bounded_queue_drops_oldest_and_counts():
    s = StampSynchronizer(approximate=False, queue_size=3)
    for i in range(7):
        s.add_color(i * MS, i)
    assert s.pending() == (3, 0)
    assert s.counters.dropped_color == 4
    assert s.add_depth(6 * MS, 'd6') == [(6 * MS, 6, 'd6')]


def test_invalid_arguments():
    with pytest.raises(ValueError, match='queue_size'):
        StampSynchronizer(queue_size=0)
    with pytest.raises(ValueError, match='max_interval'):
        StampSynchronizer(max_interval_s=-1.0)


@dataclasses.dataclass(frozen=True)
class _Demo:
    """A tiny config for parameter tests."""

    rate: float = 2.0          # how often, Hz
    count: int = 3             # how many
    name: str = 'x'            # what to call it
    # a section comment that belongs to no field
    enabled: bool = True       # on or off
    offset: float = -1.0       # may be negative


def test_field_comments_and_value_checks():
    from mmdslam_ros.nodes import params
    comments = params.field_comments(_Demo)
    assert comments == {'rate': 'how often, Hz', 'count': 'how many',
                        'name': 'what to call it', 'enabled': 'on or off',
                        'offset': 'may be negative'}
    assert params.check_value(_Demo, 'rate', 3) is None          # int accepted for a float
    assert 'must be float' in params.check_value(_Demo, 'rate', 'fast')
    assert 'must be int' in params.check_value(_Demo, 'count', 2.5)
    assert 'must be int' in params.check_value(_Demo, 'count', True)
    assert '>= 0' in params.check_value(_Demo, 'count', -2)
    assert params.check_value(_Demo, 'offset', -5.0) is None
    assert 'outside' in params.check_value(_Demo, 'rate', 50.0, ranges={'rate': (0.1, 10)})


def test_parameters_declared_read_and_validated_on_a_node():
    import rclpy
    from rclpy.parameter import Parameter

    from mmdslam_ros.nodes import params
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node('param_test', context=context)
        cfg = params.declare_config(node, _Demo, overrides={'count': 5})
        assert cfg == _Demo(count=5)
        desc = node.describe_parameter('rate')
        assert desc.description == 'how often, Hz'
        seen = []
        params.add_validation(node, [_Demo], ranges={'rate': (0.1, 10.0)},
                              on_change=seen.append)
        ok = node.set_parameters([Parameter('rate', value=4.0)])[0]
        assert ok.successful and params.read_config(node, _Demo).rate == 4.0
        bad = node.set_parameters([Parameter('rate', value=40.0)])[0]
        assert not bad.successful and 'outside' in bad.reason
        bad = node.set_parameters([Parameter('count', value=-1)])[0]
        assert not bad.successful and 'count' in bad.reason
        assert params.read_config(node, _Demo) == _Demo(count=5, rate=4.0)
        assert seen == [{'rate': 4.0}]
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)

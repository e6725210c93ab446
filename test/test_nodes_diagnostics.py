"""/diagnostics content and levels (nodes.diagnostics) and the TF / clock / diagnostic
messages (nodes.messages); no DDS."""
import numpy as np
import pytest

from mmdslam_ros.geometry import se3_exp
from mmdslam_ros.nodes import diagnostics as d
from mmdslam_ros.nodes import messages as m

TOPICS = ('/camera/color/image_raw', '/camera/aligned_depth_to_color/image_raw',
          '/camera/color/camera_info')


def _tracker_state(state='ok', frames=0, warnings=None, color_in=None, message=''):
    counts = {'frames_in': frames, 'frames_tracked': frames, 'keyframes_sent': frames // 10,
              'color_in': frames if color_in is None else color_in, 'depth_in': frames}
    return {'state': state, 'message': message, 'counts': counts,
            'warnings': dict(warnings or {}),
            'sync': {'matched': frames, 'dropped_color': 0, 'dropped_depth': 0},
            'tracker': {'keyframes': frames // 10, 'loops_accepted': 1}}


def _status(state, prev=None, elapsed=1.0):
    return d.tracker_status(state, prev, elapsed, '/tracker', TOPICS, latency_ms=12.5,
                            memory=100.0)


def test_tracker_waiting_warns_and_names_the_topics():
    st = _status(_tracker_state('waiting', 0))
    assert st['level'] == 'WARN'
    assert TOPICS[0] in st['message'] and TOPICS[1] in st['message']


def test_tracker_images_without_camera_info_warn_then_are_an_error():
    first = _tracker_state('waiting', 0, color_in=3, warnings={'missing_camera_info': 1})
    st = _status(first, _tracker_state('waiting', 0))
    assert st['level'] == 'WARN' and TOPICS[2] in st['message']   # it may just be late
    later = _tracker_state('waiting', 0, color_in=30, warnings={'missing_camera_info': 3})
    st = _status(later, first)
    assert st['level'] == 'ERROR' and TOPICS[2] in st['message']  # a whole period without


def test_tracker_ok_reports_fps_latency_and_every_counter():
    prev = _tracker_state('ok', 100, {'invalid_depth': 2})
    now = _tracker_state('ok', 130, {'invalid_depth': 2})
    st = _status(now, prev, elapsed=2.0)
    assert st['level'] == 'OK' and '15.0 FPS' in st['message']
    v = st['values']
    assert v['fps'] == pytest.approx(15.0) and v['latency_ms'] == 12.5
    assert v['memory_mb'] == 100.0 and v['frames_tracked'] == 130
    assert v['warning_invalid_depth'] == 2 and v['tracker_loops_accepted'] == 1
    assert st['name'] == 'tracker: tracking' and st['hardware_id'] == '/tracker'


def test_tracker_new_drops_warn_for_one_period_only():
    prev = _tracker_state('ok', 100, {'invalid_depth': 2})
    now = _tracker_state('ok', 110, {'invalid_depth': 2, 'frames_dropped_behind': 4,
                                     'bad_encoding': 1})
    st = _status(now, prev)
    assert st['level'] == 'WARN'
    assert 'frames_dropped_behind +4' in st['message'] and 'bad_encoding +1' in st['message']
    assert 'invalid_depth' not in st['message']        # it did not rise in this period
    later = _tracker_state('ok', 120, now['warnings'])
    assert _status(later, now)['level'] == 'OK'


def test_tracker_lost_and_worker_exceptions_are_errors():
    st = _status(_tracker_state('lost', 50, message='too few inliers'),
                 _tracker_state('ok', 40))
    assert st['level'] == 'ERROR' and 'too few inliers' in st['message']
    st = _status(_tracker_state('ok', 50, {'tracker_error': 2}), _tracker_state('ok', 40))
    assert st['level'] == 'ERROR' and 'tracker_error +2' in st['message']


def _mapper_stats(iterations=0, keyframes=0, warnings=None, n=0):
    return {'counts': {'iterations': iterations, 'keyframes_added': keyframes},
            'warnings': dict(warnings or {}), 'budget_left': 0,
            'bundles': {'completed': keyframes, 'timed_out': 0, 'pending': 0},
            'mapper': {'n_gaussians': n, 'iterations': iterations}}


def test_mapper_levels_and_values():
    st = d.mapper_status(_mapper_stats(), None, 1.0, '/mapper', memory=50.0)
    assert st['level'] == 'OK' and 'waiting' in st['message']
    prev = _mapper_stats(100, 2, n=5000)
    st = d.mapper_status(_mapper_stats(140, 3, n=6000), prev, 2.0, '/mapper', memory=50.0)
    assert st['level'] == 'OK' and '6000 Gaussians' in st['message']
    assert st['values']['iterations_per_s'] == pytest.approx(20.0)
    assert st['values']['gaussians'] == 6000 and st['values']['keyframes'] == 3
    warn = d.mapper_status(_mapper_stats(150, 3, {'bundle_dropped': 1}, 6000), prev, 1.0,
                           '/mapper')
    assert warn['level'] == 'WARN' and 'bundle_dropped +1' in warn['message']
    err = d.mapper_status(_mapper_stats(150, 3, {'mapper_error': 1}, 6000), prev, 1.0,
                          '/mapper')
    assert err['level'] == 'ERROR' and 'mapper_error +1' in err['message']


def test_memory_is_this_process_resident_size():
    big = np.ones(50_000_000, dtype=np.uint8)      # 50 MB, touched
    assert d.memory_mb() > 50.0
    del big


def test_diagnostic_array_message():
    st = _status(_tracker_state('ok', 10), _tracker_state('ok', 5))
    msg = m.diagnostic_array(m.float_to_stamp(12.5), [st])
    assert m.stamp_to_float(msg.header.stamp) == 12.5
    (s,) = msg.status
    assert m.diagnostic_level_name(s.level) == 'OK' and s.name == 'tracker: tracking'
    values = {kv.key: kv.value for kv in s.values}
    assert values['fps'] == '5' and values['state'] == 'ok'
    assert values['latency_ms'] == '12.5'
    for name in ('OK', 'WARN', 'ERROR', 'STALE'):
        assert m.diagnostic_level_name(m.DIAGNOSTIC_LEVELS[name]) == name


def test_transform_stamped_round_trip_and_clock():
    T = se3_exp(np.array([0.1, -0.2, 0.3, 0.4, -0.5, 0.6]))
    msg = m.transform_stamped(T, 3.25, 'map', 'odom')
    assert msg.header.frame_id == 'map' and msg.child_frame_id == 'odom'
    assert m.stamp_to_float(msg.header.stamp) == 3.25
    np.testing.assert_allclose(m.transform_to_matrix(msg), T, atol=1e-12)
    clock = m.clock_msg(5_000_000_123)
    assert clock.clock.sec == 5 and clock.clock.nanosec == 123


def test_a_publish_racing_shutdown_is_dropped_quietly_but_real_errors_raise():
    from mmdslam_ros.nodes.common import publish_unless_shutting_down

    class Context:
        def __init__(self):
            self.up = True

        def ok(self):
            return self.up

    class Node:
        context = Context()

    class Publisher:
        sent = []

        def publish(self, msg):
            if not Node.context.ok():
                raise RuntimeError("Failed to publish: publisher's context is invalid")
            if msg == 'bad':
                raise TypeError('not a message')
            self.sent.append(msg)

    pub, node = Publisher(), Node()
    assert publish_unless_shutting_down(node, pub, 'a') and pub.sent == ['a']
    with pytest.raises(TypeError):
        publish_unless_shutting_down(node, pub, 'bad')   # the context is fine: a real error
    Node.context.up = False
    assert publish_unless_shutting_down(node, pub, 'b') is False and pub.sent == ['a']

"""Mapper node `~/load_map`: save -> load round trip, training goes on, bad files refused.

The nodes run in a private rclpy context on loopback DDS; the service callbacks are
called directly (the DDS round trip of a Trigger is covered by the integration test).
"""
import numpy as np
import pytest

pytest.importorskip('rclpy')

from mmdslam_ros.ros_env import apply_loopback_env  # noqa: E402

apply_loopback_env()

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence  # noqa: E402
from mmdslam_ros.keyframe import Keyframe  # noqa: E402
from mmdslam_ros.mapping.config import MapperConfig  # noqa: E402
from mmdslam_ros.mapping.ply import EXTRA, read_ply_vertices  # noqa: E402


def _keyframe(seq, i):
    f = seq[i]
    return Keyframe(id=i, stamp=float(f.stamp), color=f.color, depth=f.depth, camera=f.camera,
                    T_wc=f.gt_pose)


def _add(node, kf):
    with node._lock:
        node._new_kfs.append(kf)
        node._lock.notify()
    assert node.wait_idle(120.0), 'the mapper worker did not finish the keyframe'


@pytest.fixture(scope='module')
def nodes(tmp_path_factory):
    import rclpy
    import torch

    from mmdslam_ros.nodes.mapper_node import MapperNode
    from mmdslam_ros.pipeline.in_process import node_parameters
    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp('load_map')
    seq = SyntheticSequence(SyntheticConfig(width=160, height=120, n_frames=12, fps=10.0))
    cfg = MapperConfig(iterations_per_keyframe=10, keyframe_budget_s=0.0)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    made = []

    def make(name, train_when_idle=False, **node_values):
        node = MapperNode(name, context=ctx, parameter_overrides=node_parameters(
            cfg, output_dir=str(tmp / name), train_when_idle=train_when_idle,
            save_on_shutdown=False, render_rate_hz=0.0, **node_values))
        made.append(node)
        return node

    try:
        yield {'make': make, 'seq': seq, 'tmp': tmp, 'cfg': cfg}
    finally:
        for node in made:
            node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def _means(node):
    return node.mapper.model.params['means'].detach().cpu().numpy().copy()


def _call_load(node, path):
    from rclpy.parameter import Parameter
    from std_srvs.srv import Trigger
    assert node.set_parameters([Parameter('map_file', value=str(path))])[0].successful
    return node._on_load_map(Trigger.Request(), Trigger.Response())


def test_saved_map_loads_and_training_goes_on(nodes):
    a = nodes['make']('mapper_a')
    _add(a, _keyframe(nodes['seq'], 0))
    path = a.save_map()
    saved = _means(a)
    assert len(saved) > 100

    b = nodes['make']('mapper_b')
    assert len(b.mapper.model) == 0
    res = _call_load(b, path)
    assert res.success, res.message
    assert f'{len(saved)} Gaussians' in res.message
    np.testing.assert_allclose(_means(b), saved, atol=1e-6)
    v = read_ply_vertices(path)
    assert set(EXTRA) <= set(v.dtype.names)
    np.testing.assert_array_equal(b.mapper.model.types.cpu().numpy(), v['mm_type'])
    assert b.counts['maps_loaded'] == 1
    # Training continues over the loaded map with the next keyframe.
    before = b.counts['iterations']
    _add(b, _keyframe(nodes['seq'], 6))
    assert b.counts['iterations'] > before
    assert 'mapper_error' not in b.warnings.snapshot()
    assert len(b.mapper.model) >= len(saved) * 0.5
    nodes['loaded'] = b
    nodes['ply'] = path


def _foreign_files(tmp, good):
    files = {}
    text = tmp / 'notes.ply'
    text.write_text('hello, not a ply\n')
    files['text'] = (text, 'not a PLY')
    pc = tmp / 'cloud.ply'
    arr = np.zeros(5, dtype=[(n, '<f4') for n in ('x', 'y', 'z')] +
                   [(n, 'u1') for n in ('red', 'green', 'blue')])
    header = ('ply\nformat binary_little_endian 1.0\nelement vertex 5\n'
              'property float x\nproperty float y\nproperty float z\n'
              'property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n')
    pc.write_bytes(header.encode() + arr.tobytes())
    files['point cloud'] = (pc, 'not a map written by ~/save_map')
    v = read_ply_vertices(good)
    keep = [n for n in v.dtype.names if n not in EXTRA]
    plain = tmp / 'plain3dgs.ply'
    head = ['ply', 'format binary_little_endian 1.0', f'element vertex {len(v)}']
    head += [f'property float {n}' for n in keep] + ['end_header']
    body = np.zeros(len(v), dtype=[(n, '<f4') for n in keep])
    for n in keep:
        body[n] = v[n]
    plain.write_bytes(('\n'.join(head) + '\n').encode() + body.tobytes())
    files['plain 3DGS'] = (plain, 'Multi-Meta')
    cut = tmp / 'truncated.ply'
    data = good.read_bytes()
    cut.write_bytes(data[:len(data) // 2])
    files['truncated'] = (cut, 'truncated')
    files['missing'] = (tmp / 'nothing_here.ply', 'no such file')
    return files


def test_bad_or_foreign_ply_is_refused_and_the_map_is_kept(nodes):
    if 'loaded' not in nodes:
        pytest.skip('needs the round-trip test first')
    b, good = nodes['loaded'], nodes['ply']
    before = _means(b)
    for what, (path, reason) in _foreign_files(nodes['tmp'], good).items():
        res = _call_load(b, path)
        assert not res.success, what
        assert reason in res.message and str(path) in res.message, (what, res.message)
        np.testing.assert_array_equal(_means(b), before, err_msg=what)
    assert b.counts['maps_loaded'] == 1


def test_ply_of_another_sh_degree_is_refused(nodes):
    if 'ply' not in nodes:
        pytest.skip('needs the round-trip test first')
    from mmdslam_ros.nodes.mapper_node import check_map_file
    degree = nodes['cfg'].sh_degree
    check_map_file(nodes['ply'], degree)            # the right degree passes
    with pytest.raises(ValueError, match=f'sh_degree {degree + 1}'):
        check_map_file(nodes['ply'], degree + 1)


def test_save_map_does_not_wait_behind_training_that_never_stops(nodes):
    # With train_when_idle the worker re-takes the training lock after every chunk; a
    # save that merely waited for the lock could wait for many chunks (seconds each).
    import time
    node = nodes['make']('mapper_idle', train_when_idle=True)
    started = []
    real = node._train_chunk

    def counted():
        started.append(time.monotonic())
        real()
    node._train_chunk = counted
    with node._lock:
        node._new_kfs.append(_keyframe(nodes['seq'], 0))
        node._lock.notify()
    end = time.monotonic() + 60
    while len(started) < 3 and time.monotonic() < end:
        time.sleep(0.01)
    assert len(started) >= 3, 'the worker did not train on its own'
    locked = []
    real_save = node.mapper.save_ply

    def timed_save(path):
        locked.append(time.monotonic())          # save_ply runs under the training lock
        real_save(path)
    node.mapper.save_ply = timed_save
    for _ in range(3):
        called = time.monotonic()
        path = node.save_map()
        assert path.is_file()
        # Chunks that began after the call and before the save got the lock are chunks
        # the save waited behind: none, or one that began as the save was called.
        behind = [t for t in started if called < t < locked[-1]]
        assert len(behind) <= 1, (len(behind), locked[-1] - called)


def test_torch_threads_can_be_changed_while_the_mapper_trains(nodes):
    # OpenMP thread counts are per thread: what counts is what the worker sees.
    import time

    import torch
    from rclpy.parameter import Parameter
    node = nodes['make']('mapper_threads', train_when_idle=True, torch_threads=3)
    seen = []
    real = node._step

    def step(new, path):
        seen.append(torch.get_num_threads())
        real(new, path)
    node._step = step
    with node._lock:
        node._new_kfs.append(_keyframe(nodes['seq'], 0))
        node._lock.notify()
    end = time.monotonic() + 30
    while not seen and time.monotonic() < end:
        time.sleep(0.01)
    assert seen[0] == 3          # the start-up value reaches the worker
    for n in (2, 1):
        assert node.set_parameters([Parameter('torch_threads', value=n)])[0].successful
        end = time.monotonic() + 30
        while not (seen and seen[-1] == n) and time.monotonic() < end:
            time.sleep(0.01)
        assert seen[-1] == n
    assert not node.set_parameters([Parameter('torch_threads', value=-1)])[0].successful


@pytest.mark.parametrize('name, attr', [('refine_all_keyframes', 'refine_all_keyframes'),
                                        ('settle', 'settled')])
def test_tail_switches_reach_the_mapper_at_start_and_when_set(nodes, name, attr):
    from rclpy.parameter import Parameter
    node = nodes['make'](f'mapper_{name}', **{name: True})
    assert getattr(node.mapper, attr) is True         # the start-up value
    for on in (False, True, False):
        assert node.set_parameters([Parameter(name, value=on)])[0].successful
        assert getattr(node.mapper, attr) is on
        assert node.stats()['mapper'][attr] is on
    assert not node.set_parameters([Parameter(name, value=3)])[0].successful

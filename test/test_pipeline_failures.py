"""Never lose a run (issue 25): every failure keeps what was tracked and mapped, and says why.

One test per reproduction of the issue, on a short synthetic TUM folder (30 frames,
160x120): a frame that fails only when decoded, an exception in the mapper, an output
folder that cannot be used, impossible camera parameters, the plain path's warnings, the
DDS domain of a run; SIGINT on either path and a killed mapper process run `mmdslam run`
in a child process (SIGINT's default handler restored there: a background child of a
non-interactive shell inherits it ignored) and check exactly what was saved and the exit
code.
"""
import dataclasses
import json
import logging
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from mmdslam_ros.cli import main
from mmdslam_ros.datasets.errors import DatasetError
from mmdslam_ros.datasets.sources import open_source
from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, write_tum_folder
from mmdslam_ros.evaluation.trajectory import read_tum_trajectory
from mmdslam_ros.input_warnings import stamp_not_after
from mmdslam_ros.mapping.config import MapperConfig
from mmdslam_ros.pipeline import outputs
from mmdslam_ros.pipeline.plain import run_slam
from mmdslam_ros.tracking.config import TrackerConfig

N = 30
BAD = 20
ROOT = Path(__file__).resolve().parents[1]
FAST_MAPPER = {'keyframe_budget_s': 0.0, 'iterations_per_keyframe': 2}


@pytest.fixture(scope='module')
def clean(tmp_path_factory):
    seq = SyntheticSequence(SyntheticConfig(width=160, height=120, n_frames=N))
    return write_tum_folder(seq, tmp_path_factory.mktemp('seq') / 'tum', progress=False)


@pytest.fixture
def folder(clean, tmp_path):
    return Path(shutil.copytree(clean, tmp_path / 'tum'))


@pytest.fixture(scope='module')
def mapper_params(tmp_path_factory):
    path = tmp_path_factory.mktemp('params') / 'mapper.yaml'
    path.write_text('mapper:\n  ros__parameters:\n'
                    + ''.join(f'    {k}: {v}\n' for k, v in FAST_MAPPER.items()))
    return path


def _listed(folder, name, i):
    lines = [ln for ln in (folder / f'{name}.txt').read_text().splitlines()
             if not ln.startswith('#')]
    return folder / lines[i].split()[1]


def _poses(path):
    return [ln for ln in path.read_text().splitlines() if ln and not ln.startswith('#')]


def _results(out):
    return json.loads((out / 'results.json').read_text())


# --- 1. a frame that fails only when decoded ----------------------------------------------
def _text_file(path):
    path.write_text('not a PNG at all\n')


def _zeroed_middle(path):
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid - 200:mid + 200] = bytes(400)
    path.write_bytes(bytes(data))


@pytest.mark.parametrize('damage', [_text_file, _zeroed_middle])
def test_frame_that_fails_when_decoded_is_skipped_and_listed(folder, tmp_path, damage):
    bad = _listed(folder, 'depth', BAD)
    damage(bad)
    out = tmp_path / 'out'
    with pytest.warns(UserWarning, match='skipping frame 20'):
        res = run_slam(open_source(folder), TrackerConfig(), None, out, use_mapper=False,
                       progress=False)
    assert res['status'] == 'ok' and res['frames_tracked'] == N - 1
    listed = _results(out)['skipped_frames']
    assert len(listed) == 1 and listed[0]['frame'] == BAD
    assert listed[0]['file'] == str(bad) and 'not a readable depth PNG' in listed[0]['reason']
    assert _results(out)['frames_skipped'] == 1 and len(_poses(out / 'trajectory.txt')) == N - 1


def test_strict_stops_at_the_bad_frame_and_keeps_the_trajectory(folder, tmp_path, capsys):
    bad = _listed(folder, 'depth', BAD)
    _text_file(bad)
    out = tmp_path / 'out'
    rc = main(['run', str(folder), '--out', str(out), '--no-ros', '--no-mapper', '--strict',
               '--no-progress'])
    assert rc == outputs.EXIT_FAILED
    res = _results(out)
    assert res['status'] == 'failed' and str(bad) in res['reason']
    assert res['frames_tracked'] == BAD and len(_poses(out / 'trajectory.txt')) == BAD
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith('mmdslam run: failed:') and f'trajectory.txt ({BAD} poses)' in line


def test_strict_on_the_ros_path_stops_while_converting(folder, tmp_path, capsys):
    pytest.importorskip('rosbags')
    bad = _listed(folder, 'depth', BAD)
    _text_file(bad)
    out = tmp_path / 'out'
    rc = main(['run', str(folder), '--out', str(out), '--strict', '--no-progress'])
    assert rc == outputs.EXIT_FAILED
    res = _results(out)
    assert res['status'] == 'failed' and str(bad) in res['reason']
    assert 'before tracking' in res['reason'] and res['ros_domain_id'] is not None
    assert not (out / 'input_bag').exists()     # no half-written bag left behind
    assert 'saved results.json' in capsys.readouterr().err


# --- 2. the mapper fails (in-process: an exception; its own process: kill -9 below) --------
def test_mapper_exception_stops_mapping_only(folder, tmp_path, monkeypatch):
    from mmdslam_ros.mapping.mapper import Mapper
    calls = []
    real = Mapper.add_keyframe

    def failing(self, kf):
        calls.append(kf.id)
        if len(calls) == 2:
            raise RuntimeError('planted mapper failure')
        return real(self, kf)
    monkeypatch.setattr(Mapper, 'add_keyframe', failing)
    out = tmp_path / 'out'
    cfg = dataclasses.replace(MapperConfig(), **FAST_MAPPER)
    with pytest.raises(outputs.RunStopped) as stop:
        run_slam(open_source(folder), TrackerConfig(), cfg, out, progress=False)
    assert stop.value.exit_code == outputs.EXIT_MAPPER and len(calls) == 2
    res = _results(out)
    assert res['status'] == 'failed' and 'planted mapper failure' in res['reason']
    assert 'tracking went on' in res['reason']
    # Tracking went on to the last frame and the final BA ran.
    assert res['frames_tracked'] == N and len(_poses(out / 'trajectory.txt')) == N
    assert res['final_global_ba'] is not None and res['ate_rmse_m'] < 0.02
    assert not (out / 'map.ply').exists()


# --- 4. the output folder -----------------------------------------------------------------
def _is_file(tmp_path):
    (tmp_path / 'f').write_text('x')
    return tmp_path / 'f', 'is a file'


def _under_a_file(tmp_path):
    (tmp_path / 'f').write_text('x')
    return tmp_path / 'f' / 'out', 'cannot create'


def _read_only(tmp_path):
    if os.geteuid() == 0:
        pytest.skip('root writes into a read-only folder')
    ro = tmp_path / 'ro'
    ro.mkdir(mode=0o555)
    return ro, 'cannot write'


@pytest.mark.parametrize('make', [_is_file, _under_a_file, _read_only])
def test_output_folder_is_refused_before_any_work(clean, tmp_path, capsys, make):
    out, words = make(tmp_path)
    t0 = time.perf_counter()
    rc = main(['run', str(clean), '--out', str(out), '--no-ros'])
    assert time.perf_counter() - t0 < 1.0
    assert rc == outputs.EXIT_USAGE
    err = capsys.readouterr().err
    assert str(out) in err and words in err and 'Traceback' not in err


@pytest.mark.parametrize('value', ['-1', 'nan'])
def test_a_negative_refinement_time_is_refused_before_any_work(clean, tmp_path, capsys, value):
    t0 = time.perf_counter()
    rc = main(['run', str(clean), '--out', str(tmp_path / 'out'), '--no-ros',
               '--refine-s', value])
    assert time.perf_counter() - t0 < 1.0 and rc == outputs.EXIT_USAGE
    err = capsys.readouterr().err
    assert '--refine-s must be >= 0 seconds' in err and 'Traceback' not in err


@pytest.mark.parametrize('value', ['-0.1', '1.5', 'nan'])
def test_a_settle_share_outside_0_1_is_refused_before_any_work(clean, tmp_path, capsys, value):
    rc = main(['run', str(clean), '--out', str(tmp_path / 'out'), '--no-ros',
               '--settle-share', value])
    assert rc == outputs.EXIT_USAGE
    err = capsys.readouterr().err
    assert '--settle-share must lie in [0, 1]' in err and 'Traceback' not in err


def test_output_folder_is_created_and_probed(tmp_path):
    out = outputs.prepare_output_dir(tmp_path / 'a' / 'b')
    assert out.is_dir() and list(out.iterdir()) == []


# --- 6. camera parameters -----------------------------------------------------------------
@pytest.mark.parametrize('field, value', [('fx', '0'), ('fx', '-256'), ('fy', '.nan'),
                                          ('cx', '400'), ('cy', '-3'), ('depth_scale', '0')])
def test_camera_file_is_checked_when_read(folder, field, value):
    cam = folder / 'camera.yaml'
    text = cam.read_text() + ('depth_scale: 5000\n' if field == 'depth_scale' else '')
    lines = [f'{field}: {value}' if ln.startswith(f'{field}:') else ln
             for ln in text.splitlines()]
    cam.write_text('\n'.join(lines) + '\n')
    with pytest.raises(DatasetError, match=f'camera field {field} ') as err:
        open_source(folder)
    assert str(cam) in str(err.value)


def test_zero_focal_length_is_refused_at_once(folder, tmp_path, capsys):
    cam = folder / 'camera.yaml'
    cam.write_text(re.sub(r'(?m)^fx: .*$', 'fx: 0', cam.read_text()))
    t0 = time.perf_counter()
    rc = main(['run', str(folder), '--out', str(tmp_path / 'out'), '--no-ros'])
    assert time.perf_counter() - t0 < 1.0 and rc == outputs.EXIT_USAGE
    assert f'{cam}: camera field fx is 0.0' in capsys.readouterr().err


# --- 7. the plain path warns as the nodes do ----------------------------------------------
def _no_depth(folder):
    for i in range(10, 20):
        cv2.imwrite(str(_listed(folder, 'depth', i)), np.zeros((120, 160), np.uint16))
    return 'frames_skipped', 10, 'depth pixels are valid'


def _black(folder):
    for i in range(10, 20):
        cv2.imwrite(str(_listed(folder, 'rgb', i)), np.zeros((120, 160, 3), np.uint8))
    return 'frames_skipped', 10, 'too few features'


def _duplicate_stamp(folder):
    for name in ('rgb', 'depth'):
        path = folder / f'{name}.txt'
        lines = path.read_text().splitlines()
        body = [i for i, ln in enumerate(lines) if not ln.startswith('#')]
        prev, cur = lines[body[10]].split(), lines[body[11]].split()
        lines[body[11]] = f'{prev[0]} {cur[1]}'
        path.write_text('\n'.join(lines) + '\n')
    return 'stamp_backwards', 1, 'is not after the last one'


@pytest.mark.parametrize('make', [_no_depth, _black, _duplicate_stamp])
def test_plain_path_warns_as_the_nodes(folder, tmp_path, caplog, make):
    kind, count, words = make(folder)
    seq = open_source(folder)
    with caplog.at_level(logging.WARNING, logger='mmdslam_ros.run'):
        res = run_slam(seq, TrackerConfig(), None, tmp_path / 'out', use_mapper=False,
                       progress=False)
    logged = [r.getMessage() for r in caplog.records if r.name == 'mmdslam_ros.run']
    assert any(words in m and f'[{kind}: 1 so far]' in m for m in logged), logged
    saved = _results(tmp_path / 'out')
    assert saved['tracker_warnings'][kind] == count
    events = [e for e in saved['warning_events'] if e['kind'] == kind]
    assert len(events) == count and all(words in e['message'] for e in events)
    if kind == 'stamp_backwards':
        # The text the tracker node logs for the same drop (one source, input_warnings).
        stamp = float(seq.stamps[10])
        assert events[0]['message'] == stamp_not_after(stamp, stamp)[1]
        assert res['frames_tracked'] == N - 1


def test_the_nodes_count_with_the_shared_source():
    pytest.importorskip('rclpy')
    from mmdslam_ros import input_warnings
    from mmdslam_ros.nodes import mapper_node, tracker_node
    assert tracker_node.WarningCounters is input_warnings.WarningCounters
    assert mapper_node.WarningCounters is input_warnings.WarningCounters
    assert tracker_node.stamp_not_after is input_warnings.stamp_not_after
    assert tracker_node.track_result_warning is input_warnings.track_result_warning


# --- incremental trajectory -----------------------------------------------------------------
def test_trajectory_log_is_on_disk_line_by_line(tmp_path):
    log = outputs.TrajectoryLog(tmp_path / 'trajectory.txt')
    T = np.eye(4)
    for k in range(3):
        T[0, 3] = 0.1 * k
        log.add(1.0 + k, T)
    stamps, poses = read_tum_trajectory(tmp_path / 'trajectory.txt')   # not closed yet
    np.testing.assert_allclose(stamps, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(poses[:, 0, 3], [0.0, 0.1, 0.2])
    log.extend(np.arange(5.0), np.tile(np.eye(4), (5, 1, 1)))    # adds rows 3 and 4 only
    log.close()
    assert len(_poses(tmp_path / 'trajectory.txt')) == 5


def test_trajectory_log_extend_writes_each_pose_once_after_a_non_finite_one(tmp_path):
    log = outputs.TrajectoryLog(tmp_path / 'trajectory.txt')
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[1, 0, 3] = np.nan                       # refused, but handed over
    log.extend(np.arange(3.0), poses[:3])         # writes rows 0 and 2
    log.extend(np.arange(4.0), poses)             # adds row 3 only
    log.close()
    np.testing.assert_allclose(read_tum_trajectory(tmp_path / 'trajectory.txt')[0], [0, 2, 3])


# --- 5. a DDS domain of its own -------------------------------------------------------------
def test_each_run_gets_a_free_domain_of_its_own(monkeypatch):
    from mmdslam_ros.pipeline import ros
    monkeypatch.delenv('ROS_DOMAIN_ID', raising=False)
    order = [7, 8, 9]
    monkeypatch.setattr(ros.random, 'shuffle', lambda c: c.__setitem__(slice(None), order))
    first = ros.choose_domain()
    assert first.id == 7 and os.environ['ROS_DOMAIN_ID'] == '7' and 'free' in first.how
    # Domain 7 is held by `first` (its lock); 8 has a DDS participant (its port bound).
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(('0.0.0.0', 7410 + 250 * 8))
    try:
        monkeypatch.delenv('ROS_DOMAIN_ID')
        assert ros.choose_domain().id == 9
    finally:
        busy.close()
        first.lock.close()
    monkeypatch.setenv('ROS_DOMAIN_ID', '42')
    assert ros.choose_domain() == ros.Domain(42, 'from ROS_DOMAIN_ID')
    assert ros.choose_domain(5).id == 5 and os.environ['ROS_DOMAIN_ID'] == '5'
    with pytest.raises(ValueError, match='233 is not a DDS domain id'):
        ros.choose_domain(233)


# --- 2, 3. SIGINT and a killed mapper process, in a child `mmdslam run` ----------------------
# SIGUSR1 dumps every thread's stack, so a child that hangs says where (`_stuck`).
CHILD = ('import faulthandler, signal, sys; signal.signal(signal.SIGINT, '
         'signal.default_int_handler); faulthandler.register(signal.SIGUSR1, all_threads=True); '
         'from mmdslam_ros.cli import main; sys.exit(main(sys.argv[1:]))')


def _start(folder, out, *options):
    env = {k: v for k, v in os.environ.items() if k != 'ROS_DOMAIN_ID'}  # a free domain
    return subprocess.Popen([sys.executable, '-c', CHILD, 'run', str(folder), '--out',
                             str(out), '--no-progress', *options], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_poses(proc, out, n, timeout_s=120.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and proc.poll() is None:
        if (out / 'trajectory.txt').is_file() and len(_poses(out / 'trajectory.txt')) >= n:
            return
        time.sleep(0.05)
    _stuck(proc, f'no {n} poses in trajectory.txt after {timeout_s:.0f} s')


def _finish(proc, timeout_s=120.0):
    try:
        text, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        _stuck(proc, f'the run did not end {timeout_s:.0f} s after the signal')
    return text


def _stuck(proc, what):
    if proc.poll() is None:
        proc.send_signal(signal.SIGUSR1)
        time.sleep(2.0)
        proc.kill()
    pytest.fail(f'{what}; its output and stacks:\n{proc.communicate()[0][-8000:]}')


def _last_line(text):
    return [ln for ln in text.splitlines() if ln.startswith('mmdslam run: ')][-1]


def _interrupt(proc, out, sig, code):
    """Send `sig` once 5 poses are on disk; check the exit code; return (output, results)."""
    _wait_poses(proc, out, 5)
    proc.send_signal(sig)
    text = _finish(proc)
    assert proc.returncode == code, text[-3000:]
    res = _results(out)
    assert res['status'] == 'interrupted'
    return text, res


@pytest.mark.parametrize('path', ['plain', 'ros'])
def test_sigint_saves_trajectory_map_and_results(clean, tmp_path, mapper_params, path):
    if path == 'ros':
        pytest.importorskip('rclpy')
    out = tmp_path / 'out'
    options = ['--no-ros'] if path == 'plain' else ['--rate', '0.2']
    proc = _start(clean, out, '--mapper-params', str(mapper_params), *options)
    text, res = _interrupt(proc, out, signal.SIGINT, outputs.EXIT_INTERRUPTED)
    assert res['reason'].startswith('interrupted (SIGINT)')
    n = res['frames_tracked']
    assert 5 <= n < N and len(_poses(out / 'trajectory.txt')) == n
    assert res['map_ply'] == str(out / 'map.ply')
    assert (out / 'map.ply').read_bytes()[:3] == b'ply'
    line = _last_line(text)
    assert line.startswith('mmdslam run: interrupted: interrupted (SIGINT)')
    assert f'trajectory.txt ({n} poses), map.ply, results.json in {out}' in line


def test_sigterm_saves_as_sigint_does(clean, tmp_path):
    out = tmp_path / 'out'
    proc = _start(clean, out, '--no-ros', '--no-mapper')
    text, res = _interrupt(proc, out, signal.SIGTERM, outputs.EXIT_TERMINATED)
    assert res['reason'].startswith('terminated (SIGTERM)')
    assert 5 <= res['frames_tracked'] < N
    assert len(_poses(out / 'trajectory.txt')) == res['frames_tracked']
    assert 'saved trajectory.txt' in _last_line(text) and not (out / 'map.ply').exists()


def _mapper_pid(proc):
    for task in Path(f'/proc/{proc.pid}/task').iterdir():
        for pid in (task / 'children').read_text().split():
            if b'mapper_node' in Path(f'/proc/{pid}/cmdline').read_bytes():
                return int(pid)
    return None


@pytest.mark.parametrize('stage', ['live', 'tail'])
def test_killed_mapper_process_keeps_tracking_and_the_last_map(clean, tmp_path,
                                                               mapper_params, stage):
    pytest.importorskip('rclpy')
    out = tmp_path / 'out'
    if stage == 'live':     # killed while frames are tracked, after a first autosave
        proc = _start(clean, out, '--mapper-params', str(mapper_params), '--rate', '0.2',
                      '--autosave-s', '1')
        _wait_poses(proc, out, 2)
        end = time.monotonic() + 30.0
        while not (out / 'map.ply').is_file() and time.monotonic() < end:
            time.sleep(0.05)
        assert (out / 'map.ply').is_file()
    else:                   # killed in the mapping tail (a long one: 100 its / keyframe)
        slow = tmp_path / 'slow.yaml'
        slow.write_text('mapper:\n  ros__parameters:\n    keyframe_budget_s: 0.0\n'
                        '    iterations_per_keyframe: 100\n')
        proc = _start(clean, out, '--mapper-params', str(slow), '--rate', '0',
                      '--autosave-s', '0')
        _wait_poses(proc, out, N)
    pid = _mapper_pid(proc)
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    text = _finish(proc)
    assert proc.returncode == outputs.EXIT_MAPPER, text[-3000:]
    res = _results(out)
    assert res['status'] == 'failed'
    assert 'the mapper process was killed by SIGKILL' in res['reason']
    assert ('tracking went on to the last frame' if stage == 'live'
            else 'after the last frame was tracked, in the mapping tail') in res['reason']
    assert res['mapper_exit_code'] == -signal.SIGKILL
    # Tracking went on to the last frame and the final BA ran.
    assert res['frames_tracked'] == N and len(_poses(out / 'trajectory.txt')) == N
    assert res['final_global_ba'] is not None and res['ate_rmse_m'] < 0.02
    line = _last_line(text)
    assert 'killed by SIGKILL' in line and f'trajectory.txt ({N} poses)' in line
    if stage == 'live':
        assert (out / 'map.ply').read_bytes()[:3] == b'ply' and 'map_saved_s_ago' in res
        assert 'map.ply (last saved' in line
    else:
        assert not (out / 'map.ply').exists() and 'map.ply' not in line


def test_save_map_is_asked_again_when_unanswered(tmp_path):
    from mmdslam_ros.pipeline import ros

    class Mapper:
        calls = 0

        def save_map(self, timeout_s):
            self.calls += 1
            if self.calls == 1:
                raise RuntimeError(f'/mapper/save_map gave no answer in {timeout_s:.0f} s')
            return tmp_path / 'map.ply'
    mp = Mapper()
    with pytest.warns(UserWarning, match='asking again'):
        assert ros._save_map(mp, 1.0) == tmp_path / 'map.ply'
    assert mp.calls == 2

    class Failing(Mapper):
        def save_map(self, timeout_s):
            self.calls += 1
            raise RuntimeError('/mapper/save_map answered /other/map.ply, not an existing ...')
    with pytest.raises(RuntimeError, match='answered /other/map.ply'):
        ros._save_map(Failing(), 1.0)      # a wrong reply is an error, never retried


def test_save_map_reply_must_name_this_runs_map(tmp_path):
    pytest.importorskip('rclpy')
    from types import SimpleNamespace

    from mmdslam_ros.nodes.mapper_process import MapperProcess

    def process(reply):
        class Client:
            def wait_for_service(self, timeout_sec):
                return True

            def call_async(self, request):
                return SimpleNamespace(done=lambda: True,
                                       result=lambda: SimpleNamespace(success=True,
                                                                      message=str(reply)))
        mp = MapperProcess.__new__(MapperProcess)     # no node: only the service reply
        mp.proc, mp._save, mp.values = None, Client(), {'output_dir': str(tmp_path / 'A')}
        return mp
    (tmp_path / 'A').mkdir()
    (tmp_path / 'B').mkdir()
    for run in 'AB':
        (tmp_path / run / 'map.ply').write_bytes(b'ply\n')
    assert process(tmp_path / 'A' / 'map.ply').save_map() == tmp_path / 'A' / 'map.ply'
    with pytest.raises(RuntimeError, match=r'answered .*/B/map.ply, not an existing .*/A/'):
        process(tmp_path / 'B' / 'map.ply').save_map()     # another run's mapper answered


def test_bag_camera_info_is_checked_when_read(tmp_path):
    pytest.importorskip('rosbags')
    from mmdslam_ros.datasets.bag import write_bag
    seq = SyntheticSequence(SyntheticConfig(width=64, height=48, n_frames=3))
    bad = dataclasses.replace(seq.camera, cx=500.0)

    class OffCentre:        # the same frames with a principal point off the image
        camera = bad

        def __len__(self):
            return len(seq)

        def __getitem__(self, i):
            return dataclasses.replace(seq[i], camera=bad)
    write_bag(OffCentre(), tmp_path / 'bag', progress=False)
    with pytest.raises(DatasetError, match=r'camera field /camera/color/camera_info K\[2\] '
                                           r'\(cx\) is 500.0; the principal point'):
        open_source(tmp_path / 'bag')

"""BA solved in a child process (tracking/ba_process.py): same result, safe fallback."""
import os
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest

from mmdslam_ros import child_pipe
from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
from mmdslam_ros.tracking import ba_process, global_ba
from mmdslam_ros.tracking.config import TrackerConfig
from mmdslam_ros.tracking.tracker import Tracker


@pytest.fixture(scope='module')
def problem():
    """The arguments of one real global BA solve (a tracked synthetic map)."""
    seq = SyntheticSequence(noisy(SyntheticConfig('office_boxes', 320, 240, 30)))
    cfg = TrackerConfig().replace(local_mapping_thread=False, use_loop_closing=False)
    tracker = Tracker(seq.camera, cfg)
    for i in range(len(seq)):
        tracker.track(seq[i])
    tracker.close()
    captured = []

    def capture(use_child, *args, **kwargs):
        captured.append((args, kwargs))
        return ba_process.local_bundle_adjust(*args, **kwargs)
    mp = pytest.MonkeyPatch()
    mp.setattr(ba_process, 'solve', capture)
    try:
        global_ba.global_bundle_adjust(tracker.map, seq.camera, cfg.ba)
    finally:
        mp.undo()
    assert len(captured) == 1
    return captured[0]


def _assert_same(a, b):
    for x, y in zip(a[:5], b[:5]):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-12)
    assert a[5].cost_history == pytest.approx(b[5].cost_history, rel=1e-12)


def test_child_process_solve_equals_the_inline_solve(problem):
    args, kwargs = problem
    inline = ba_process.solve(False, *args, **kwargs)
    child = ba_process.solve(True, *args, **kwargs)
    assert ba_process._child is not None and ba_process._child.proc.poll() is None
    assert ba_process._child.proc.pid != os.getpid()
    _assert_same(child, inline)
    assert inline[5].cost_history[-1] < inline[5].cost_history[0]


def test_an_error_in_the_child_is_raised_in_the_caller(problem):
    args, kwargs = problem
    bad = (args[0][:, :3],) + args[1:]          # poses [K, 3, 4]: not poses
    with pytest.raises(Exception) as inline:
        ba_process.solve(False, *bad, **kwargs)
    with pytest.raises(type(inline.value)):
        ba_process.solve(True, *bad, **kwargs)
    assert ba_process._child is not None and ba_process._child.proc.poll() is None


def test_a_dead_child_falls_back_to_the_calling_thread_with_a_warning(problem, monkeypatch):
    args, kwargs = problem
    ba_process.start()
    monkeypatch.setattr(ba_process, '_failed', None)   # restored for the other tests
    ba_process._child.proc.kill()
    ba_process._child.proc.wait()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        result = ba_process.solve(True, *args, **kwargs)
        again = ba_process.solve(True, *args, **kwargs)
    messages = [str(w.message) for w in caught]
    assert sum('BA child process unusable' in m for m in messages) == 1, messages
    _assert_same(result, ba_process.solve(False, *args, **kwargs))
    _assert_same(again, result)
    assert ba_process._child is None and ba_process._failed


def test_the_child_does_not_rerun_a_script_without_a_main_guard(tmp_path):
    # multiprocessing's 'spawn' would import the script again in the child.
    marker = tmp_path / 'runs.txt'
    script = tmp_path / 'no_guard.py'
    script.write_text(textwrap.dedent(f'''
        import numpy as np
        from mmdslam_ros.tracking import ba_process
        with open({str(marker)!r}, 'a') as f:
            f.write('run\\n')
        try:
            ba_process.solve(True, np.zeros((1, 3, 4)))      # wrong arguments: raises
        except Exception as exc:
            print('raised', type(exc).__name__)
        print('child', ba_process._child is not None)
    '''))
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         timeout=120, cwd=tmp_path,
                         env={**os.environ, 'PYTHONPATH': os.pathsep.join(sys.path)})
    assert out.returncode == 0, out.stderr
    assert 'raised' in out.stdout and 'child True' in out.stdout
    assert marker.read_text().splitlines() == ['run']


def test_threaded_local_mapping_uses_the_child_and_inline_does_not(monkeypatch):
    calls = []
    real = ba_process.solve

    def spy(use_child, *args, **kwargs):
        calls.append(use_child)
        return real(use_child, *args, **kwargs)
    monkeypatch.setattr(ba_process, 'solve', spy)
    seq = SyntheticSequence(noisy(SyntheticConfig('office_boxes', 320, 240, 25)))
    for threaded in (True, False):
        calls.clear()
        tracker = Tracker(seq.camera, TrackerConfig().replace(local_mapping_thread=threaded,
                                                              use_loop_closing=False))
        for i in range(len(seq)):
            tracker.track(seq[i])
        tracker.close()
        assert calls and set(calls) == {threaded}
        assert tracker.stats['ba_runs'] > 0


def test_the_child_loop_ends_quietly_when_the_parent_is_gone(problem):
    import io

    class Gone(io.RawIOBase):
        def writable(self):
            return True

        def write(self, data):
            raise BrokenPipeError(32, 'Broken pipe')
    request = io.BytesIO()
    child_pipe.send(request, problem, ba_process._MAGIC)
    request.seek(0)
    ba_process.serve(request, Gone())       # returns: no traceback from the child
    # and with a parent that reads, the same request is answered
    request.seek(0)
    answer = io.BytesIO()
    ba_process.serve(request, answer)
    answer.seek(0)
    ok, result = child_pipe.receive(answer, ba_process._MAGIC, 'test')
    assert ok and result[0].shape == problem[0][0].shape


@pytest.mark.skipif(not hasattr(os, 'getpriority'), reason='no POSIX scheduling priorities')
def test_the_child_runs_at_the_niceness_it_was_started_with(problem):
    ba_process.shutdown()
    try:
        ba_process.start(7)
        child = ba_process._child
        assert child is not None
        _assert_same(ba_process.solve(True, *problem[0], **problem[1]),
                     ba_process.local_bundle_adjust(*problem[0], **problem[1]))
        mine = os.getpriority(os.PRIO_PROCESS, 0)
        assert os.getpriority(os.PRIO_PROCESS, child.proc.pid) == min(mine + 7, 19)
    finally:
        ba_process.shutdown()


@pytest.mark.skipif(not Path('/proc/self/environ').exists(), reason='no /proc to read')
def test_the_child_runs_one_blas_thread(problem, monkeypatch):
    """BLAS threads of a background solve spin on the cores the tracker needs."""
    monkeypatch.setenv('OPENBLAS_NUM_THREADS', '8')
    ba_process.shutdown()
    try:
        ba_process.start(0)
        child = ba_process._child
        ba_process.solve(True, *problem[0], **problem[1])   # started and answering
        env = dict(item.split('=', 1) for item in
                   Path(f'/proc/{child.proc.pid}/environ').read_text().split('\0') if '=' in item)
        assert all(env[name] == '1' for name in ba_process.BLAS_THREAD_VARIABLES)
    finally:
        ba_process.shutdown()


def test_writes_to_the_childs_stdout_do_not_garble_its_replies(tmp_path):
    """A library printing on fd 1 in the child (C or Python) must not break the framing."""
    script = tmp_path / 'noisy_child.py'
    script.write_text(textwrap.dedent('''
        import os, sys
        from mmdslam_ros.tracking import ba_process
        def noisy(*args, **kwargs):
            os.write(1, b'noise from C\\n')
            print('noise from Python')
            return ('solved', args)
        ba_process.local_bundle_adjust = noisy
        ba_process.child_main([])
    '''))
    proc = subprocess.Popen([sys.executable, str(script)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, 'PYTHONPATH': os.pathsep.join(sys.path)})
    try:
        for i in range(2):
            pipe = child_pipe.Deadline(proc.stdin.fileno(), proc.stdout.fileno(), 60.0, 'test')
            child_pipe.send(pipe, ((i,), {}), ba_process._MAGIC)
            ok, value = child_pipe.receive(pipe, ba_process._MAGIC, 'test')
            assert ok and value == ('solved', (i,))
    finally:
        proc.stdin.close()
        proc.wait(timeout=30)
    assert b'noise from C' in proc.stderr.read()


@pytest.mark.skipif(not hasattr(os, 'getpriority'), reason='POSIX signals')
def test_a_child_that_never_answers_is_given_up_on_within_the_timeout(problem, monkeypatch):
    import signal
    import time
    args, kwargs = problem
    ba_process.shutdown()
    monkeypatch.setattr(ba_process, '_failed', None)
    monkeypatch.setattr(ba_process, 'REPLY_TIMEOUT_S', 1.0)
    try:
        ba_process.start(0)
        child = ba_process._child
        ba_process.solve(True, *args, **kwargs)            # started and answering
        os.kill(child.proc.pid, signal.SIGSTOP)             # a stuck child
        t0 = time.monotonic()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter('always')
            result = ba_process.solve(True, *args, **kwargs)
        assert time.monotonic() - t0 < 30.0
        assert any('did not answer in 1 s' in str(w.message) for w in caught), caught
        _assert_same(result, ba_process.local_bundle_adjust(*args, **kwargs))
        assert child.proc.poll() is not None                # the stuck child was stopped
    finally:
        ba_process.shutdown()

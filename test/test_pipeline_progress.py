"""Progress reports: a bar on a terminal only, otherwise a summary line every few seconds."""
import io
import os
import subprocess
import sys
import time

from mmdslam_ros.progress import Progress, is_terminal


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_not_a_terminal_writes_no_bar_and_few_lines():
    out = io.StringIO()
    bar = Progress(1000, 'tracking', 'frame', stream=out, period_s=60.0)
    assert not bar.uses_bar
    for i in range(1000):
        bar.update(i + 1, kf=i // 10)
    bar.close()
    text = out.getvalue()
    assert '\r' not in text and '\x1b' not in text
    lines = text.splitlines()
    assert len(lines) == 1, lines          # the final summary only, within the period
    assert lines[0].startswith('tracking: 1000/1000 frame') and 'kf 99' in lines[0]
    assert '(done)' in lines[0]


def test_not_a_terminal_writes_a_line_per_period():
    out = io.StringIO()
    bar = Progress(50, 'mapper training', 'it', stream=out, period_s=0.05)
    for i in range(5):
        bar.update(10 * i)
        time.sleep(0.06)
    bar.close()
    assert 4 <= bar.lines <= 6 and len(out.getvalue().splitlines()) == bar.lines


def test_a_terminal_gets_the_tqdm_bar_and_disabled_writes_nothing():
    tty = _Tty()
    assert is_terminal(tty) and not is_terminal(io.StringIO())
    bar = Progress(10, 'replay', 'frame', stream=tty)
    assert bar.uses_bar
    for i in range(10):
        bar.update(i + 1)
    bar.close()
    assert '\r' in tty.getvalue() and bar.lines == 0
    quiet = io.StringIO()
    off = Progress(10, 'replay', stream=quiet, enabled=False)
    off.update(5)
    off.close()
    assert quiet.getvalue() == ''


def _run(args, env, timeout):
    # Bytes, not text=True: universal newlines would turn a bar's '\r' into '\n'.
    done = subprocess.run([sys.executable, '-m', 'mmdslam_ros.cli', *args],
                          capture_output=True, timeout=timeout, env=env)
    return (done.returncode, done.stdout.decode('utf-8', 'replace'),
            done.stderr.decode('utf-8', 'replace'))


def test_mmdslam_synth_and_run_into_a_pipe_do_not_flood_the_log(tmp_path):
    # `mmdslam synth` and `mmdslam run` with their output going to a file (as under
    # ros2 launch or CI).
    src = tmp_path / 'room'
    env = dict(os.environ, OMP_NUM_THREADS='1')
    code, _, err = _run(['synth', str(src), '--frames', '25', '--width', '160', '--height',
                         '120'], env, 120)
    assert code == 0, err[-2000:]
    assert '\r' not in err, 'mmdslam synth drew a bar into a pipe'
    code, out, err = _run(['run', str(src), '--out', str(tmp_path / 'out'), '--no-ros',
                           '--no-final-ba'], env, 280)
    assert code == 0, err[-2000:]
    assert '\r' not in err, 'a progress bar was drawn into a pipe'
    progress = [line for line in err.splitlines() if 'tracking + mapping' in line]
    assert 1 <= len(progress) <= 3, err[-2000:]
    assert 'results in' in out

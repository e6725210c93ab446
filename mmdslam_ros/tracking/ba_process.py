"""Bundle adjustment solved in a child process, so that it never holds the tracker's GIL.

Local BA (about 150 ms of CPU per keyframe at 640x480) is mostly small NumPy operations
that keep the GIL; on a thread it stalls the tracking thread for as long as it runs. With
`BAConfig.ba_child_process` (and local mapping on its own thread) the gathered
problem is pickled to one child process per Python process
(`python -m mmdslam_ros.tracking.ba_process`), solved there by the same
`local_bundle_adjust`, and the result pickled back; the caller's thread waits on the pipe
without the GIL. A plain subprocess rather than multiprocessing: 'spawn' and
'forkserver' re-import the parent's main script (a script without a main guard would run
twice) and forking a process with DDS and BA threads is not safe. The child ignores
SIGINT and exits when its stdin closes (the parent exits or calls `shutdown`). If it
cannot start, dies, garbles a reply or does not answer within `REPLY_TIMEOUT_S`, solves
run on the calling thread, with one warning naming why. Its replies travel on a copy of
its stdout taken at start-up, and file descriptor 1 then points at stderr, so nothing a
library writes to stdout can break the framing.
It runs at a lower scheduling priority (`BAConfig.ba_child_nice`): BA can wait for a
core, the frame being tracked cannot.
"""
from __future__ import annotations

import atexit
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

from mmdslam_ros.tracking.ba_problem import local_bundle_adjust

_MAGIC = b'MBA1'
_HEADER = struct.Struct('<4sQ')
# A local BA takes well under a second; a child silent this long is stuck, not busy.
REPLY_TIMEOUT_S = 120.0
BLAS_THREAD_VARIABLES = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS')


class _Child:
    """One `python -m mmdslam_ros.tracking.ba_process`; one request at a time."""

    def __init__(self, nice: int = 0):
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])   # the folder holding mmdslam_ros
        env['PYTHONPATH'] = os.pathsep.join(p for p in (root, env.get('PYTHONPATH')) if p)
        # One BLAS thread: the child is a background job beside the tracker's threads, and
        # OpenBLAS threads spinning on a busy core made each local BA about twice as slow
        # (7-Scenes BA problems, a loaded 2-core host: 97-116 against 44-64 ms).
        for name in BLAS_THREAD_VARIABLES:
            env[name] = '1'
        self.proc = subprocess.Popen([sys.executable, '-m', 'mmdslam_ros.tracking.ba_process',
                                      str(int(nice))],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        # Requests and replies go through the raw descriptors with a deadline
        # (`_Deadline`); the buffered `proc.stdin` / `proc.stdout` never carry them.
        os.set_blocking(self.proc.stdin.fileno(), False)
        self.lock = threading.Lock()

    def call(self, args: tuple, kwargs: dict):
        with self.lock:
            pipe = _Deadline(self.proc.stdin.fileno(), self.proc.stdout.fileno(),
                             REPLY_TIMEOUT_S)
            _send(pipe, (args, kwargs))
            ok, value = _receive(pipe)
        if not ok:
            raise value
        return value

    def close(self) -> None:
        try:
            self.proc.stdin.close()
            self.proc.wait(timeout=5)
        except (OSError, subprocess.TimeoutExpired):
            self.proc.kill()


_child: _Child | None = None
_failed: str | None = None          # why the child is unusable; solves then run here
_lock = threading.Lock()


def _send(stream, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_HEADER.pack(_MAGIC, len(data)))
    stream.write(data)
    stream.flush()


class _Deadline:
    """The parent's end of the two pipes, read and written with a common deadline.

    Offers `write` / `flush` / `read(n)` for `_send` and `_receive`; raises TimeoutError
    when the child neither takes the request nor answers within `timeout_s` (a stopped
    or stuck child would block a plain pipe write or read for ever).
    """

    def __init__(self, write_fd: int, read_fd: int, timeout_s: float):
        self.write_fd, self.read_fd = write_fd, read_fd
        self.timeout_s, self.end = timeout_s, time.monotonic() + timeout_s

    def _wait(self, read: bool) -> None:
        fds = ([self.read_fd], [], []) if read else ([], [self.write_fd], [])
        wait = self.end - time.monotonic()
        if wait <= 0 or not any(select.select(*fds, wait)):
            raise TimeoutError(f'the BA child process did not answer in {self.timeout_s:g} s')

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            self._wait(read=False)
            try:
                view = view[os.write(self.write_fd, view):]   # the fd is non-blocking
            except BlockingIOError:
                pass

    def flush(self) -> None:
        pass

    def read(self, n: int) -> bytes:
        parts, left = [], n
        while left > 0:
            self._wait(read=True)
            chunk = os.read(self.read_fd, left)
            if not chunk:
                break
            parts.append(chunk)
            left -= len(chunk)
        return b''.join(parts)


def _receive(stream):
    head = stream.read(_HEADER.size)
    if len(head) < _HEADER.size:
        raise EOFError('the BA child process closed its pipe')
    magic, n = _HEADER.unpack(head)
    if magic != _MAGIC:
        raise EOFError(f'garbled message from the BA child process (header {head!r})')
    data = stream.read(n)
    if len(data) < n:
        raise EOFError('the BA child process closed its pipe mid-message')
    return pickle.loads(data)


def _give_up(reason: str) -> None:
    # Caller holds _lock. Warns once; every later solve runs on its calling thread.
    global _child, _failed
    if _failed is None:
        warnings.warn(f'BA child process unusable ({reason}); solving on the calling thread '
                      'from now on', RuntimeWarning, stacklevel=4)
    _failed, _child = reason, None


def start(nice: int = 0) -> None:
    """Start the child now (it imports NumPy while the caller goes on); no-op if running.

    `nice`: added to the child's scheduling niceness (0: the caller's priority).
    """
    global _child
    with _lock:
        if _child is None and _failed is None:
            try:
                _child = _Child(nice)
            except OSError as exc:
                _give_up(f'cannot start it: {exc!r}')


def solve(use_child: bool, *args, **kwargs) -> tuple:
    """Return `local_bundle_adjust(*args, **kwargs)`, computed in the child if `use_child`."""
    if use_child:
        start()
        child = _child
        if child is not None:
            try:
                return child.call(args, kwargs)
            except (EOFError, OSError, pickle.PickleError) as exc:   # TimeoutError is one
                with _lock:
                    _give_up(f'{type(exc).__name__}: {exc}')
                child.close()
    return local_bundle_adjust(*args, **kwargs)


@atexit.register
def shutdown() -> None:
    """Stop the child process (a later solve starts a new one)."""
    global _child
    with _lock:
        child, _child = _child, None
    if child is not None:
        child.close()


def serve(stdin, stdout) -> None:
    """The child's loop: read (args, kwargs), write (ok, result or exception), until EOF."""
    while True:
        try:
            args, kwargs = _receive(stdin)
        except EOFError:
            return
        try:
            reply = (True, local_bundle_adjust(*args, **kwargs))
        except Exception as exc:  # noqa: BLE001 - the parent re-raises it
            reply = (False, exc)
        try:
            _send(stdout, reply)
        except OSError:              # the parent is gone (it exited mid-solve)
            return


def child_main(argv: list[str]) -> None:
    """The child process: `argv` is [niceness increment] (optional)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if argv and int(argv[0]) > 0 and hasattr(os, 'nice'):
        os.nice(int(argv[0]))
    pipe_in = sys.stdin.buffer
    # Replies go out on a copy of fd 1; fd 1 itself (and sys.stdout) become stderr, so
    # stray prints, from Python or from C, cannot corrupt the result pipe.
    pipe_out = os.fdopen(os.dup(1), 'wb')
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    serve(pipe_in, pipe_out)


if __name__ == '__main__':
    child_main(sys.argv[1:])

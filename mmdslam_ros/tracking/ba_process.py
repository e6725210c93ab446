"""Bundle adjustment solved in a child process, so that it never holds the tracker's GIL.

Local BA (about 150 ms of CPU per keyframe at 640x480) is mostly small NumPy operations
that keep the GIL; on a thread it stalls the tracking thread for as long as it runs. With
`BAConfig.ba_child_process` (and local mapping on its own thread) the gathered
problem is pickled to one child process per Python process
(`python -m mmdslam_ros.tracking.ba_process`), solved there by the same
`local_bundle_adjust`, and the result pickled back; the caller's thread waits on the pipe
without the GIL (framing and deadline: `child_pipe`). The child ignores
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
import signal
import subprocess
import sys
import threading
import warnings

from mmdslam_ros import child_pipe
from mmdslam_ros.tracking.ba_problem import local_bundle_adjust

_MAGIC = b'MBA1'
_WHO = 'the BA child process'
# A local BA takes well under a second; a child silent this long is stuck, not busy.
REPLY_TIMEOUT_S = 120.0
BLAS_THREAD_VARIABLES = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS')


class _Child:
    """One `python -m mmdslam_ros.tracking.ba_process`; one request at a time."""

    def __init__(self, nice: int = 0):
        # One BLAS thread: the child is a background job beside the tracker's threads, and
        # OpenBLAS threads spinning on a busy core made each local BA about twice as slow
        # (7-Scenes BA problems, a loaded 2-core host: 97-116 against 44-64 ms).
        self.proc = child_pipe.spawn('mmdslam_ros.tracking.ba_process', [str(int(nice))],
                                     {name: '1' for name in BLAS_THREAD_VARIABLES})
        self.lock = threading.Lock()

    def call(self, args: tuple, kwargs: dict):
        with self.lock:
            pipe = child_pipe.Deadline(self.proc.stdin.fileno(), self.proc.stdout.fileno(),
                                       REPLY_TIMEOUT_S, _WHO)
            child_pipe.send(pipe, (args, kwargs), _MAGIC)
            ok, value = child_pipe.receive(pipe, _MAGIC, _WHO)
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
            args, kwargs = child_pipe.receive(stdin, _MAGIC, 'the BA parent')
        except EOFError:
            return
        try:
            reply = (True, local_bundle_adjust(*args, **kwargs))
        except Exception as exc:  # noqa: BLE001 - the parent re-raises it
            reply = (False, exc)
        try:
            child_pipe.send(stdout, reply, _MAGIC)
        except OSError:              # the parent is gone (it exited mid-solve)
            return


def child_main(argv: list[str]) -> None:
    """The child process: `argv` is [niceness increment] (optional)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if argv and int(argv[0]) > 0 and hasattr(os, 'nice'):
        os.nice(int(argv[0]))
    serve(*child_pipe.child_streams())


if __name__ == '__main__':
    child_main(sys.argv[1:])

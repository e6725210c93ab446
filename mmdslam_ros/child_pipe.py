"""Pickled messages between this process and a Python child over its stdin / stdout.

Used by the BA child (`tracking.ba_process`) and the tracker child
(`tracking.tracker_process`). A plain subprocess rather than multiprocessing: 'spawn'
and 'forkserver' re-import the parent's main script (a script without a main guard would
run twice) and forking a process with DDS and worker threads is not safe.

Each message is a header (4-byte magic, 8-byte length) and a pickle. The parent reads and
writes the raw descriptors with a deadline (`Deadline`), so a stopped or stuck child
raises TimeoutError instead of blocking for ever; the child sends on a copy of its
stdout taken at start-up (`child_streams`), with file descriptor 1 then pointed at
stderr, so nothing a library prints can break the framing.
"""
from __future__ import annotations

import os
import pickle
import select
import struct
import subprocess
import sys
import time
from pathlib import Path

_HEADER = struct.Struct('<4sQ')
PIPE_BYTES = 1 << 20


def spawn(module: str, args: list[str], env_overrides: dict | None = None
          ) -> subprocess.Popen:
    """Start `python -m module *args` with pipes on stdin / stdout (stdin non-blocking)."""
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[1])   # the folder holding mmdslam_ros
    env['PYTHONPATH'] = os.pathsep.join(p for p in (root, env.get('PYTHONPATH')) if p)
    env.update(env_overrides or {})
    proc = subprocess.Popen([sys.executable, '-m', module, *args],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
    # Messages go through the raw descriptors (`Deadline`); the buffered `proc.stdin` /
    # `proc.stdout` never carry them.
    os.set_blocking(proc.stdin.fileno(), False)
    for pipe in (proc.stdin, proc.stdout):
        _widen(pipe.fileno())
    return proc


def _widen(fd: int) -> None:
    # A frame is megabytes: a 1 MiB pipe (Linux's default limit for it) takes it in a few
    # writes instead of dozens of 64 KiB ones, each a wake-up of the other side.
    try:
        import fcntl
        fcntl.fcntl(fd, getattr(fcntl, 'F_SETPIPE_SZ', 1031), PIPE_BYTES)
    except (ImportError, OSError):
        pass                     # not Linux, or over the limit: the default size works


def send(stream, obj, magic: bytes) -> None:
    """Write `obj` as one framed pickle on `stream` (a file or a `Deadline`)."""
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_HEADER.pack(magic, len(data)))
    stream.write(data)
    stream.flush()


def receive(stream, magic: bytes, who: str):
    """Read one framed pickle from `stream`.

    Raises:
        EOFError: the pipe closed, or the header is not `magic` (a garbled stream);
            the message names `who`.
    """
    head = stream.read(_HEADER.size)
    if len(head) < _HEADER.size:
        raise EOFError(f'{who} closed its pipe')
    tag, n = _HEADER.unpack(head)
    if tag != magic:
        raise EOFError(f'garbled message from {who} (header {head!r})')
    data = stream.read(n)
    if len(data) < n:
        raise EOFError(f'{who} closed its pipe mid-message')
    return pickle.loads(data)


class Deadline:
    """The parent's end of the two pipes, read and written with a common deadline.

    Offers `write` / `flush` / `read(n)` for `send` and `receive`; raises TimeoutError
    naming `who` when the child neither takes a message nor answers within `timeout_s`.
    `write_fd` must be non-blocking (`spawn` makes it so); either fd may be None.
    """

    def __init__(self, write_fd: int | None, read_fd: int | None, timeout_s: float,
                 who: str):
        self.write_fd, self.read_fd = write_fd, read_fd
        self.timeout_s, self.end = timeout_s, time.monotonic() + timeout_s
        self.who = who

    def _wait(self, read: bool) -> None:
        fds = ([self.read_fd], [], []) if read else ([], [self.write_fd], [])
        wait = self.end - time.monotonic()
        if wait <= 0 or not any(select.select(*fds, wait)):
            raise TimeoutError(f'{self.who} did not answer in {self.timeout_s:g} s')

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            self._wait(read=False)
            try:
                view = view[os.write(self.write_fd, view):]
            except BlockingIOError:
                pass

    def flush(self) -> None:
        pass

    def read(self, n: int) -> bytes:
        parts, left = [], n
        while left > 0:
            self._wait(read=True)
            chunk = os.read(self.read_fd, min(left, 1 << 22))
            if not chunk:
                break
            parts.append(chunk)
            left -= len(chunk)
        return b''.join(parts)


def child_streams():
    """In the child: return (requests in, replies out) and point fd 1 at stderr.

    Replies go out on a copy of fd 1; fd 1 itself (and sys.stdout) become stderr, so
    stray prints, from Python or from C, cannot corrupt the reply pipe.
    """
    pipe_in = sys.stdin.buffer
    pipe_out = os.fdopen(os.dup(1), 'wb')
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    return pipe_in, pipe_out

"""The Tracker core in a child process, behind the calls a caller makes on a `Tracker`.

In the tracker node the core shares one GIL with the executor, the message conversions,
the publishers and (under `mmdslam run`) the bag replay; every Python step of theirs
stalls the frame being tracked. `TrackerProcess` runs `Tracker` in
`python -m mmdslam_ros.tracking.tracker_process` and offers the methods the node calls:
frames go there pickled, results come back with the keyframes the frame made, and the
caller's thread waits on the pipe without the GIL. `submit` returns at once, so the
caller can publish the previous frame's outputs while this one is tracked.

In the child, frames, `optimize_global` and `close` run in order on one thread, and each
reply brings back what the caller reads after a frame: the keyframes it made, the
back end's pose corrections, the keyframe poses when either changed, and, for a frame
submitted with `with_map`, the trajectory, line map and map points. While a frame is in
the child, the queries answer from that last reply where it has the value (asking the
child then means waiting for a GIL its tracker holds); otherwise the child's reading
thread answers them at once, under the map's lock as in process. A frame sent as
`next_frame` is kept there and not sent again.

If the child dies, garbles a reply or does not answer in time, the call raises
`TrackerProcessError` naming why, and so does every later frame; `trajectory()` and
`keyframe_poses()` then return what was last known (the trajectory fetched last plus
the poses of the frames tracked since), so a run keeps what it tracked. The child
ignores SIGINT (the parent decides when to stop) and exits when its stdin closes.
"""
from __future__ import annotations

import itertools
import queue
import signal
import subprocess
import sys
import threading
import weakref
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout

import numpy as np

from mmdslam_ros import child_pipe

_MAGIC = b'MTR1'
_WHO = 'the tracker process'
# Seconds a call may take before the child counts as stuck (and is killed): a frame takes
# tens of milliseconds, the start (imports, C++ kernels) seconds; global BA of a long
# run can take minutes.
START_TIMEOUT_S = 300.0
CALL_TIMEOUT_S = 120.0
OPTIMIZE_TIMEOUT_S = 3600.0
_ORDERED = ('init', 'track', 'optimize_global', 'close')
_QUERIES = ('trajectory', 'keyframe_poses', 'map_points', 'line_map', 'pop_pose_corrections')
_REPLY_KEYS = _QUERIES + ('recent',)   # what a reply may carry for the queries


class TrackerProcessError(RuntimeError):
    """The tracker's child process died, garbled a reply or stopped answering."""


class TrackerProcess:
    """A `Tracker` in a child process: the same calls, the same results."""

    def __init__(self, camera=None, config=None, warn_skips: bool = True):
        """Start the child; with `camera` and `config`, create its tracker (`start`).

        The child imports the tracker as it starts: a caller that starts it early (the
        node, before its first frame) pays that second of start-up before frames come.

        Raises:
            TrackerProcessError: the child could not start or create the tracker.
            ValueError: the tracker rejected `config` (as `Tracker` does).
        """
        self._ids = itertools.count()
        self._pending: dict[int, Future] = {}
        self._lock = threading.Lock()          # _pending, _failed, _records, snapshots
        self._write_lock = threading.Lock()
        self._failed: str | None = None
        self._records: list = []               # keyframes made, until pop_keyframes
        self._sent_next = None                 # the frame last sent as next_frame
        self._known = (np.zeros(0), np.zeros((0, 4, 4)))   # trajectory fetched last
        self._since: list = []                 # (stamp, T_wc) of results after _known
        self._kf_poses: dict = {}
        self._corrections = None               # brought by replies, until popped
        self._reply: dict = {}                 # queries answered by the last reply
        self._in_flight = 0                    # ordered calls sent and not answered
        try:
            self.proc = child_pipe.spawn('mmdslam_ros.tracking.tracker_process', [])
        except OSError as exc:
            raise TrackerProcessError(f'cannot start {_WHO}: {exc}') from exc
        self._reader = threading.Thread(target=self._read_replies, name='tracker-process-reader',
                                        daemon=True)
        self._reader.start()
        self._finalizer = weakref.finalize(self, _stop_child, self.proc)
        self.input_camera = self.camera = None
        self.stats: dict = {}
        if camera is not None:
            self.start(camera, config, warn_skips)

    def start(self, camera, config, warn_skips: bool = True) -> None:
        """Create the child's tracker for `camera` images with `config` (once).

        Raises:
            TrackerProcessError: the child is unusable (it is then stopped).
            ValueError: the tracker rejected `config` (as `Tracker` does).
        """
        try:
            self.input_camera, self.camera, self.stats = self._call(
                'init', (camera, config, warn_skips), START_TIMEOUT_S)
        except BaseException:
            self.shutdown()
            raise

    # --- the Tracker's calls -----------------------------------------------------------------
    def submit(self, frame, next_frame=None, with_map: bool = False) -> '_Pending':
        """Send `frame` to be tracked (and `next_frame` to be prepared); return at once.

        `result()` of the returned handle is what `Tracker.track(frame, next_frame)`
        returns. `with_map`: the reply brings the trajectory, line map and map points
        after this frame, which the queries then return while the next frame is tracked.
        """
        same = frame is self._sent_next
        self._sent_next = next_frame
        future = self._send('track', (None if same else frame, next_frame, with_map))
        return _Pending(self, future)

    def track(self, frame, next_frame=None):
        """Track one frame (`Tracker.track`)."""
        return self.submit(frame, next_frame).result()

    def optimize_global(self) -> dict:
        """Run global BA now (`Tracker.optimize_global`); blocks."""
        return self._take(self._wait(self._send('optimize_global', ()), OPTIMIZE_TIMEOUT_S))

    def close(self) -> None:
        """Stop the back end's threads (`Tracker.close`); the child stays for queries."""
        if self._failed is None:
            try:
                self._take(self._call('close', (), CALL_TIMEOUT_S))
            except TrackerProcessError:
                pass                              # nothing left to stop

    def pop_keyframes(self) -> list:
        """Return the keyframe records made since the last call."""
        with self._lock:
            out, self._records = self._records, []
        return out

    def pop_pose_corrections(self):
        """`Tracker.pop_pose_corrections` (None once the child is gone)."""
        with self._lock:
            local, self._corrections = self._corrections, None
            asked = self._failed is None and not self._in_flight
        if asked:
            try:
                return self._call('pop_pose_corrections', (), CALL_TIMEOUT_S) or local
            except TrackerProcessError:
                pass
        return local

    def keyframe_poses(self) -> dict:
        """`Tracker.keyframe_poses`; the last known ones once the child is gone."""
        poses = self._query('keyframe_poses', None)
        with self._lock:
            if poses is not None:
                self._kf_poses = poses
            return dict(self._kf_poses)

    def trajectory(self, last: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """`Tracker.trajectory`; once the child is gone, the last known trajectory."""
        if last is not None:
            # While a frame is in the child, the last reply's poses (the recent ones sent
            # with pose corrections, or the whole trajectory); else ask; once it is gone,
            # the last known trajectory.
            with self._lock:
                got = ((self._reply.get('recent') or self._reply.get('trajectory'))
                       if self._in_flight else None)
            got = got or self._query('trajectory', None, (last,)) or self.trajectory()
            return got[0][-last:], got[1][-last:]
        got = self._query('trajectory', None)
        with self._lock:
            if got is not None:
                self._known, self._since = got, []
                return got
            (stamps, poses), since = self._known, list(self._since)
        if since:
            keep = stamps < since[0][0]
            stamps = np.concatenate([stamps[keep], [s for s, _ in since]])
            poses = np.concatenate([poses[keep], np.array([T for _, T in since])])
        return stamps, poses

    def map_points(self) -> np.ndarray:
        """`Tracker.map_points` (none once the child is gone)."""
        return self._query('map_points', np.zeros((0, 3)))

    def line_map(self) -> np.ndarray:
        """`Tracker.line_map` (none once the child is gone)."""
        return self._query('line_map', np.zeros((0, 2, 3)))

    def shutdown(self) -> None:
        """Stop the child process (after `close`, or instead of it)."""
        self._fail('shut down')
        self._finalizer()

    @property
    def failed(self) -> str | None:
        """Why the child is unusable, or None while it works."""
        return self._failed

    # --- plumbing ------------------------------------------------------------------------------
    def _query(self, op: str, otherwise, args: tuple = ()):
        """The last reply's value while a frame is in the child, else the child's answer;
        `otherwise` once the child is gone."""
        with self._lock:
            if self._in_flight and op in self._reply and not args:
                return self._reply[op]
        if self._failed is not None:
            return otherwise
        try:
            return self._call(op, args, CALL_TIMEOUT_S)
        except TrackerProcessError:
            return otherwise

    def _call(self, op: str, args: tuple, timeout_s: float):
        return self._wait(self._send(op, args), timeout_s)

    def _send(self, op: str, args: tuple) -> Future:
        future: Future = Future()
        with self._lock:
            if self._failed is not None:
                future.set_exception(TrackerProcessError(f'{_WHO} is unusable: {self._failed}'))
                return future
            rid = next(self._ids)
            self._pending[rid] = future
            if op in _ORDERED:
                self._in_flight += 1
                future.add_done_callback(self._answered)
        try:
            with self._write_lock:
                pipe = child_pipe.Deadline(self.proc.stdin.fileno(), None, CALL_TIMEOUT_S, _WHO)
                child_pipe.send(pipe, (rid, op, args), _MAGIC)
        except (OSError, TimeoutError, ValueError) as exc:
            self._fail(f'{type(exc).__name__}: {exc}')
        return future

    def _answered(self, future: Future) -> None:
        with self._lock:
            self._in_flight -= 1

    def _wait(self, future: Future, timeout_s: float):
        try:
            return future.result(timeout_s)
        except FutureTimeout:
            self._fail(f'no answer in {timeout_s:g} s')
            raise TrackerProcessError(f'{_WHO} did not answer in {timeout_s:g} s; '
                                      'it was stopped') from None

    def _take(self, reply):
        """Keep what an ordered call brought back; return its value."""
        value, keyframes, stats, camera, extra = reply
        with self._lock:
            self._records.extend(keyframes)
            self.stats, self.camera = stats, camera
            if extra.get('corrections'):
                self._corrections = extra['corrections']   # every keyframe: the latest wins
            self._reply = {k: v for k, v in extra.items() if k in _REPLY_KEYS}
            if 'keyframe_poses' in extra:
                self._kf_poses = extra['keyframe_poses']
            if 'trajectory' in extra:
                self._known, self._since = extra['trajectory'], []
        return value

    def _read_replies(self) -> None:
        try:
            while True:
                rid, ok, value = child_pipe.receive(self.proc.stdout, _MAGIC, _WHO)
                with self._lock:
                    future = self._pending.pop(rid, None)
                if future is not None:
                    if ok:
                        future.set_result(value)
                    else:
                        future.set_exception(value)
        except (EOFError, OSError, ValueError) as exc:
            code = self.proc.poll()
            if code is None:
                try:
                    code = self.proc.wait(timeout=2.0)
                except subprocess.TimeoutExpired:
                    code = None
            self._fail(f'{exc}' + (f' (exit code {code})' if code is not None else ''))
        except Exception as exc:  # noqa: BLE001 - an unpicklable reply ends the child's use
            self._fail(f'unreadable reply: {exc!r}')

    def _fail(self, reason: str) -> None:
        with self._lock:
            if self._failed is None:
                self._failed = reason
            pending, self._pending = self._pending, {}
        for future in pending.values():
            if not future.done():
                future.set_exception(TrackerProcessError(f'{_WHO} failed: {reason}'))
        if reason != 'shut down' and self.proc.poll() is None:
            self.proc.kill()


class _Pending:
    """A frame on its way through the child: `result()` waits for its TrackResult."""

    def __init__(self, owner: TrackerProcess, future: Future):
        self._owner, self._future = owner, future

    def result(self):
        owner = self._owner
        result = owner._take(owner._wait(self._future, CALL_TIMEOUT_S))
        with owner._lock:
            owner._since.append((result.stamp, result.T_wc))
        return result


def _stop_child(proc: subprocess.Popen) -> None:
    try:
        proc.stdin.close()
        proc.wait(timeout=10)
    except (OSError, ValueError, subprocess.TimeoutExpired):
        proc.kill()
        proc.wait()


# --- the child ------------------------------------------------------------------------------
def serve(pipe_in, pipe_out) -> None:
    """The child's loop: ordered calls on a worker thread, queries here, until EOF."""
    from mmdslam_ros.tracking import native
    from mmdslam_ros.tracking.tracker import Tracker

    native.is_available()          # load (or build) the C++ kernels before the first frame
    write_lock = threading.Lock()
    state = {'tracker': None, 'next': None}
    work: queue.Queue = queue.Queue()

    def reply(rid, ok, value) -> None:
        with write_lock:
            try:
                child_pipe.send(pipe_out, (rid, ok, value), _MAGIC)
            except (OSError, ValueError):
                pass              # the parent is gone; EOF on stdin ends the loop

    def ordered(op, args):
        tracker = state['tracker']
        if op == 'init' and tracker is not None:
            raise ValueError('the tracker process has a tracker already')
        if op == 'init':
            camera, config, warn_skips = args
            tracker = state['tracker'] = Tracker(camera, config)
            tracker.warn_skips = warn_skips
            return tracker.input_camera, tracker.camera, dict(tracker.stats)
        if tracker is None:
            raise ValueError('the tracker process has no tracker yet')
        with_map = False
        if op == 'track':
            frame, next_frame, with_map = args
            if frame is None:
                frame = state['next']
            state['next'] = next_frame
            value = tracker.track(frame, next_frame)
        elif op == 'optimize_global':
            value = tracker.optimize_global()
        else:
            value = tracker.close()
        keyframes = tracker.pop_keyframes()
        extra = {'corrections': tracker.pop_pose_corrections()}
        if keyframes or extra['corrections']:
            extra['keyframe_poses'] = tracker.keyframe_poses()
        if with_map:
            extra.update(trajectory=tracker.trajectory(), line_map=tracker.line_map(),
                         map_points=tracker.map_points())
        elif extra['corrections']:
            # What moving map -> odom needs (the frames last published), not all N poses.
            extra['recent'] = tracker.trajectory(last=2)
        return value, keyframes, dict(tracker.stats), tracker.camera, extra

    def worker() -> None:
        while (item := work.get()) is not None:
            rid, op, args = item
            try:
                reply(rid, True, ordered(op, args))
            except Exception as exc:  # noqa: BLE001 - the parent re-raises it
                reply(rid, False, exc)

    thread = threading.Thread(target=worker, name='tracker-process-worker', daemon=True)
    thread.start()
    try:
        while True:
            try:
                rid, op, args = child_pipe.receive(pipe_in, _MAGIC, 'the tracker parent')
            except EOFError:
                return
            if op in _ORDERED:
                work.put((rid, op, args))
                continue
            tracker = state['tracker']
            try:
                if op not in _QUERIES or tracker is None:
                    raise ValueError(f'cannot answer {op!r} now')
                reply(rid, True, getattr(tracker, op)(*args))
            except Exception as exc:  # noqa: BLE001
                reply(rid, False, exc)
    finally:
        work.put(None)
        thread.join(timeout=60.0)
        if state['tracker'] is not None:
            state['tracker'].close()


def child_main(argv: list[str]) -> None:
    """The child process (no arguments)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    serve(*child_pipe.child_streams())


if __name__ == '__main__':
    child_main(sys.argv[1:])

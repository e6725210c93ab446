"""Warnings about input frames, worded once for every path (DESIGN §1, §4; issue 25).

The tracker node and the plain pipeline (`mmdslam run --no-ros`) meet the same problems:
a frame whose stamp is not after the last one (dropped before tracking), a frame the
tracker skips (no valid depth, wrong size) and a frame it cannot track (featureless,
black). Both take the kind and the text from here and count them in `WarningCounters`,
so a user reads the same line and `results.json` the same counters on either path. No
ROS here: a node passes its rclpy logger, the plain path a `logging` logger.
"""
from __future__ import annotations

import collections
import threading
import time

MAX_EVENTS = 1000       # events kept for results.json; the counters go on beyond it


def stamp_not_after(stamp: float, last: float) -> tuple[str, str]:
    """Return (kind, text) for a frame dropped because its stamp is not after `last`."""
    return ('stamp_backwards',
            f'frame stamp {stamp:.6f} is not after the last one {last:.6f}; dropped')


def track_result_warning(result) -> tuple[str, str] | None:
    """Return (kind, text) for a TrackResult the user should hear of, else None."""
    if result.state == 'skipped':
        return 'frames_skipped', f'tracker skipped a frame: {result.message}'
    if result.state == 'lost':
        return 'tracking_lost', f'tracking lost: {result.message}'
    return None


class WarningCounters:
    """Count problems by kind and log each kind at most once per period.

    The first `MAX_EVENTS` problems are kept in `events` (kind, stamp, text) too, so a
    run's results can list which frames were skipped or dropped.
    """

    def __init__(self, logger, period_s: float):
        self.counts: dict[str, int] = collections.Counter()
        self.events: list[dict] = []
        self._logger = logger
        self.period_s = period_s
        self._last: dict[str, float] = {}
        self._lock = threading.Lock()

    def warn(self, kind: str, text: str, stamp: float | None = None) -> None:
        """Count one `kind` problem; log `text` with the count unless logged recently."""
        with self._lock:
            self.counts[kind] += 1
            n = self.counts[kind]
            if len(self.events) < MAX_EVENTS:
                self.events.append({'kind': kind, 'stamp': stamp, 'message': text})
            now = time.monotonic()
            if now - self._last.get(kind, -1e9) < self.period_s:
                return
            self._last[kind] = now
        self._logger.warning(f'{text} [{kind}: {n} so far]')

    def snapshot(self) -> dict:
        """Return a copy of the counters."""
        with self._lock:
            return dict(self.counts)

    def events_snapshot(self) -> list[dict]:
        """Return a copy of the kept events."""
        with self._lock:
            return list(self.events)

"""Colour / depth pairing by stamp, the package's stand-in for message_filters (DESIGN §4).

No `message_filters` wheel reaches these machines, so the tracker node pairs its inputs
here. Two policies, as users know them from rtabmap_ros: exact (stamps equal to the
nanosecond) and approximate (stamps within `approx_sync_max_interval`). camera_info is not
paired: a camera publishes the same intrinsics with every image, so the node keeps the
latest one.

The approximate policy pairs a colour and a depth message when each is the other's
nearest neighbour in time and they lie within the slop. That decision depends only on
what is queued, so it is the same whatever order the two topics arrive in. Queues are
bounded (oldest out first); messages pushed out unpaired are counted, never silently lost.
Pairs are handed out in stamp order within one call; a pair completed late (its partner
delayed) can be older than one handed out before, which the caller checks.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass
class SyncCounters:
    """How many messages the synchroniser has matched or given up on."""

    matched: int = 0             # pairs handed out
    dropped_color: int = 0       # colour messages discarded without a depth partner
    dropped_depth: int = 0       # depth messages discarded without a colour partner
    duplicate: int = 0           # a second message with a stamp already queued


@dataclass
class _Queue:
    items: dict = field(default_factory=dict)   # stamp_ns -> message

    def oldest(self) -> int:
        return min(self.items)


class StampSynchronizer:
    """Pair colour and depth messages by their stamps.

    Args:
        approximate: pair within `max_interval_s` (True) or on equal stamps only (False).
        max_interval_s: largest |t_color - t_depth| accepted by the approximate policy.
        queue_size: messages kept per topic while waiting for a partner.
    """

    def __init__(self, approximate: bool = True, max_interval_s: float = 0.02,
                 queue_size: int = 10):
        if queue_size < 1:
            raise ValueError(f'queue_size must be >= 1, got {queue_size}')
        if max_interval_s < 0:
            raise ValueError(f'max_interval_s must be >= 0, got {max_interval_s}')
        self.approximate = approximate
        self.max_interval_ns = int(round(max_interval_s * 1e9)) if approximate else 0
        self.queue_size = queue_size
        self.counters = SyncCounters()
        self._color = _Queue()
        self._depth = _Queue()

    def add_color(self, stamp_ns: int, msg: Any) -> list[tuple[int, Any, Any]]:
        """Queue a colour message; return the pairs (stamp_ns, color, depth) now complete."""
        return self._add(self._color, 'color', int(stamp_ns), msg)

    def add_depth(self, stamp_ns: int, msg: Any) -> list[tuple[int, Any, Any]]:
        """Queue a depth message; return the pairs (stamp_ns, color, depth) now complete."""
        return self._add(self._depth, 'depth', int(stamp_ns), msg)

    def pending(self) -> tuple[int, int]:
        """Return how many colour and depth messages wait for a partner."""
        return len(self._color.items), len(self._depth.items)

    def clear(self) -> None:
        """Forget every queued message (counted as dropped)."""
        self.counters.dropped_color += len(self._color.items)
        self.counters.dropped_depth += len(self._depth.items)
        self._color.items.clear()
        self._depth.items.clear()

    def _add(self, queue: _Queue, kind: str, stamp_ns: int, msg: Any):
        if stamp_ns in queue.items:
            self.counters.duplicate += 1
        queue.items[stamp_ns] = msg
        pairs = self._match()
        self._bound(self._color, 'color')
        self._bound(self._depth, 'depth')
        return pairs

    def _bound(self, queue: _Queue, kind: str) -> None:
        while len(queue.items) > self.queue_size:
            del queue.items[queue.oldest()]
            setattr(self.counters, f'dropped_{kind}',
                    getattr(self.counters, f'dropped_{kind}') + 1)

    def _match(self) -> list[tuple[int, Any, Any]]:
        pairs = []
        while True:
            found = self._find_pair()
            if found is None:
                break
            tc, td = found
            color = self._color.items.pop(tc)
            depth = self._depth.items.pop(td)
            self.counters.matched += 1
            pairs.append((tc, color, depth))
        pairs.sort(key=lambda p: p[0])
        return pairs

    def _find_pair(self) -> tuple[int, int] | None:
        if not self._color.items or not self._depth.items:
            return None
        depth_stamps = sorted(self._depth.items)
        color_stamps = sorted(self._color.items)
        for tc in color_stamps:
            td = min(depth_stamps, key=lambda t: (abs(t - tc), t))
            if abs(td - tc) > self.max_interval_ns:
                continue
            # Mutual nearest neighbours: the pairing cannot depend on arrival order.
            back = min(color_stamps, key=lambda t: (abs(t - td), t))
            if back == tc:
                return tc, td
        return None

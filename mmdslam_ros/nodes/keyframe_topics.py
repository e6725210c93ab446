"""The keyframe bundle: a `Keyframe` as standard messages, and its reassembly (DESIGN §4).

A keyframe travels as six messages, every one stamped with the keyframe's stamp, by
which its parts are put together (integer nanoseconds):

- `keyframe/color` sensor_msgs/Image rgb8, `keyframe/depth` sensor_msgs/Image 32FC1
  (metres, 0 = invalid) and `keyframe/camera_info` sensor_msgs/CameraInfo; these three
  are in the keyframe's camera frame, so their header.frame_id is `keyframe_<id>`: the
  keyframe's id, readable with `ros2 topic echo` (the three must agree).
- `keyframe/pose` geometry_msgs/PoseStamped, T_wc in frame `map`.
- `keyframe/points` sensor_msgs/PointCloud2 in `map` with fields x, y, z (float32),
  rgb (float32, packed as PCL) and id (uint32, the map point id).
- `keyframe/lines` sensor_msgs/PointCloud2 in `map` with fields x, y, z, id: two
  consecutive points per segment (start, end), id the map line id.

`keyframe/path` (nav_msgs/Path of all keyframe poses after bundle adjustment, in the
Path's frame) is not part of a bundle. It is keyed by keyframe id, as the plain pipeline
hands `Tracker.pop_pose_corrections()` to `Mapper.update_poses`: each PoseStamped names
its keyframe in its header.frame_id (`keyframe_<id>`, as the camera-frame parts above)
and carries the keyframe's stamp. The mapper moves keyframe <id> when that stamp is the
one its bundle had; a pose of a keyframe it does not hold (or of a keyframe of the same id
from before a tracker `~/reset`) is skipped. Tools that draw a Path (RViz) use the Path's
own frame and are unaffected.

All bundle topics and `keyframe/path` are reliable and transient-local with a deep
history (`bundle_qos_depth`), so a mapper started late still receives every keyframe.

`BundleAssembler` collects parts by stamp and never half-uses a bundle. A part lost for
good shows when a later keyframe's message on that topic arrives first (each topic is
reliable and in order): its bundle is dropped and counted then. A bundle still missing a
part after the timeout, with nothing later on that topic, is dropped too; the timeout is
long because a busy mapper takes its messages late, and late is not lost. The conversions
themselves (`keyframe_to_messages`, `messages_to_keyframe`) live with every other message
conversion in `nodes.messages`.
"""
from __future__ import annotations

from dataclasses import dataclass

from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.nodes.messages import PARTS, messages_to_keyframe, stamp_to_ns


@dataclass
class AssemblerCounters:
    """Bundles completed, and those dropped for a missing or broken part."""

    completed: int = 0
    timed_out: int = 0      # a part still missing after the timeout
    malformed: int = 0      # all parts present but they do not make a keyframe
    duplicate_part: int = 0  # a part received twice for one stamp (the later one kept)
    late_part: int = 0       # a part for a bundle already completed or dropped


class BundleAssembler:
    """Collect keyframe bundle parts by stamp; hand out whole keyframes only.

    Args:
        timeout_s: seconds a bundle may wait for its last part before it is dropped.
        warn: called with a message for every dropped bundle (e.g. a node logger's warn).
    """

    def __init__(self, timeout_s: float = 30.0, warn=None):
        self.timeout_s = float(timeout_s)
        self.counters = AssemblerCounters()
        self._warn = warn or (lambda msg: None)
        self._pending: dict[int, dict] = {}    # stamp_ns -> {part: msg, '_t0', '_n0'}
        self._finished: dict[int, None] = {}   # recent keys, to count late duplicates
        self._arrivals = 0                     # parts added so far (their order)
        self._last: dict[str, tuple[int, int]] = {}   # part -> (arrival, stamp_ns) latest

    def add(self, part: str, msg, now: float) -> Keyframe | None:
        """Add one part received at time `now` (s); return the Keyframe if now complete."""
        if part not in PARTS:
            raise ValueError(f'unknown keyframe bundle part {part!r}; parts: {PARTS}')
        key = stamp_to_ns(msg.header.stamp)
        self._arrivals += 1
        self._last[part] = (self._arrivals, key)
        if key in self._finished:
            self.counters.late_part += 1
            return None
        entry = self._pending.setdefault(key, {'_t0': now, '_n0': self._arrivals})
        if part in entry:
            self.counters.duplicate_part += 1
        entry[part] = msg
        if not all(p in entry for p in PARTS):
            return None
        del self._pending[key]
        self._remember(key)
        try:
            kf = messages_to_keyframe({p: entry[p] for p in PARTS})
        except ValueError as exc:
            self.counters.malformed += 1
            self._warn(f'dropping keyframe bundle at stamp {key * 1e-9:.6f}: {exc}')
            return None
        self.counters.completed += 1
        return kf

    def expire(self, now: float) -> list[int]:
        """Drop bundles with a part lost for good, or older than the timeout; return their
        stamps (ns)."""
        dropped = []
        for key, entry in list(self._pending.items()):
            missing = [p for p in PARTS if p not in entry]
            # A later keyframe's part on the same topic came after this bundle began: this
            # one's part will not come any more.
            lost = [p for p in missing if p in self._last
                    and self._last[p][0] > entry['_n0'] and self._last[p][1] > key]
            if not lost and now - entry['_t0'] <= self.timeout_s:
                continue
            del self._pending[key]
            self._remember(key)
            self.counters.timed_out += 1
            why = (f'a later keyframe\'s {", ".join(lost)} came first' if lost
                   else f'missing after {self.timeout_s:.1f} s')
            self._warn(f'dropping keyframe bundle at stamp {key * 1e-9:.6f}: part(s) '
                       f'{missing} {why}')
            dropped.append(key)
        return dropped

    def pending(self) -> int:
        """Return how many bundles are waiting for parts."""
        return len(self._pending)

    def _remember(self, key: int) -> None:
        self._finished[key] = None
        while len(self._finished) > 1000:
            del self._finished[next(iter(self._finished))]

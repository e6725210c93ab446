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

`BundleAssembler` collects parts by stamp; a bundle missing a part after the timeout is
dropped and counted, never half-used. The conversions themselves (`keyframe_to_messages`,
`messages_to_keyframe`) live with every other message conversion in `nodes.messages`.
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

    def __init__(self, timeout_s: float = 5.0, warn=None):
        self.timeout_s = float(timeout_s)
        self.counters = AssemblerCounters()
        self._warn = warn or (lambda msg: None)
        self._pending: dict[int, dict] = {}    # stamp_ns -> {part: msg, '_t0': arrival}
        self._finished: dict[int, None] = {}   # recent keys, to count late duplicates

    def add(self, part: str, msg, now: float) -> Keyframe | None:
        """Add one part received at time `now` (s); return the Keyframe if now complete."""
        if part not in PARTS:
            raise ValueError(f'unknown keyframe bundle part {part!r}; parts: {PARTS}')
        key = stamp_to_ns(msg.header.stamp)
        if key in self._finished:
            self.counters.late_part += 1
            return None
        entry = self._pending.setdefault(key, {'_t0': now})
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
        """Drop bundles older than the timeout; return their stamps (ns)."""
        dropped = []
        for key, entry in list(self._pending.items()):
            if now - entry['_t0'] > self.timeout_s:
                missing = [p for p in PARTS if p not in entry]
                del self._pending[key]
                self._remember(key)
                self.counters.timed_out += 1
                self._warn(f'dropping keyframe bundle at stamp {key * 1e-9:.6f}: part(s) '
                           f'{missing} missing after {self.timeout_s:.1f} s')
                dropped.append(key)
        return dropped

    def pending(self) -> int:
        """Return how many bundles are waiting for parts."""
        return len(self._pending)

    def _remember(self, key: int) -> None:
        self._finished[key] = None
        while len(self._finished) > 1000:
            del self._finished[next(iter(self._finished))]

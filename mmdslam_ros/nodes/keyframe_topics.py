"""The keyframe bundle: a `Keyframe` as standard messages, and its reassembly (DESIGN §4).

A keyframe travels as six messages, every one stamped with the keyframe's stamp, which
is the bundle's key (integer nanoseconds):

- `keyframe/color` sensor_msgs/Image rgb8, `keyframe/depth` sensor_msgs/Image 32FC1
  (metres, 0 = invalid) and `keyframe/camera_info` sensor_msgs/CameraInfo; these three
  are in the keyframe's camera frame, so their header.frame_id is `keyframe_<id>`: the
  one place the keyframe id travels, readable with `ros2 topic echo`.
- `keyframe/pose` geometry_msgs/PoseStamped, T_wc in frame `map`.
- `keyframe/points` sensor_msgs/PointCloud2 in `map` with fields x, y, z (float32),
  rgb (float32, packed as PCL) and id (uint32, the map point id).
- `keyframe/lines` sensor_msgs/PointCloud2 in `map` with fields x, y, z, id: two
  consecutive points per segment (start, end), id the map line id.

`keyframe/path` (nav_msgs/Path of all keyframe poses after bundle adjustment, each pose
stamped with its keyframe's stamp) is not part of a bundle; the mapper matches its
stamps to the keyframes it holds.

All bundle topics and `keyframe/path` are reliable and transient-local with a deep
history (`bundle_qos_depth`), so a mapper started late still receives every keyframe.

`BundleAssembler` collects parts by stamp; a bundle missing a part after the timeout is
dropped and counted, never half-used.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sensor_msgs.msg import CameraInfo, Image

from mmdslam_ros.camera import Camera
from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.nodes.messages import (
    cloud_points,
    pack_rgb,
    parse_point_cloud,
    point_cloud,
    pose_stamped,
    unpack_rgb,
)
from mmdslam_ros.ros_conversions import (
    camera_info_to_camera,
    camera_to_camera_info,
    image_to_msg,
    msg_to_image,
    pose_to_matrix,
    stamp_to_ns,
)

PARTS = ('color', 'depth', 'camera_info', 'pose', 'points', 'lines')
FRAME_PREFIX = 'keyframe_'


def _image_array(msg: Image, encoding: str) -> np.ndarray:
    if msg.encoding != encoding:
        raise ValueError(f'keyframe image has encoding {msg.encoding!r}, expected {encoding!r}')
    return msg_to_image(msg)


def camera_from_info(msg: CameraInfo) -> Camera:
    """Return the pinhole intrinsics of a CameraInfo (ValueError when it is invalid)."""
    if len(msg.k) != 9:
        raise ValueError(f'camera_info K has {len(msg.k)} values, expected 9')
    return camera_info_to_camera(msg)


def color_image_msg(color: np.ndarray, seconds: float, frame_id: str) -> Image:
    """Return an rgb8 Image of colour [H, W, 3] uint8."""
    return image_to_msg(np.asarray(color, dtype=np.uint8), 'rgb8', seconds, frame_id)


def keyframe_frame_id(kf_id: int) -> str:
    """Return the header.frame_id that carries a keyframe's id."""
    return f'{FRAME_PREFIX}{int(kf_id)}'


def keyframe_id_from_frame(frame_id: str) -> int:
    """Return the keyframe id in a `keyframe_<id>` frame id."""
    if not frame_id.startswith(FRAME_PREFIX) or not frame_id[len(FRAME_PREFIX):].isdigit():
        raise ValueError(f'keyframe frame_id {frame_id!r} is not "{FRAME_PREFIX}<id>"')
    return int(frame_id[len(FRAME_PREFIX):])


def keyframe_to_messages(kf: Keyframe, map_frame: str = 'map') -> dict:
    """Return part name -> message of one keyframe (the keys of `PARTS`)."""
    cam_frame = keyframe_frame_id(kf.id)
    t = float(kf.stamp)
    pts = np.asarray(kf.points_w, dtype=np.float32).reshape(-1, 3)
    cols = np.asarray(kf.point_colors, dtype=np.uint8).reshape(-1, 3)
    if len(cols) != len(pts):
        cols = np.full((len(pts), 3), 128, np.uint8)
    points = point_cloud({'x': pts[:, 0], 'y': pts[:, 1], 'z': pts[:, 2],
                          'rgb': pack_rgb(cols),
                          'id': np.asarray(kf.point_ids, dtype=np.int64).astype(np.uint32)},
                         t, map_frame)
    segs = np.asarray(kf.lines_w, dtype=np.float32).reshape(-1, 2, 3)
    line_ids = np.repeat(np.asarray(kf.line_ids, dtype=np.int64), 2).astype(np.uint32)
    ends = segs.reshape(-1, 3)
    lines = point_cloud({'x': ends[:, 0], 'y': ends[:, 1], 'z': ends[:, 2], 'id': line_ids},
                        t, map_frame)
    return {
        'color': color_image_msg(kf.color, t, cam_frame),
        'depth': image_to_msg(np.asarray(kf.depth, dtype=np.float32), '32FC1', t, cam_frame),
        'camera_info': camera_to_camera_info(kf.camera, t, cam_frame),
        'pose': pose_stamped(kf.T_wc, t, map_frame),
        'points': points,
        'lines': lines,
    }


def messages_to_keyframe(parts: dict) -> Keyframe:
    """Return the Keyframe of a complete bundle (part name -> message).

    Raises:
        ValueError: naming the part that is missing, inconsistent or malformed.
    """
    missing = [p for p in PARTS if p not in parts]
    if missing:
        raise ValueError(f'keyframe bundle lacks part(s) {missing}')
    stamps = {p: stamp_to_ns(parts[p].header.stamp) for p in PARTS}
    if len(set(stamps.values())) != 1:
        raise ValueError(f'keyframe bundle parts have different stamps: {stamps}')
    kf_id = keyframe_id_from_frame(parts['color'].header.frame_id)
    color = _image_array(parts['color'], 'rgb8')
    depth = _image_array(parts['depth'], '32FC1')
    camera = camera_from_info(parts['camera_info'])
    if color.shape[:2] != depth.shape or color.shape[:2] != (camera.height, camera.width):
        raise ValueError(f'keyframe {kf_id}: colour {color.shape[:2]}, depth {depth.shape} '
                         f'and camera_info {camera.height}x{camera.width} disagree')
    pts = parse_point_cloud(parts['points'])
    lines = parse_point_cloud(parts['lines'])
    points_w = cloud_points(pts)
    n_ends = len(lines.get('x', []))
    if n_ends % 2:
        raise ValueError(f'keyframe {kf_id}: keyframe/lines has an odd number of endpoints')
    lines_w = cloud_points(lines).reshape(-1, 2, 3)
    return Keyframe(
        id=kf_id, stamp=stamps['pose'] * 1e-9, color=color, depth=depth, camera=camera,
        T_wc=pose_to_matrix(parts['pose'].pose),
        point_ids=pts['id'].astype(np.int64) if 'id' in pts else np.arange(len(points_w)),
        points_w=points_w,
        point_colors=(unpack_rgb(pts['rgb']) if 'rgb' in pts
                      else np.full((len(points_w), 3), 128, np.uint8)),
        line_ids=(lines['id'][::2].astype(np.int64) if 'id' in lines
                  else np.arange(len(lines_w))),
        lines_w=lines_w,
    )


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

"""Every conversion between ROS messages and the package's types (DESIGN §4).

The one place where arrays, cameras, poses and keyframes become standard messages and
back (a small cv_bridge plus the rest):

- stamps: float seconds / integer nanoseconds <-> builtin_interfaces/Time;
- images: rgb8, bgr8, mono8 colour (returned as RGB uint8, mono8 as [H, W]), 16UC1
  millimetres and 32FC1 metres depth (returned as float32 metres, invalid = 0), honouring
  `step` and `is_bigendian`; the pixel work is `datasets.images.decode_image` /
  `encode_image`, shared with the bag reader;
- CameraInfo <-> Camera; Pose / PoseStamped / Path / Odometry <-> 4x4 poses;
- PointCloud2 (any float32 / uint32 fields, `rgb` packed as PCL does) and one LINE_LIST
  MarkerArray of the 3D line map;
- TransformStamped (TF), rosgraph_msgs/Clock, diagnostic_msgs/DiagnosticArray;
- a `Keyframe` <-> its six bundle messages (`keyframe_to_messages`,
  `messages_to_keyframe`), and keyframe poses by id <-> `keyframe/path`
  (`keyframe_path_msg`, `keyframe_path_poses`); the topic layout is described in
  `keyframe_topics`.

Standard types only, so every topic is introspectable with any ROS tool. Only message
packages are imported here, never rclpy itself.
"""
from __future__ import annotations

import threading

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion, TransformStamped
from nav_msgs.msg import Odometry, Path
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from mmdslam_ros.camera import Camera
from mmdslam_ros.datasets.images import decode_image, encode_image
from mmdslam_ros.geometry import quat_to_rotation, rotation_to_quat, so3_log
from mmdslam_ros.keyframe import Keyframe


# --- stamps, images, camera info, poses ------------------------------------------------
def float_to_stamp(seconds: float) -> Time:
    """Convert float seconds to builtin_interfaces/Time (rounded to the nanosecond)."""
    ns = int(round(float(seconds) * 1e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def stamp_to_float(stamp: Time) -> float:
    """Convert builtin_interfaces/Time to float seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


def stamp_to_ns(stamp: Time) -> int:
    """Convert builtin_interfaces/Time to integer nanoseconds (exact)."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def image_to_msg(image: np.ndarray, encoding: str, stamp: float | Time = 0.0,
                 frame_id: str = '') -> Image:
    """Build a sensor_msgs/Image from an RGBDFrame-unit array.

    Args:
        image: [H, W, 3] uint8 RGB (rgb8, bgr8), [H, W] uint8 (mono8), [H, W] float
            metres (16UC1 written as rounded millimetres, 32FC1 as is).
        encoding: rgb8, bgr8, mono8, 16UC1 or 32FC1.
        stamp: float seconds or a Time.
        frame_id: header frame.

    Raises:
        ValueError: unknown encoding or an array of the wrong shape for it.
    """
    step, data = encode_image(image, encoding)
    msg = Image()
    msg.header = Header(stamp=stamp if isinstance(stamp, Time) else float_to_stamp(stamp),
                        frame_id=frame_id)
    msg.height, msg.width = int(image.shape[0]), int(image.shape[1])
    msg.encoding, msg.is_bigendian, msg.step = encoding, 0, step
    msg.data = data
    return msg


def msg_to_image(msg: Image) -> np.ndarray:
    """Decode a sensor_msgs/Image: colour to RGB uint8, depth to float32 metres.

    Raises:
        ValueError: unknown encoding, or data / step that do not fit width x height.
    """
    return decode_image(msg.height, msg.width, msg.encoding, msg.step, bool(msg.is_bigendian),
                        msg.data)


def camera_info_to_camera(msg: CameraInfo) -> Camera:
    """Read the pinhole intrinsics of a CameraInfo (K and the image size).

    Raises:
        ValueError: an empty or invalid CameraInfo (K not 9 values, zero focal length
            or size).
    """
    if len(msg.k) != 9:
        raise ValueError(f'camera_info K has {len(msg.k)} values, expected 9')
    K = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or msg.width == 0 or msg.height == 0:
        raise ValueError(f'camera_info is empty or invalid: K={K.reshape(-1).tolist()}, '
                         f'size {msg.width}x{msg.height}')
    return Camera(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                  int(msg.width), int(msg.height))


def camera_to_camera_info(camera: Camera, stamp: float | Time = 0.0,
                          frame_id: str = '') -> CameraInfo:
    """Build a CameraInfo of an undistorted pinhole camera (plumb_bob, zero distortion)."""
    msg = CameraInfo()
    msg.header = Header(stamp=stamp if isinstance(stamp, Time) else float_to_stamp(stamp),
                        frame_id=frame_id)
    msg.width, msg.height = int(camera.width), int(camera.height)
    msg.distortion_model = 'plumb_bob'
    msg.d = [0.0] * 5
    K = camera.K
    msg.k = K.reshape(-1).tolist()
    msg.r = np.eye(3).reshape(-1).tolist()
    P = np.zeros((3, 4))
    P[:, :3] = K
    msg.p = P.reshape(-1).tolist()
    return msg


def pose_to_matrix(pose: Pose) -> np.ndarray:
    """Convert a geometry_msgs/Pose to a 4x4 transform [4, 4] (quaternion normalised).

    Raises:
        ValueError: a zero or non-finite quaternion.
    """
    q = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z,
                  pose.orientation.w], dtype=np.float64)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-9:
        raise ValueError(f'pose has an invalid quaternion {q.tolist()}')
    T = np.eye(4)
    T[:3, :3] = quat_to_rotation(q / norm)
    T[:3, 3] = [pose.position.x, pose.position.y, pose.position.z]
    return T


def matrix_to_pose(T: np.ndarray) -> Pose:
    """Convert a 4x4 rigid transform to a geometry_msgs/Pose."""
    x, y, z, w = (float(v) for v in rotation_to_quat(T[:3, :3]))
    return Pose(position=Point(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                orientation=Quaternion(x=x, y=y, z=z, w=w))


def transform_stamped(T: np.ndarray, seconds: float | Time, parent: str,
                      child: str) -> TransformStamped:
    """Return the TransformStamped of `child`'s pose T [4, 4] in `parent` (a TF edge)."""
    msg = TransformStamped()
    msg.header = Header(stamp=seconds if isinstance(seconds, Time) else float_to_stamp(seconds),
                        frame_id=parent)
    msg.child_frame_id = child
    pose = matrix_to_pose(T)
    msg.transform.translation.x = pose.position.x
    msg.transform.translation.y = pose.position.y
    msg.transform.translation.z = pose.position.z
    msg.transform.rotation = pose.orientation
    return msg


def transform_to_matrix(msg: TransformStamped) -> np.ndarray:
    """Return the 4x4 transform [4, 4] of a TransformStamped."""
    t, q = msg.transform.translation, msg.transform.rotation
    return pose_to_matrix(Pose(position=Point(x=t.x, y=t.y, z=t.z), orientation=q))


def clock_msg(ns: int) -> Clock:
    """Return a rosgraph_msgs/Clock of integer nanoseconds."""
    return Clock(clock=Time(sec=int(ns) // 1_000_000_000, nanosec=int(ns) % 1_000_000_000))


DIAGNOSTIC_LEVELS = {'OK': DiagnosticStatus.OK, 'WARN': DiagnosticStatus.WARN,
                     'ERROR': DiagnosticStatus.ERROR, 'STALE': DiagnosticStatus.STALE}


def diagnostic_array(stamp: Time, statuses: list[dict]) -> DiagnosticArray:
    """Return a DiagnosticArray of statuses.

    Args:
        stamp: header stamp (the node's clock: sim time when use_sim_time).
        statuses: dicts with name, hardware_id, level ('OK', 'WARN', 'ERROR', 'STALE'),
            message and values (name -> value; written with str(), floats with 4
            significant digits).
    """
    out = DiagnosticArray(header=Header(stamp=stamp))
    for st in statuses:
        values = [KeyValue(key=str(k), value=(f'{v:.4g}' if isinstance(v, float) else str(v)))
                  for k, v in st.get('values', {}).items()]
        out.status.append(DiagnosticStatus(level=DIAGNOSTIC_LEVELS[st['level']],
                                           name=st['name'], message=st['message'],
                                           hardware_id=st.get('hardware_id', ''),
                                           values=values))
    return out


def diagnostic_level_name(level: bytes | int) -> str:
    """Return 'OK', 'WARN', 'ERROR' or 'STALE' of a DiagnosticStatus level."""
    value = level[0] if isinstance(level, (bytes, bytearray)) else int(level)
    for name, code in DIAGNOSTIC_LEVELS.items():
        if code[0] == value:
            return name
    raise ValueError(f'unknown diagnostic level {level!r}')


# --- paths, odometry, point clouds, line markers --------------------------------------
# PointField datatype -> numpy dtype (little endian; big-endian clouds are byte-swapped).
_DTYPES = {
    PointField.INT8: np.int8, PointField.UINT8: np.uint8,
    PointField.INT16: np.int16, PointField.UINT16: np.uint16,
    PointField.INT32: np.int32, PointField.UINT32: np.uint32,
    PointField.FLOAT32: np.float32, PointField.FLOAT64: np.float64,
}
_FIELD_TYPES = {np.dtype(np.float32): PointField.FLOAT32, np.dtype(np.uint32): PointField.UINT32}

# Segment colours for axis-aligned directions: x red, y green, z (vertical) blue.
_AXIS_COLORS = np.array([[0.9, 0.2, 0.2], [0.2, 0.8, 0.2], [0.2, 0.4, 1.0]])
_PALETTE = np.array([[0.2, 0.4, 1.0], [0.9, 0.2, 0.2], [0.2, 0.8, 0.2], [1.0, 0.7, 0.1],
                     [0.8, 0.3, 0.9], [0.1, 0.8, 0.8], [0.6, 0.6, 0.6], [1.0, 0.4, 0.6]])


def header(seconds: float, frame_id: str) -> Header:
    """Return a std_msgs/Header."""
    return Header(stamp=float_to_stamp(seconds), frame_id=frame_id)


def pose_stamped(T_wc: np.ndarray, seconds: float, frame_id: str = 'map') -> PoseStamped:
    """Return a PoseStamped of a camera-to-world pose [4, 4]."""
    return PoseStamped(header=header(seconds, frame_id), pose=matrix_to_pose(T_wc))


def path_msg(stamps, poses, frame_id: str = 'map') -> Path:
    """Return a nav_msgs/Path of poses [K, 4, 4], each stamped with its own time [K]."""
    stamps = list(stamps)
    msg = Path(header=header(stamps[-1] if stamps else 0.0, frame_id))
    msg.poses = [pose_stamped(T, t, frame_id) for t, T in zip(stamps, poses)]
    return msg


class PathBuilder:
    """Build successive nav_msgs/Path messages of a growing trajectory, reusing poses.

    A tracker's ~/path is republished every few frames with every tracked frame in it;
    built from scratch that costs O(frames) message objects each time (about 35 us a
    pose), O(frames^2) over a run. Only rows whose stamp or pose changed since the last
    call (the new frames, the frames a BA or loop closure moved) get new PoseStamped
    objects here; the others are the previous call's.
    """

    def __init__(self):
        self._stamps = np.zeros(0)
        self._poses = np.zeros((0, 4, 4))
        self._msgs: list = []
        self._frame_id = None
        self._lock = threading.Lock()     # the tracker's worker and ~/optimize both publish

    def build(self, stamps, poses, frame_id: str = 'map') -> Path:
        """Return the Path of poses [K, 4, 4] stamped [K] (as `path_msg`)."""
        stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        with self._lock:
            msgs = self._update(stamps, poses, frame_id)
        msg = Path(header=header(stamps[-1] if len(stamps) else 0.0, frame_id))
        msg.poses = msgs
        return msg

    def _update(self, stamps: np.ndarray, poses: np.ndarray, frame_id: str) -> list:
        if frame_id != self._frame_id:
            self._stamps, self._poses, self._msgs = np.zeros(0), np.zeros((0, 4, 4)), []
            self._frame_id = frame_id
        k = min(len(self._msgs), len(stamps))
        same = np.zeros(len(stamps), dtype=bool)
        same[:k] = ((self._stamps[:k] == stamps[:k])
                    & (self._poses[:k] == poses[:k]).all(axis=(1, 2)))
        msgs = self._msgs[:k] + [None] * (len(stamps) - k)
        for i in np.flatnonzero(~same):
            msgs[i] = pose_stamped(poses[i], stamps[i], frame_id)
        self._stamps, self._poses, self._msgs = stamps.copy(), poses.copy(), msgs
        return list(msgs)


def path_to_arrays(msg: Path) -> tuple[np.ndarray, np.ndarray]:
    """Return the stamps [K] (integer ns) and poses [K, 4, 4] of a Path."""
    stamps = np.array([stamp_to_ns(p.header.stamp) for p in msg.poses], dtype=np.int64)
    poses = np.array([pose_to_matrix(p.pose) for p in msg.poses]).reshape(-1, 4, 4)
    return stamps, poses


def odometry_msg(T_wc: np.ndarray, seconds: float, frame_id: str = 'map',
                 child_frame_id: str = 'camera', prev: tuple | None = None) -> Odometry:
    """Return a nav_msgs/Odometry; twist from the previous (stamp, T_wc) when given.

    The twist is expressed in the child (camera) frame, as REP 105 asks.
    """
    msg = Odometry(header=header(seconds, frame_id), child_frame_id=child_frame_id)
    msg.pose.pose = matrix_to_pose(T_wc)
    if prev is not None and seconds > prev[0]:
        dt = seconds - prev[0]
        delta = np.linalg.inv(prev[1]) @ T_wc
        v = delta[:3, 3] / dt
        rvec = so3_log(delta[:3, :3]) / dt
        msg.twist.twist.linear.x, msg.twist.twist.linear.y, msg.twist.twist.linear.z = (
            float(x) for x in v)
        msg.twist.twist.angular.x, msg.twist.twist.angular.y, msg.twist.twist.angular.z = (
            float(x) for x in rvec)
    return msg


def pack_rgb(colors: np.ndarray) -> np.ndarray:
    """Pack colours [N, 3] uint8 into the float32 `rgb` field PCL and RViz read [N]."""
    c = np.asarray(colors, dtype=np.uint32).reshape(-1, 3)
    packed = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
    return packed.astype(np.uint32).view(np.float32)


def unpack_rgb(rgb: np.ndarray) -> np.ndarray:
    """Unpack a float32 `rgb` field [N] into colours [N, 3] uint8."""
    packed = np.ascontiguousarray(rgb, dtype=np.float32).view(np.uint32)
    return np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255],
                    axis=1).astype(np.uint8)


def point_cloud(fields: dict, seconds: float, frame_id: str = 'map') -> PointCloud2:
    """Return an unordered PointCloud2 of named per-point columns.

    Args:
        fields: name -> [N] array, float32 or uint32 (others are cast to float32).
        seconds: header stamp.
        frame_id: header frame.
    """
    if not fields:
        raise ValueError('a point cloud needs at least one field')
    columns = {}
    for name, values in fields.items():
        arr = np.asarray(values).reshape(-1)
        if arr.dtype not in _FIELD_TYPES:
            arr = arr.astype(np.float32)
        columns[name] = arr
    sizes = {name: len(a) for name, a in columns.items()}
    if len(set(sizes.values())) != 1:
        raise ValueError(f'point cloud fields have different lengths: {sizes}')
    n = next(iter(sizes.values()))
    dtype = np.dtype([(name, a.dtype.newbyteorder('<')) for name, a in columns.items()])
    data = np.empty(n, dtype=dtype)
    for name, a in columns.items():
        data[name] = a
    msg = PointCloud2(header=header(seconds, frame_id), height=1, width=n,
                      is_bigendian=False, point_step=dtype.itemsize,
                      row_step=dtype.itemsize * n, is_dense=True)
    msg.fields = [PointField(name=name, offset=dtype.fields[name][1],
                             datatype=_FIELD_TYPES[a.dtype], count=1)
                  for name, a in columns.items()]
    msg.data = data.tobytes()
    return msg


def xyz_cloud(points: np.ndarray, seconds: float, frame_id: str = 'map') -> PointCloud2:
    """Return a PointCloud2 with x, y, z float32 fields of points [N, 3]."""
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    return point_cloud({'x': p[:, 0], 'y': p[:, 1], 'z': p[:, 2]}, seconds, frame_id)


def parse_point_cloud(msg: PointCloud2) -> dict:
    """Return the columns of a PointCloud2 as name -> [N] arrays.

    Raises:
        ValueError: when the layout (fields, point_step, row_step, data size) is
            inconsistent or a field type is unknown.
    """
    n = int(msg.width) * int(msg.height)
    step = int(msg.point_step)
    data = bytes(msg.data)
    if n == 0:
        return {f.name: np.zeros(0, dtype=_DTYPES.get(f.datatype, np.float32))
                for f in msg.fields}
    if step <= 0 or int(msg.row_step) < step * int(msg.width):
        raise ValueError(f'PointCloud2 has point_step {step} and row_step {msg.row_step} '
                         f'for width {msg.width}')
    if len(data) < int(msg.row_step) * int(msg.height):
        raise ValueError(f'PointCloud2 data has {len(data)} bytes, header says '
                         f'{msg.row_step} x {msg.height}')
    order = '>' if msg.is_bigendian else '<'
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _DTYPES:
            raise ValueError(f'PointCloud2 field {f.name!r} has unknown datatype {f.datatype}')
        dt = np.dtype(_DTYPES[f.datatype]).newbyteorder(order)
        if f.offset + dt.itemsize * max(f.count, 1) > step:
            raise ValueError(f'PointCloud2 field {f.name!r} at offset {f.offset} does not '
                             f'fit in point_step {step}')
        names.append(f.name)
        formats.append((dt, (f.count,)) if f.count > 1 else dt)
        offsets.append(f.offset)
    rows = np.frombuffer(data, dtype=np.uint8)[:int(msg.row_step) * int(msg.height)]
    rows = rows.reshape(int(msg.height), int(msg.row_step))[:, :step * int(msg.width)]
    packed = np.ascontiguousarray(rows).reshape(-1)
    dtype = np.dtype({'names': names, 'formats': formats, 'offsets': offsets,
                      'itemsize': step})
    structured = np.frombuffer(packed.tobytes(), dtype=dtype, count=n)
    return {name: structured[name].astype(structured[name].dtype.newbyteorder('='))
            for name in names}


def cloud_points(columns: dict) -> np.ndarray:
    """Return the x, y, z columns of a parsed cloud as points [N, 3] float64."""
    missing = [k for k in 'xyz' if k not in columns]
    if missing:
        raise ValueError(f'point cloud lacks field(s) {missing}')
    return np.stack([columns['x'], columns['y'], columns['z']], axis=1).astype(np.float64)


def segment_colors(lines: np.ndarray, directions: np.ndarray | None = None) -> np.ndarray:
    """Colour each segment [M, 2, 3] by its nearest dominant direction [K, 3] (or axis).

    Returns:
        [M, 3] float RGB in [0, 1]. Without `directions`, the nearest world axis decides.
    """
    lines = np.asarray(lines, dtype=np.float64).reshape(-1, 2, 3)
    d = lines[:, 1] - lines[:, 0]
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    if directions is None or len(directions) == 0:
        return _AXIS_COLORS[np.argmax(np.abs(d), axis=1)]
    dirs = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    dirs = dirs / np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-12)
    # A line has no sign: compare |cos|.
    nearest = np.argmax(np.abs(d @ dirs.T), axis=1)
    return _PALETTE[nearest % len(_PALETTE)]


def line_markers(lines: np.ndarray, seconds: float, frame_id: str = 'map',
                 directions: np.ndarray | None = None, width: float = 0.01,
                 ns: str = 'lines') -> MarkerArray:
    """Return a MarkerArray holding one LINE_LIST marker of 3D segments [M, 2, 3]."""
    lines = np.asarray(lines, dtype=np.float64).reshape(-1, 2, 3)
    finite = np.isfinite(lines).all(axis=(1, 2))
    lines = lines[finite]
    colors = segment_colors(lines, directions)
    marker = Marker(header=header(seconds, frame_id), ns=ns, id=0, type=Marker.LINE_LIST,
                    action=Marker.ADD)
    marker.pose.orientation.w = 1.0
    marker.scale.x = float(width)
    marker.color = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
    marker.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))
                     for p in lines.reshape(-1, 3)]
    marker.colors = [ColorRGBA(r=float(c[0]), g=float(c[1]), b=float(c[2]), a=1.0)
                     for c in np.repeat(colors, 2, axis=0)]
    return MarkerArray(markers=[marker])


def markers_to_lines(msg: MarkerArray) -> np.ndarray:
    """Return the segments [M, 2, 3] of every LINE_LIST marker in a MarkerArray."""
    pts = [[p.x, p.y, p.z] for m in msg.markers if m.type == Marker.LINE_LIST
           for p in m.points]
    return np.array(pts, dtype=np.float64).reshape(-1, 2, 3)


# --- keyframe bundle ------------------------------------------------------------------
PARTS = ('color', 'depth', 'camera_info', 'pose', 'points', 'lines')
CAMERA_PARTS = ('color', 'depth', 'camera_info')   # in the keyframe's frame: carry its id
FRAME_PREFIX = 'keyframe_'


def _image_array(msg: Image, encoding: str) -> np.ndarray:
    if msg.encoding != encoding:
        raise ValueError(f'keyframe image has encoding {msg.encoding!r}, expected {encoding!r}')
    return msg_to_image(msg)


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
    ids = {p: keyframe_id_from_frame(parts[p].header.frame_id) for p in CAMERA_PARTS}
    if len(set(ids.values())) != 1:
        raise ValueError(f'keyframe bundle parts name different keyframes: {ids}')
    kf_id = ids['color']
    color = _image_array(parts['color'], 'rgb8')
    depth = _image_array(parts['depth'], '32FC1')
    camera = camera_info_to_camera(parts['camera_info'])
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


def keyframe_path_msg(poses: dict, frame_id: str = 'map') -> Path:
    """Return the keyframe/path of {keyframe id: (stamp s, T_wc [4, 4])}, ids ascending.

    The poses are in the Path's `frame_id`. Each PoseStamped is stamped with its
    keyframe's stamp and names its keyframe in its header.frame_id (`keyframe_<id>`, the
    keyframe's camera frame, as in the bundle): a correction reaches the keyframe by id.
    """
    ids = sorted(poses)
    msg = path_msg([poses[i][0] for i in ids], [poses[i][1] for i in ids], frame_id)
    for kf_id, pose in zip(ids, msg.poses):
        pose.header.frame_id = keyframe_frame_id(kf_id)
    return msg


def keyframe_path_poses(msg: Path) -> dict[int, tuple[int, np.ndarray]]:
    """Return {keyframe id: (stamp ns, T_wc [4, 4])} of a keyframe/path.

    Raises:
        ValueError: a pose that names no keyframe (frame_id not `keyframe_<id>`: a Path
            of another kind) or has an invalid quaternion.
    """
    ids = [keyframe_id_from_frame(p.header.frame_id) for p in msg.poses]
    stamps, poses = path_to_arrays(msg)
    return {kf_id: (int(ns), T) for kf_id, ns, T in zip(ids, stamps, poses)}

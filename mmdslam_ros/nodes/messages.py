"""Builders and parsers for the standard messages the nodes publish (DESIGN §4).

PointCloud2 (any float32 / uint32 fields, `rgb` packed as PCL does), one LINE_LIST
MarkerArray of the 3D line map, nav_msgs Path and Odometry, PoseStamped. Standard types
only, so every topic is introspectable with any ROS tool.
"""
from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point, PoseStamped
from nav_msgs.msg import Odometry, Path
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from mmdslam_ros.geometry import so3_log
from mmdslam_ros.ros_conversions import (
    float_to_stamp,
    matrix_to_pose,
    pose_to_matrix,
    stamp_to_ns,
)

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

"""Conversions between ROS messages and the package's types (DESIGN §4, the small cv_bridge).

Images: rgb8, bgr8, mono8 colour (always returned as RGB uint8, mono8 as [H, W]), 16UC1
millimetres and 32FC1 metres depth (returned as float32 metres, invalid = 0), honouring
`step` and `is_bigendian`; the pixel work is `datasets.images.decode_image` /
`encode_image`, shared with the bag reader. Also CameraInfo <-> Camera, stamps and poses.
Only message packages are imported here, never rclpy itself.
"""
from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, Quaternion
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header

from mmdslam_ros.camera import Camera
from mmdslam_ros.datasets.images import decode_image, encode_image
from mmdslam_ros.geometry import quat_to_rotation, rotation_to_quat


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
        ValueError: an empty CameraInfo (zero focal length or size).
    """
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

"""The TF tree of the tracker as REP 105 asks: map -> odom -> base, base -> camera optical.

Pure transform arithmetic (no rclpy, no tf2); the tracker node turns its results into
TransformStamped messages. It is ROS plumbing around the paper's tracker (§III-A), which
estimates camera poses T_wc in its own world frame: the optical frame of the first camera
(z forward, x right, y down).

Frames:

- `base`: the robot body (REP 103: x forward, y left, z up); the camera's optical frame
  sits at the static extrinsic T_base_cam in it (`base_to_camera_*` parameters, by
  default the bare optical rotation, i.e. base = the camera body).
- `map`: the base frame at the first tracked frame, so its z axis is up whenever the
  robot starts level. The tracker's world sits at the static T_map_world = T_base_cam
  in it (`world_in_map`), and every published pose, path, point and line is moved by it.
- `odom`: continuous. odom -> base follows tracking frame by frame; the jumps that
  bundle adjustment, loop closure and global BA apply to the current pose go into
  map -> odom instead (`correct`), so odom -> base never jumps while map -> base is
  always the best estimate: T_map_odom @ T_odom_base == T_map_base.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

# base (x forward, y left, z up) -> optical (z forward, x right, y down), as realsense-ros
# publishes camera_link -> camera_color_optical_frame.
OPTICAL_RPY = (-math.pi / 2, 0.0, -math.pi / 2)


def transform_from_xyz_rpy(x: float, y: float, z: float, roll: float, pitch: float,
                           yaw: float) -> np.ndarray:
    """Return the 4x4 transform of a translation and ROS roll-pitch-yaw (fixed x, y, z axes).

    The convention of URDF `<origin rpy>` and `static_transform_publisher`:
    R = Rz(yaw) @ Ry(pitch) @ Rx(roll).
    """
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('xyz', [roll, pitch, yaw]).as_matrix()
    T[:3, 3] = [x, y, z]
    return T


def xyz_rpy_from_transform(T: np.ndarray) -> tuple[float, ...]:
    """Return (x, y, z, roll, pitch, yaw) of a rigid 4x4 transform."""
    roll, pitch, yaw = Rotation.from_matrix(np.asarray(T)[:3, :3]).as_euler('xyz')
    return (float(T[0, 3]), float(T[1, 3]), float(T[2, 3]), float(roll), float(pitch),
            float(yaw))


def rigid_inverse(T: np.ndarray) -> np.ndarray:
    """Return the inverse of a rigid 4x4 transform."""
    out = np.eye(4)
    R = np.asarray(T)[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ np.asarray(T)[:3, 3]
    return out


class Rep105Frames:
    """map -> odom -> base transforms from the tracker's camera poses.

    Args:
        T_base_cam: [4, 4] pose of the camera's optical frame in the base frame.
    """

    def __init__(self, T_base_cam: np.ndarray):
        self.T_base_cam = np.asarray(T_base_cam, dtype=np.float64).copy()
        self._T_cam_base = rigid_inverse(self.T_base_cam)
        self.reset()

    def reset(self) -> None:
        """Start over: map -> odom is the identity again (a new map)."""
        self.T_map_odom = np.eye(4)

    @property
    def world_in_map(self) -> np.ndarray:
        """Return T_map_world: the tracker's world (first camera frame) in the map frame."""
        return self.T_base_cam

    def camera_in_map(self, T_wc: np.ndarray) -> np.ndarray:
        """Return the camera pose [4, 4] in the map frame of a tracker pose T_wc."""
        return self.T_base_cam @ T_wc

    def base_in_map(self, T_wc: np.ndarray) -> np.ndarray:
        """Return the base pose [4, 4] in the map frame of a tracker pose T_wc."""
        return self.T_base_cam @ T_wc @ self._T_cam_base

    def points_in_map(self, points_w: np.ndarray) -> np.ndarray:
        """Return world points [N, 3] in the map frame (also for [M, 2, 3] segments)."""
        p = np.asarray(points_w, dtype=np.float64)
        R, t = self.T_base_cam[:3, :3], self.T_base_cam[:3, 3]
        return (p.reshape(-1, 3) @ R.T + t).reshape(p.shape)

    def track(self, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return (T_map_odom, T_odom_base) for a newly tracked pose T_wc."""
        return self.T_map_odom.copy(), rigid_inverse(self.T_map_odom) @ self.base_in_map(T_wc)

    def correct(self, T_wc_before: np.ndarray, T_wc_after: np.ndarray) -> np.ndarray:
        """Move the latest pose's correction (BA, loop, global BA) into map -> odom.

        Args:
            T_wc_before: the latest frame's pose as it was tracked and published.
            T_wc_after: the same frame's pose after the optimisation.

        Returns:
            The new T_map_odom; odom -> base of that frame is unchanged by it.
        """
        delta = self.base_in_map(T_wc_after) @ rigid_inverse(self.base_in_map(T_wc_before))
        T = delta @ self.T_map_odom
        # Keep the rotation orthonormal over many small corrections.
        U, _, Vt = np.linalg.svd(T[:3, :3])
        T[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        self.T_map_odom = T
        return T.copy()

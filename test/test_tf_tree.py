"""The REP 105 transform arithmetic (tf_tree): frames, the map -> odom split, no ROS."""
import math
import subprocess
import sys

import numpy as np
import pytest

from mmdslam_ros.geometry import se3_exp
from mmdslam_ros.tf_tree import (
    OPTICAL_RPY,
    Rep105Frames,
    rigid_inverse,
    transform_from_xyz_rpy,
    xyz_rpy_from_transform,
)


def _optical(x=0.0, y=0.0, z=0.0):
    return transform_from_xyz_rpy(x, y, z, *OPTICAL_RPY)


def test_rpy_follows_the_ros_fixed_axis_convention():
    # yaw +90 deg turns x into y; pitch +90 deg turns x into -z; roll +90 deg turns y into z.
    T = transform_from_xyz_rpy(1.0, 2.0, 3.0, 0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])
    R = transform_from_xyz_rpy(0, 0, 0, 0.0, math.pi / 2, 0.0)[:3, :3]
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 0, -1], atol=1e-12)
    R = transform_from_xyz_rpy(0, 0, 0, math.pi / 2, 0.0, 0.0)[:3, :3]
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    # Applied in the order roll, pitch, yaw about fixed axes: R = Rz Ry Rx.
    r, p, y = 0.3, -0.4, 1.1
    Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    np.testing.assert_allclose(transform_from_xyz_rpy(0, 0, 0, r, p, y)[:3, :3], Rz @ Ry @ Rx,
                               atol=1e-12)
    np.testing.assert_allclose(xyz_rpy_from_transform(transform_from_xyz_rpy(
        0.1, 0.2, 0.3, r, p, y)), (0.1, 0.2, 0.3, r, p, y), atol=1e-12)


def test_default_optical_rotation_looks_along_base_x():
    R = _optical()[:3, :3]
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0], atol=1e-12)   # optical z: forward
    np.testing.assert_allclose(R @ [1, 0, 0], [0, -1, 0], atol=1e-12)  # optical x: right
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, -1], atol=1e-12)  # optical y: down


def test_map_is_the_first_base_pose_and_z_stays_up():
    frames = Rep105Frames(_optical(0.1, 0.0, 0.5))   # camera 10 cm ahead, 50 cm up
    np.testing.assert_allclose(frames.base_in_map(np.eye(4)), np.eye(4), atol=1e-12)
    # The camera moves 1 m along its optical axis and turns 90 deg right (+90 deg about
    # its y axis, which points down): the camera ends 1 m further along map x, the base
    # (10 cm behind it, 50 cm below) swings with it, and yaws by -90 deg, still level.
    T_wc = np.eye(4)
    T_wc[:3, 3] = [0, 0, 1.0]
    T_wc[:3, :3] = transform_from_xyz_rpy(0, 0, 0, 0, math.pi / 2, 0)[:3, :3]
    np.testing.assert_allclose(frames.camera_in_map(T_wc)[:3, 3], [1.1, 0, 0.5], atol=1e-12)
    T_mb = frames.base_in_map(T_wc)
    np.testing.assert_allclose(T_mb[:3, 3], [1.1, 0.1, 0.0], atol=1e-12)
    x, y, z, roll, pitch, yaw = xyz_rpy_from_transform(T_mb)
    assert (roll, pitch) == pytest.approx((0.0, 0.0), abs=1e-12)
    assert yaw == pytest.approx(-math.pi / 2)
    # The camera's pose in the map is the base pose times the extrinsic.
    np.testing.assert_allclose(frames.camera_in_map(T_wc), T_mb @ frames.T_base_cam,
                               atol=1e-12)
    # A point 2 m in front of the first camera lies 2 m ahead of the mount, 0.5 m up.
    np.testing.assert_allclose(frames.points_in_map(np.array([[0, 0, 2.0]])),
                               [[2.1, 0, 0.5]], atol=1e-12)
    segs = np.zeros((3, 2, 3))
    assert frames.points_in_map(segs).shape == (3, 2, 3)


def test_map_odom_base_chain_equals_the_tracked_pose():
    rng = np.random.default_rng(3)
    frames = Rep105Frames(_optical(0.05, -0.02, 0.3))
    for _ in range(20):
        T_wc = se3_exp(rng.normal(size=6))
        if rng.random() < 0.3:
            frames.correct(T_wc, se3_exp(rng.normal(scale=0.1, size=6)) @ T_wc)
        T_mo, T_ob = frames.track(T_wc)
        np.testing.assert_allclose(T_mo @ T_ob, frames.base_in_map(T_wc), atol=1e-9)
        np.testing.assert_allclose(T_mo[:3, :3] @ T_mo[:3, :3].T, np.eye(3), atol=1e-12)


def test_a_correction_moves_map_odom_and_leaves_odom_base_continuous():
    frames = Rep105Frames(_optical())
    # The camera drives forward 5 cm a frame; at frame 10 a loop closure shifts the map's
    # estimate of the current pose by 0.3 m sideways and 5 deg of yaw, at frame 15 a
    # global BA by another 0.2 m and -8 deg.
    jumps_at = {10: se3_exp(np.array([0.3, 0.0, 0.0, 0.0, math.radians(5), 0.0])),
                15: se3_exp(np.array([0.0, 0.0, 0.2, 0.0, math.radians(-8), 0.0]))}
    odom, map_base = [], []
    jump = prev = np.eye(4)
    for k in range(20):
        T = np.eye(4)
        T[2, 3] = 0.05 * k
        if k in jumps_at:
            frames.correct(prev, jumps_at[k] @ prev)      # the last published frame moved
            jump = jumps_at[k] @ jump
        T_wc = jump @ T                         # tracked against the corrected map
        T_mo, T_ob = frames.track(T_wc)
        odom.append(T_ob)
        map_base.append(T_mo @ T_ob)
        prev = T_wc
    steps = [np.linalg.norm(odom[k + 1][:3, 3] - odom[k][:3, 3]) for k in range(19)]
    np.testing.assert_allclose(steps, 0.05, atol=1e-9)       # no jump in odom -> base
    np.testing.assert_allclose(odom[-1][:3, :3], np.eye(3), atol=1e-9)   # nor a turn
    jumps = [np.linalg.norm(map_base[k + 1][:3, 3] - map_base[k][:3, 3]) for k in range(19)]
    assert jumps[9] > 0.25 and jumps[14] > 0.15              # map -> base took the jumps
    np.testing.assert_allclose(frames.T_map_odom, frames.base_in_map(jump) @ rigid_inverse(
        frames.base_in_map(np.eye(4))), atol=1e-9)
    frames.reset()
    np.testing.assert_allclose(frames.T_map_odom, np.eye(4))


def test_tf_tree_imports_no_ros():
    code = ('import sys, mmdslam_ros.tf_tree\n'
            "assert 'rclpy' not in sys.modules and not any("
            "m.endswith('_msgs') or m.startswith('tf2') for m in sys.modules)")
    done = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr

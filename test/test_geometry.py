"""Property tests on random inputs for mmdslam_ros.geometry and mmdslam_ros.camera."""
import numpy as np
import pytest

from mmdslam_ros.camera import Camera
from mmdslam_ros.geometry import (
    pose_from_tum,
    pose_to_tum,
    quat_to_rotation,
    rotation_to_quat,
    se3_exp,
    se3_inverse,
    se3_log,
    skew,
    so3_exp,
    so3_log,
    transform_points,
    umeyama_alignment,
)

RNG = np.random.default_rng(1234)


def random_rotation_vectors(n, max_angle=np.pi - 1e-3):
    axes = RNG.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return axes * RNG.uniform(0, max_angle, (n, 1))


def random_pose():
    return se3_exp(np.concatenate([RNG.normal(0, 2, 3), random_rotation_vectors(1)[0]]))


def assert_rotation(R):
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


def test_skew_is_the_cross_product():
    a, b = RNG.normal(size=(2, 3))
    np.testing.assert_allclose(skew(a) @ b, np.cross(a, b), atol=1e-14)
    stack = RNG.normal(size=(5, 3))
    np.testing.assert_allclose(skew(stack)[2], skew(stack[2]))


def test_so3_exp_log_are_inverse():
    for phi in random_rotation_vectors(200):
        R = so3_exp(phi)
        assert_rotation(R)
        np.testing.assert_allclose(so3_log(R), phi, atol=1e-9)
    for phi in ([0, 0, 0], [1e-10, -2e-10, 3e-10], [1e-5, 0, 0]):
        np.testing.assert_allclose(so3_log(so3_exp(phi)), phi, atol=1e-15)


@pytest.mark.parametrize('gap', [0.0, 1e-12, 1e-9, 1e-7, 1e-6, 2e-6, 1e-4, 2e-3])
def test_so3_log_near_180_degrees(gap):
    for axis in RNG.normal(size=(20, 3)):
        axis /= np.linalg.norm(axis)
        R = so3_exp(axis * (np.pi - gap))
        phi = so3_log(R)
        np.testing.assert_allclose(so3_exp(phi), R, atol=1e-12)
        assert np.linalg.norm(phi) == pytest.approx(np.pi - gap, abs=1e-12)
        if gap > 0:  # at exactly pi the rotation vector is defined only up to sign
            np.testing.assert_allclose(phi, axis * (np.pi - gap), atol=1e-9)


def test_se3_exp_log_are_inverse_and_inverse_is_inverse():
    for _ in range(100):
        xi = np.concatenate([RNG.normal(0, 3, 3), random_rotation_vectors(1)[0]])
        T = se3_exp(xi)
        np.testing.assert_allclose(se3_log(T), xi, atol=1e-9)
        np.testing.assert_allclose(T @ se3_inverse(T), np.eye(4), atol=1e-12)
        np.testing.assert_allclose(se3_inverse(T) @ T, np.eye(4), atol=1e-12)
        np.testing.assert_allclose(se3_inverse(T), np.linalg.inv(T), atol=1e-12)


def test_se3_exp_of_a_sum_is_the_product_for_commuting_twists():
    axis = RNG.normal(size=3)
    axis /= np.linalg.norm(axis)
    xi_a = np.concatenate([0.5 * axis, 0.3 * axis])  # screw motions about one axis commute
    xi_b = np.concatenate([-1.5 * axis, 0.7 * axis])
    np.testing.assert_allclose(se3_exp(xi_a + xi_b), se3_exp(xi_a) @ se3_exp(xi_b),
                               atol=1e-12)


def test_transform_points_matches_homogeneous_product():
    T, P = random_pose(), RNG.normal(size=(50, 3))
    homo = np.concatenate([P, np.ones((50, 1))], axis=1) @ T.T
    np.testing.assert_allclose(transform_points(T, P), homo[:, :3], atol=1e-12)


def test_quaternion_round_trip_including_near_180_degrees():
    phis = list(random_rotation_vectors(200))
    for axis in RNG.normal(size=(30, 3)):
        axis /= np.linalg.norm(axis)
        phis += [axis * np.pi, axis * (np.pi - 1e-9), axis * (np.pi - 1e-5)]
    for ax in np.eye(3):  # the Shepperd branches for each dominant diagonal entry
        phis.append(ax * np.pi)
    for phi in phis:
        R = so3_exp(phi)
        q = rotation_to_quat(R)
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12) and q[3] >= 0
        np.testing.assert_allclose(quat_to_rotation(q), R, atol=1e-12)
        theta = np.linalg.norm(phi)
        expected = np.concatenate([np.sin(theta / 2) * phi / theta, [np.cos(theta / 2)]])
        assert min(np.abs(q - expected).max(), np.abs(q + expected).max()) < 1e-9
    # Any scaled, signed quaternion gives the same rotation and comes back canonical.
    q = RNG.normal(size=4)
    R = quat_to_rotation(q)
    np.testing.assert_allclose(quat_to_rotation(-3.0 * q), R, atol=1e-12)
    q_unit = q / np.linalg.norm(q) * np.sign(q[3])
    np.testing.assert_allclose(rotation_to_quat(R), q_unit, atol=1e-12)


def test_tum_pose_round_trip():
    for _ in range(50):
        T = random_pose()
        row = pose_to_tum(T)
        assert row.shape == (7,)
        np.testing.assert_allclose(pose_from_tum(row), T, atol=1e-12)


def test_umeyama_recovers_a_random_rigid_transform():
    for _ in range(20):
        T = random_pose()
        src = RNG.normal(0, 1, (100, 3))
        dst = transform_points(T, src)
        R, t, s = umeyama_alignment(src, dst)
        assert_rotation(R)
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-10)
        np.testing.assert_allclose(t, T[:3, 3], atol=1e-10)
        assert s == 1.0
        # With scale.
        R, t, s = umeyama_alignment(src, 2.5 * dst, with_scale=True)
        assert s == pytest.approx(2.5, rel=1e-10)
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-10)
        np.testing.assert_allclose(t, 2.5 * T[:3, 3], atol=1e-9)


def test_umeyama_with_noise_is_close_and_never_reflects():
    T = random_pose()
    src = RNG.normal(0, 1, (500, 3))
    dst = transform_points(T, src) + RNG.normal(0, 0.01, (500, 3))
    R, t, _ = umeyama_alignment(src, dst)
    assert np.degrees(np.linalg.norm(so3_log(R.T @ T[:3, :3]))) < 0.2
    np.testing.assert_allclose(t, T[:3, 3], atol=5e-3)
    # A mirrored point set: the best proper rotation, never a reflection.
    mirrored = src * np.array([1.0, 1.0, -1.0])
    R, _, _ = umeyama_alignment(src, mirrored)
    assert_rotation(R)
    with pytest.raises(ValueError, match='N>=3'):
        umeyama_alignment(src[:2], dst[:2])


CAM = Camera(fx=525.0, fy=520.0, cx=319.5, cy=239.5, width=640, height=480)


def test_project_backproject_are_inverse():
    uv = RNG.uniform([0, 0], [640, 480], (200, 2))
    depth = RNG.uniform(0.3, 8.0, 200)
    P = CAM.backproject(uv, depth)
    np.testing.assert_allclose(P[:, 2], depth)
    np.testing.assert_allclose(CAM.project(P), uv, atol=1e-9)
    # Any point in front of the camera survives project -> backproject.
    Q = np.column_stack([RNG.normal(0, 1, (100, 2)), RNG.uniform(0.5, 5, 100)])
    np.testing.assert_allclose(CAM.backproject(CAM.project(Q), Q[:, 2]), Q, atol=1e-12)
    np.testing.assert_allclose(CAM.K @ Q[0] / Q[0, 2], [*CAM.project(Q[:1])[0], 1.0],
                               atol=1e-12)


def test_backproject_depth_matches_per_pixel_backproject():
    depth = RNG.uniform(0.5, 4.0, (48, 64)).astype(np.float32)
    cam = CAM.resized(64, 48)
    cloud = cam.backproject_depth(depth)
    assert cloud.shape == (48, 64, 3)
    v, u = np.mgrid[0:48, 0:64]
    uv = np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)
    np.testing.assert_allclose(cloud.reshape(-1, 3),
                               cam.backproject(uv, depth.ravel().astype(np.float64)),
                               rtol=1e-5, atol=1e-5)


def test_scaled_and_resized_intrinsics_follow_the_pixel_centre_convention():
    P = np.column_stack([RNG.normal(0, 1, (50, 2)), RNG.uniform(1, 5, 50)])
    uv = CAM.project(P)
    half = CAM.scaled(0.5)
    assert (half.width, half.height) == (320, 240)
    # Pixel centres map as u' = (u + 0.5) f - 0.5.
    np.testing.assert_allclose(half.project(P), (uv + 0.5) * 0.5 - 0.5, atol=1e-9)
    small = CAM.resized(160, 96)
    assert (small.width, small.height) == (160, 96)
    sx, sy = 160 / 640, 96 / 480
    expected = np.column_stack([(uv[:, 0] + 0.5) * sx - 0.5, (uv[:, 1] + 0.5) * sy - 0.5])
    np.testing.assert_allclose(small.project(P), expected, atol=1e-9)
    np.testing.assert_allclose(CAM.resized(640, 480).K, CAM.K, atol=1e-12)
    np.testing.assert_allclose(CAM.scaled(2.0).scaled(0.5).K, CAM.K, atol=1e-12)
    assert Camera(**CAM.to_dict()) == CAM

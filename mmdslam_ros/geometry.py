"""SO(3) / SE(3) helpers, quaternions and Umeyama alignment (numpy only).

Conventions: a twist is [rho (translation), phi (rotation)]; quaternions are stored
[qx, qy, qz, qw] as in the TUM trajectory format.
"""
from __future__ import annotations

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """Return the skew-symmetric matrix [3, 3] of v [3] (or a stack [N, 3] -> [N, 3, 3])."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Map a rotation vector [3] to a rotation matrix (Rodrigues)."""
    phi = np.asarray(phi, dtype=np.float64)
    theta = np.linalg.norm(phi)
    K = skew(phi)
    if theta < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return (np.eye(3) + np.sin(theta) / theta * K
            + (1.0 - np.cos(theta)) / theta ** 2 * K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Map a rotation matrix to its rotation vector [3]."""
    R = np.asarray(R, dtype=np.float64)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    cos = (np.trace(R) - 1.0) / 2.0
    # atan2 of (sin, cos) stays accurate near 0 and pi, where arccos(cos) loses half the
    # digits (and the axis scale w / sin(theta) with them).
    theta = np.arctan2(0.5 * np.linalg.norm(w), cos)
    if theta < 1e-8:
        return 0.5 * w
    if np.pi - theta < 1e-3:
        # Near pi the antisymmetric part vanishes: read the axis off the symmetric part,
        # (R + R^T) / 2 - cos I = (1 - cos) n n^T, and take its sign from w.
        B = 0.5 * (R + R.T) - cos * np.eye(3)
        axis = B[np.argmax(np.diag(B))]
        axis = axis / np.linalg.norm(axis)
        if axis @ w < 0:
            axis = -axis
        return axis * theta
    return theta / np.linalg.norm(w) * w


def _left_jacobian(phi: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(phi)
    K = skew(phi)
    if theta < 1e-8:
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    return (np.eye(3) + (1 - np.cos(theta)) / theta ** 2 * K
            + (theta - np.sin(theta)) / theta ** 3 * K @ K)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Map a twist [rho, phi] (6) to a 4x4 rigid transform."""
    xi = np.asarray(xi, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = so3_exp(xi[3:])
    T[:3, 3] = _left_jacobian(xi[3:]) @ xi[:3]
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """Map a 4x4 rigid transform to its twist [rho, phi] (6)."""
    phi = so3_log(T[:3, :3])
    rho = np.linalg.solve(_left_jacobian(phi), T[:3, 3])
    return np.concatenate([rho, phi])


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Return the rotation angle (degrees) of rotations R [N, 3, 3], robust near 0 and 180."""
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    cos = 0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0)
    # sin from the skew part keeps small angles exact, where arccos(cos) loses digits.
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0],
                  R[:, 1, 0] - R[:, 0, 1]], axis=1)
    sin = 0.5 * np.linalg.norm(w, axis=1)
    return np.degrees(np.arctan2(sin, np.clip(cos, -1.0, 1.0)))


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Invert a 4x4 rigid transform without a general matrix inverse."""
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points [N, 3]."""
    return points @ T[:3, :3].T + T[:3, 3]


def quat_to_rotation(q: np.ndarray) -> np.ndarray:
    """Convert a quaternion [qx, qy, qz, qw] to a rotation matrix."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rotation_to_quat(R: np.ndarray) -> np.ndarray:
    """Convert a rotation matrix to a unit quaternion [qx, qy, qz, qw] with qw >= 0."""
    m = np.asarray(R, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def pose_from_tum(values: np.ndarray) -> np.ndarray:
    """Build a 4x4 pose from a TUM row [tx, ty, tz, qx, qy, qz, qw]."""
    T = np.eye(4)
    T[:3, :3] = quat_to_rotation(values[3:7])
    T[:3, 3] = values[:3]
    return T


def pose_to_tum(T: np.ndarray) -> np.ndarray:
    """Return the TUM row [tx, ty, tz, qx, qy, qz, qw] of a 4x4 pose."""
    return np.concatenate([T[:3, 3], rotation_to_quat(T[:3, :3])])


def umeyama_alignment(src: np.ndarray, dst: np.ndarray, with_scale: bool = False):
    """Find R, t (, s) minimising ||dst - (s R src + t)||^2 over point sets [N, 3].

    Returns:
        (R [3, 3], t [3], s) with s = 1 when `with_scale` is False.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f'umeyama_alignment needs two [N>=3, 3] arrays, got {src.shape} '
                         f'and {dst.shape}')
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = 1.0
    if with_scale:
        var = (xs ** 2).sum() / len(src)
        s = float(np.trace(np.diag(D) @ S) / var)
    t = mu_d - s * R @ mu_s
    return R, t, s

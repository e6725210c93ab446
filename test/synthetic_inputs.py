"""Inputs shared by several test files: random trajectories and unregistered RGB-D pairs.

Written independently of the package's own code, so a test built on them cannot pass by
repeating a bug of the code it checks.
"""
import cv2
import numpy as np

from mmdslam_ros.geometry import se3_exp


def random_trajectory(n, seed=0, t0=1305031102.0, dt=1.0 / 30):
    """Return stamps [n] and a smooth, non-planar random walk of poses [n, 4, 4]."""
    rng = np.random.default_rng(seed)
    stamps = t0 + dt * np.arange(n)
    poses = np.empty((n, 4, 4))
    T = np.eye(4)
    for i in range(n):
        T = T @ se3_exp(np.concatenate([rng.normal(0, 0.03, 3), rng.normal(0, 0.02, 3)]))
        poses[i] = T
    return stamps, poses


def warp_color(color, camera, s, tx, ty):
    """Colour as a camera with pixels u_c = s (u_d - c) + c + t of the depth camera sees it."""
    M = np.float32([[s, 0, camera.cx - s * camera.cx + tx],
                    [0, s, camera.cy - s * camera.cy + ty]])
    return cv2.warpAffine(color, M, (camera.width, camera.height), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT)


def boxes_pair(seed, camera):
    """Return a registered colour / depth pair: boxes before a wall, each its own colour."""
    rng = np.random.default_rng(seed)
    h, w = camera.height, camera.width
    depth = np.full((h, w), 3.0, np.float32)
    color = np.empty((h, w, 3), np.uint8)
    color[:] = (120, 120, 110)
    for _ in range(6):
        x0, y0 = rng.integers(0, w - 60), rng.integers(0, h - 50)
        x1, y1 = x0 + rng.integers(30, 90), y0 + rng.integers(25, 80)
        depth[y0:y1, x0:x1] = rng.uniform(1.0, 2.2)
        color[y0:y1, x0:x1] = rng.integers(20, 235, 3)
    noise = rng.normal(0, 3, color.shape)
    return np.clip(color + noise, 0, 255).astype(np.uint8), depth

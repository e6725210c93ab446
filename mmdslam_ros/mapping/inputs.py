"""The mapper's input queue: keyframes and pose corrections, checked on arrival (DESIGN §4).

Keyframes come from ROS callbacks or the plain pipeline while another thread trains, so
they are validated at once (bad input is named to the caller, not found mid-training)
and only queued under a small lock; the training thread takes the whole queue between
two iterations and applies it in arrival order.
"""
from __future__ import annotations

import threading
import warnings

import numpy as np

from mmdslam_ros.keyframe import Keyframe

KEYFRAME, POSES = 'keyframe', 'poses'    # the kinds of queued item


def check_keyframe(kf: Keyframe) -> np.ndarray:
    """Validate a keyframe; return its depth with NaN / inf / negative set to 0 (warned).

    The warning points at the caller of the method that calls this (`Mapper.add_keyframe`).

    Raises:
        ValueError: naming the problem (mismatched sizes, wrong dtype, bad pose).
    """
    cam = kf.camera
    color = np.asarray(kf.color)
    depth = np.asarray(kf.depth)
    if color.ndim != 3 or color.shape[2] != 3:
        raise ValueError(f'keyframe {kf.id}: colour must be [H, W, 3], got {color.shape}')
    if color.dtype != np.uint8:
        raise ValueError(f'keyframe {kf.id}: colour must be uint8, got {color.dtype}')
    if depth.shape != color.shape[:2]:
        raise ValueError(f'keyframe {kf.id}: depth {depth.shape} and colour '
                         f'{color.shape[:2]} sizes differ')
    if (cam.width, cam.height) != (color.shape[1], color.shape[0]):
        raise ValueError(f'keyframe {kf.id}: camera is {cam.width}x{cam.height} but the '
                         f'image is {color.shape[1]}x{color.shape[0]}')
    T = np.asarray(kf.T_wc, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f'keyframe {kf.id}: T_wc must be a finite 4x4 matrix')
    depth = depth.astype(np.float32)
    bad = ~np.isfinite(depth) | (depth < 0)
    if bad.any():
        warnings.warn(f'keyframe {kf.id}: {int(bad.sum())} depth pixels are NaN/inf/negative;'
                      ' treated as invalid (0)', stacklevel=3)
        depth = np.where(bad, 0.0, depth).astype(np.float32)
    return depth


def check_poses(poses: dict) -> dict[int, np.ndarray]:
    """Return corrected poses {keyframe id: T_wc [4, 4] float64}.

    Raises:
        ValueError: naming the keyframe whose pose is not a finite 4x4 matrix.
    """
    clean = {}
    for kid, T in poses.items():
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f'pose of keyframe {kid} must be a finite 4x4 matrix')
        clean[int(kid)] = T
    return clean


class InputQueue:
    """Thread-safe FIFO of (kind, item): KEYFRAME (Keyframe, depth) or POSES {id: T_wc}."""

    def __init__(self):
        self._items: list[tuple[str, object]] = []
        self._lock = threading.Lock()

    def put(self, kind: str, item) -> None:
        """Queue one checked item."""
        with self._lock:
            self._items.append((kind, item))

    def take(self) -> list[tuple[str, object]]:
        """Return and remove everything queued, oldest first."""
        with self._lock:
            items, self._items = self._items, []
        return items

    def pending(self) -> bool:
        """Return True while anything is queued."""
        with self._lock:
            return bool(self._items)

"""Training views: a keyframe's image pyramid on the device, as the mapper trains on it (§III-B).

Each keyframe is kept at the levels of `schedule.pyramid_scales` (finest first, halved
per level), compactly: uint8 colour and float16 depth, about 2 MB per 640x480 keyframe
instead of 6.5; the training step converts the level it uses.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from mmdslam_ros.camera import Camera
from mmdslam_ros.mapping import schedule


@dataclass
class TrainView:
    """A keyframe as the mapper trains on it (image pyramid on the device).

    `camera`, `color` and `depth` are the finest level (`train_scale`), in the colour
    camera's frame (depth registered to it); `pyramid[k]` = (camera, colour, depth) at
    level k, halved per level. Colour is uint8, depth float16 metres, 0 where invalid or
    next to a depth edge.
    """

    id: int
    camera: Camera
    T_wc: np.ndarray          # [4, 4] float64
    color: torch.Tensor       # [H, W, 3] uint8
    depth: torch.Tensor       # [H, W] float16 metres, 0 invalid
    pyramid: list = field(default_factory=list)
    trained: int = 0          # training iterations on this view so far
    median_depth: float = 0.0
    exposure: torch.Tensor | None = None   # [2, 3] log-gain and bias (a leaf), or None
    exposure_opt: torch.optim.Optimizer | None = None
    stamp: float = 0.0        # the keyframe's stamp (seconds): where its exposure holds


def resize(color: np.ndarray, depth: np.ndarray, camera: Camera, scale: float):
    """Return (camera, colour [h, w, 3] float in [0, 1], depth [h, w]) at `scale`."""
    w = max(1, int(round(camera.width * scale)))
    h = max(1, int(round(camera.height * scale)))
    if (w, h) == (camera.width, camera.height):
        return camera, color.astype(np.float32) / 255.0, depth.astype(np.float32)
    color_s = cv2.resize(color, (w, h), interpolation=cv2.INTER_AREA)
    # Nearest keeps depth edges sharp (no mixed foreground/background depths).
    depth_s = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
    return camera.resized(w, h), color_s.astype(np.float32) / 255.0, depth_s


def set_pyramid(view: TrainView, color: np.ndarray, depth: np.ndarray, camera: Camera,
                train_scale: float, levels: int, device: torch.device) -> None:
    """Fill `view`'s pyramid from colour [H, W, 3] uint8 and registered depth [H, W]."""
    pyramid = []
    for sc in schedule.pyramid_scales(train_scale, levels):
        cam_l, color_l, depth_l = resize(color, depth, camera, sc)
        color_u8 = np.clip(color_l * 255.0 + 0.5, 0, 255).astype(np.uint8)
        pyramid.append((cam_l, torch.from_numpy(color_u8).to(device),
                        torch.from_numpy(depth_l.astype(np.float16)).to(device)))
    valid = depth[depth > 0]
    view.pyramid = pyramid
    view.camera, view.color, view.depth = pyramid[0]
    view.median_depth = float(np.median(valid)) if valid.size else 0.0

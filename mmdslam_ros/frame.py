"""The one frame type every source yields (DESIGN §1)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from mmdslam_ros.camera import Camera


@dataclass
class RGBDFrame:
    """One colour + depth frame with its intrinsics.

    Units are converted once, by the reader: colour is RGB uint8, depth float32 metres
    with 0 meaning invalid, `gt_pose` a 4x4 camera-to-world transform when known.
    """

    stamp: float                       # seconds
    color: np.ndarray                  # [H, W, 3] uint8 RGB
    depth: np.ndarray                  # [H, W] float32 metres, 0 = invalid
    camera: Camera
    gt_pose: Optional[np.ndarray] = None  # [4, 4] float64 T_wc
    index: int = 0                     # position in its sequence

"""A consumer RGB-D sensor's defects, applied to exact synthetic renders (DESIGN §5).

The paper evaluates on real RGB-D cameras (TUM / 7-Scenes Kinect v1, §IV); their images
differ from an exact ray cast in ways that break trackers: depth is measured by a
separate IR camera a few centimetres beside the colour camera and then registered into
the colour frame (misregistration, shadow holes beside foreground edges), pixels that
straddle a depth edge report a mixture of both depths (flying pixels), structured light
measures disparity in sub-pixel steps so depth comes in levels whose spacing grows as
z^2, the colour exposure smears the image along each pixel's own motion, auto-exposure
changes the gain smoothly and sometimes in steps, the driver drops frames and stamps
them late or early. Each function here models one of these; `synthetic.py` switches
them on per config field.

Conventions as in synthetic.py: camera x right, y down, z forward; depth in metres with
0 = no measurement; poses T_wc [4, 4].
"""
from __future__ import annotations

import cv2
import numpy as np
from scipy.interpolate import CubicSpline

from mmdslam_ros.camera import Camera


def quantise_disparity(depth: np.ndarray, fx: float, baseline: float,
                       step: float) -> np.ndarray:
    """Round depth to the levels of a disparity measured in `step`-pixel increments.

    Structured light (Kinect v1) measures the disparity d = baseline * fx / z between
    the projected pattern and the IR image in 1/8 px steps; the depth levels are then
    z = baseline * fx / (k * step), spaced by about z^2 * step / (baseline * fx).

    Args:
        depth: [H, W] metres, 0 = invalid (kept 0).
        fx: IR focal length (px).
        baseline: projector-to-IR-camera baseline (m).
        step: disparity resolution (px), e.g. 1/8.

    Returns:
        [H, W] float32 quantised depth.
    """
    bf = baseline * fx
    valid = depth > 0
    disparity = np.where(valid, bf / np.where(valid, depth, 1.0), 0.0)
    levels = np.maximum(np.rint(disparity / step), 1.0)
    return np.where(valid, bf / (levels * step), 0.0).astype(np.float32)


def add_flying_pixels(depth: np.ndarray, fraction: float, rng: np.random.Generator,
                      jump: float = 0.05) -> np.ndarray:
    """Replace a fraction of the pixels on depth edges by a mixture of both sides.

    A pixel whose footprint covers a foreground edge and the background behind it
    returns a depth in between (time-of-flight and structured-light sensors alike):
    such points float in the air off every surface.

    Args:
        depth: [H, W] metres, 0 = invalid.
        fraction: share of the edge pixels that fly (0..1).
        rng: random source (which pixels, where between the two depths).
        jump: relative depth jump (of the nearer depth) in a 3x3 window that makes an edge.

    Returns:
        [H, W] float32 depth.
    """
    valid = depth > 0
    big = np.float32(1e6)
    near = cv2.erode(np.where(valid, depth, big).astype(np.float32), np.ones((3, 3), np.uint8))
    far = cv2.dilate(np.where(valid, depth, 0.0).astype(np.float32), np.ones((3, 3), np.uint8))
    edge = valid & (near < big) & (far - near > jump * near)
    fly = edge & (rng.random(depth.shape) < fraction)
    mix = rng.uniform(0.15, 0.85, size=int(fly.sum())).astype(np.float32)
    out = depth.astype(np.float32, copy=True)
    out[fly] = near[fly] + mix * (far[fly] - near[fly])
    return out


def register_depth(depth_ir: np.ndarray, camera: Camera, t_c_ir: np.ndarray) -> np.ndarray:
    """Reproject a depth image from the IR camera into the colour camera, z-buffered.

    Both cameras share `camera`'s intrinsics and orientation; the IR camera sits at
    `t_c_ir` in the colour frame. Every IR pixel is lifted to 3D, moved into the colour
    frame and written to its nearest colour pixel, the nearest surface winning. Colour
    pixels that see a surface the IR camera cannot (hidden behind a foreground object
    from the IR viewpoint) stay 0: the shadow beside foreground edges, on the side away
    from the IR camera. One-pixel cracks left by resampling (the IR image maps onto the
    colour image slightly stretched) are filled from their two neighbours.

    Args:
        depth_ir: [H, W] IR-camera z-depth (m), 0 = invalid.
        camera: intrinsics of both cameras.
        t_c_ir: [3] IR camera centre in the colour frame (m), e.g. (0.025, 0, 0).

    Returns:
        [H, W] float32 colour-frame z-depth, 0 where nothing lands.
    """
    h, w = depth_ir.shape
    v, u = np.nonzero(depth_ir > 0)
    z = depth_ir[v, u].astype(np.float64)
    x = (u - camera.cx) / camera.fx * z + t_c_ir[0]
    y = (v - camera.cy) / camera.fy * z + t_c_ir[1]
    z = z + t_c_ir[2]
    ahead = z > 1e-3
    x, y, z = x[ahead], y[ahead], z[ahead]
    uc = np.rint(camera.fx * x / z + camera.cx).astype(np.int64)
    vc = np.rint(camera.fy * y / z + camera.cy).astype(np.int64)
    inside = (uc >= 0) & (uc < w) & (vc >= 0) & (vc < h)
    zbuf = np.full(h * w, np.inf, dtype=np.float32)
    np.minimum.at(zbuf, vc[inside] * w + uc[inside], z[inside].astype(np.float32))
    out = zbuf.reshape(h, w)
    out[~np.isfinite(out)] = 0.0
    return fill_cracks(out)


def fill_cracks(depth: np.ndarray, tolerance: float = 0.03) -> np.ndarray:
    """Fill one-pixel holes whose two horizontal (or vertical) neighbours agree in depth.

    Args:
        depth: [H, W] metres, 0 = hole.
        tolerance: relative depth difference of the two neighbours that still counts as
            one surface (a real shadow or an edge has a larger one).

    Returns:
        [H, W] float32 depth with those cracks filled by the neighbours' mean.
    """
    out = depth.astype(np.float32, copy=True)
    for axis in (1, 0):
        a = np.roll(out, 1, axis=axis)
        b = np.roll(out, -1, axis=axis)
        crack = (out == 0) & (a > 0) & (b > 0) & (np.abs(a - b) < tolerance * np.minimum(a, b))
        if axis == 1:
            crack[:, [0, -1]] = False
        else:
            crack[[0, -1], :] = False
        out[crack] = 0.5 * (a[crack] + b[crack])
    return out


def motion_blur(color: np.ndarray, depth: np.ndarray, camera: Camera, T_mid: np.ndarray,
                T_open: np.ndarray, T_close: np.ndarray, max_samples: int = 24) -> np.ndarray:
    """Smear a sharp render along each pixel's image motion during the exposure.

    The scene point seen at each pixel (from the mid-exposure render and its depth) is
    projected at the shutter's opening and closing poses; the blurred pixel averages the
    sharp image at evenly spaced points along that path. A directional blur per pixel
    costs a few `cv2.remap` calls instead of one full render per sub-frame, and follows
    rotation and parallax alike (only occlusion changes during the exposure are lost).

    Args:
        color: [H, W, 3] sharp image (any dtype).
        depth: [H, W] its z-depth (m); pixels without depth are not moved.
        camera: intrinsics.
        T_mid: [4, 4] pose T_wc of the render.
        T_open: [4, 4] pose when the shutter opens.
        T_close: [4, 4] pose when it closes.
        max_samples: cap on the samples along the longest path.

    Returns:
        [H, W, 3] float32 blurred image, the same units as `color`.
    """
    h, w = depth.shape
    z = depth.astype(np.float32)
    valid = z > 0
    # Pixel rays with z = 1 split into a column and a row part: cheap broadcasting.
    rx = ((np.arange(w, dtype=np.float32) - camera.cx) / camera.fx)[None, :]
    ry = ((np.arange(h, dtype=np.float32) - camera.cy) / camera.fy)[:, None]
    ends = []
    for T in (T_open, T_close):
        rel = (np.linalg.inv(T) @ T_mid).astype(np.float32)   # mid camera -> that camera
        R, t = rel[:3, :3], rel[:3, 3]
        q = [z * (R[k, 0] * rx + R[k, 1] * ry + R[k, 2]) + t[k] for k in range(3)]
        qz = np.where(q[2] > 1e-3, q[2], np.float32(np.nan))
        ends.append((camera.fx * q[0] / qz, camera.fy * q[1] / qz))
    dx = ends[1][0] - ends[0][0]
    dy = ends[1][1] - ends[0][1]
    still = ~valid | ~np.isfinite(dx) | ~np.isfinite(dy)
    dx[still] = 0.0
    dy[still] = 0.0
    length = np.hypot(dx[::4, ::4], dy[::4, ::4])
    n = int(np.clip(np.ceil(np.percentile(length, 99)) + 1, 1, max_samples))
    src = color.astype(np.float32)
    if n <= 1:
        return src
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    acc = np.zeros_like(src)
    for alpha in np.linspace(-0.5, 0.5, n, dtype=np.float32):
        map_x = u + alpha * dx
        map_y = v + alpha * dy
        acc += cv2.remap(src, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return acc / np.float32(n)


def gain_curve(n_ticks: int, fps: float, sigma: float, step_rate: float,
               seed: int) -> np.ndarray:
    """Return the auto-exposure gain of each sensor tick: a smooth drift and a few steps.

    The drift is a smooth random curve in log gain (cubic spline through normal knots
    2 s apart, standard deviation `sigma`); steps (a light switched, a bright window
    entering the view) arrive as a Poisson process of `step_rate` per second, jump the
    log gain by +-0.1..0.25 and decay as the auto-exposure catches up (time constant
    1.5 s).

    Returns:
        [n_ticks] gain factors (1 = the render's brightness).
    """
    rng = np.random.default_rng([seed, 4242])
    log_gain = np.zeros(n_ticks)
    t = np.arange(n_ticks) / fps
    if sigma > 0:
        knots = np.arange(0.0, t[-1] + 4.0, 2.0) - 2.0
        log_gain += CubicSpline(knots, sigma * rng.standard_normal(len(knots)))(t)
    if step_rate > 0:
        n_steps = rng.poisson(step_rate * n_ticks / fps)
        for t0, size in zip(rng.uniform(0, n_ticks / fps, n_steps),
                            rng.choice([-1.0, 1.0], n_steps) * rng.uniform(0.1, 0.25, n_steps)):
            after = t >= t0
            log_gain[after] += size * np.exp(-(t[after] - t0) / 1.5)
    return np.exp(log_gain)


def kept_ticks(n_frames: int, drop_rate: float, seed: int) -> np.ndarray:
    """Return the sensor ticks of `n_frames` delivered frames when the driver drops some.

    A drop loses one to three consecutive frames (a USB hiccup rarely takes just one);
    `drop_rate` is the expected share of ticks lost.

    Returns:
        [n_frames] increasing tick numbers (frame k was captured at tick / fps).
    """
    if drop_rate <= 0:
        return np.arange(n_frames)
    rng = np.random.default_rng([seed, 777])
    start_rate = drop_rate / 2.0                 # bursts of 1..3 ticks: 2 on average
    ticks, tick = [], 0
    while len(ticks) < n_frames:
        if rng.random() < start_rate:
            tick += int(rng.integers(1, 4))
            continue
        ticks.append(tick)
        tick += 1
    return np.array(ticks)


def jittered_stamps(ticks: np.ndarray, fps: float, jitter: float, stamp0: float,
                    seed: int) -> np.ndarray:
    """Return the stamps a driver reports: tick time plus a bounded error.

    The error is uniform in [-jitter, jitter] seconds; below half a frame period the
    stamps stay in order.
    """
    stamps = stamp0 + ticks / fps
    if jitter > 0:
        stamps = stamps + np.random.default_rng([seed, 31337]).uniform(-jitter, jitter,
                                                                       len(ticks))
    return stamps

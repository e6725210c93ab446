"""Synthetic Atlanta-world RGB-D sequences: the embedded default dataset (DESIGN §5).

Renders textured rooms whose walls follow several non-orthogonal headings (the Atlanta
World assumption the paper builds on, §III) with exact z-depth and ground-truth poses,
at any resolution, with optional Kinect-like sensor noise. Frames are rendered lazily
and deterministically: frame i depends only on (config, i), so random access and
iteration give the same images.

The realistic-sensor mode (`realistic=True`, on by default in the `loop_room` scene)
adds a consumer RGB-D camera's defects, each its own config field (0 switches it off;
models in sensor_model.py): depth rendered from an IR camera `ir_baseline` beside the
colour camera and registered into colour with a slightly wrong extrinsic (shadow holes,
misregistration), flying pixels at depth edges, disparity quantisation, motion blur
from the camera's own motion during the exposure, auto-exposure gain drift and steps,
dropped frames and stamp jitter. `loop_room` also walks a looped trajectory that
circles the room every 15 s (LOOP_ROOM_FRAMES = 1800 frames: four laps).

Cost per 640x480 frame on one core (`mmdslam synth` prints the rate it reaches): an
exact atlanta_room render took 0.14 s on a lightly loaded core; loop_room (more boxes)
costs ~1.2x that and its realistic mode ~1.45x the exact loop_room (a second, depth-only
ray cast from the IR camera, the z-buffered registration, one remap per blur sample),
so 1800 frames take roughly 8 minutes; `--jobs N` renders in N processes.

Conventions: world frame z-up (metres); camera frame x right, y down, z forward; poses
are T_wc. The camera is `synthetic_camera`: fx = fy = 0.8 * width, principal point at
the image centre ((width - 1) / 2, (height - 1) / 2).
"""
from __future__ import annotations

import argparse
import functools
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from mmdslam_ros.camera import Camera
from mmdslam_ros.datasets import sensor_model
from mmdslam_ros.datasets.synthetic_scene import SCENE_NAMES, Scene, build_scene
from mmdslam_ros.frame import RGBDFrame
from mmdslam_ros.geometry import pose_to_tum
from mmdslam_ros.progress import is_terminal

SCENES = SCENE_NAMES
TUM_DEPTH_SCALE = 5000.0           # TUM RGB-D: depth PNG value / 5000 = metres
_STAMP0 = 1.0                      # first stamp (s); nonzero so ROS never reads it as unset
LOOP_ROOM_FRAMES = 1800            # loop_room's natural length: four laps of 15 s at 30 Hz
LOOP_PERIOD_S = 15.0               # one lap of the loop trajectory (s, at speed 1)
# Scenes whose realistic-sensor mode is on unless the config says otherwise.
REALISTIC_SCENES = ('loop_room',)


@dataclass(frozen=True)
class SyntheticConfig:
    """What to render: scene, resolution, length, seed, sensor noise and sensor defects.

    The realistic-sensor fields (ir_baseline .. depth_range) hold Kinect-v1-like values
    and act only when the realistic mode is on (`realistic`, or None for the scene's
    default: on for loop_room, off elsewhere); set one to 0 to switch that part off.
    """

    scene: str = 'atlanta_room'   # 'atlanta_room' | 'office_boxes' | 'lowtex_lines' | 'loop_room'
    width: int = 640              # image width (px)
    height: int = 480             # image height (px)
    n_frames: int = 300           # number of frames delivered (dropped ones not counted)
    fps: float = 30.0             # frame rate (Hz); stamps are i / fps after the first
    seed: int = 0                 # seeds textures, box layout, trajectory and noise
    depth_noise: float = 0.0      # depth sigma (m) at 1 m; grows with z^2
    depth_dropout: float = 0.0    # fraction of depth pixels set to 0 (invalid), in blobs/specks
    color_noise: float = 0.0      # colour noise sigma in 0..255 units
    speed: float = 1.0            # trajectory speed multiplier
    realistic: bool | None = None       # realistic-sensor mode; None = the scene's default
    ir_baseline: float = 0.025          # IR camera centre on the colour x axis (m); 0 = none
    registration_error: float = 0.002   # error (m) of the IR->colour offset used to register
    flying_pixels: float = 0.5          # share of depth-edge pixels reporting a mixed depth
    disparity_step: float = 0.125       # disparity resolution (px); 0 = exact depth
    projector_baseline: float = 0.075   # projector-IR baseline (m) of the disparity
    exposure: float = 0.5               # exposure time / frame period (motion blur); 0 = sharp
    gain_sigma: float = 0.06            # auto-exposure drift: std of the log gain
    gain_steps: float = 0.05            # auto-exposure steps per second
    drop_rate: float = 0.01             # share of sensor frames the driver drops
    stamp_jitter: float = 0.003         # bound (s) of the reported stamp's error
    depth_range: tuple = (0.4, 4.5)     # depth the sensor measures (m); outside -> 0

    def realistic_on(self) -> bool:
        """Return whether the realistic-sensor mode applies (explicit, else by scene)."""
        return self.scene in REALISTIC_SCENES if self.realistic is None else bool(self.realistic)


def scene_frames(scene: str) -> int:
    """Return a scene's natural length: LOOP_ROOM_FRAMES for loop_room, else 300."""
    return LOOP_ROOM_FRAMES if scene == 'loop_room' else SyntheticConfig.n_frames


def synthetic_camera(width: int, height: int) -> Camera:
    """Return the synthetic pinhole camera: fx = fy = 0.8 * width, centred principal point."""
    f = 0.8 * float(width)
    return Camera(f, f, (width - 1) / 2.0, (height - 1) / 2.0, int(width), int(height))


def noisy(config: SyntheticConfig) -> SyntheticConfig:
    """Return `config` with Kinect-like noise: 1.5 mm at 1 m (x z^2), 1% dropout, colour 2."""
    return replace(config, depth_noise=0.0015, depth_dropout=0.01, color_noise=2.0)


def _validate(config: SyntheticConfig) -> None:
    if config.scene not in SCENES:
        raise ValueError(f'unknown synthetic scene {config.scene!r}; choose one of {SCENES}')
    if config.width < 8 or config.height < 8:
        raise ValueError(f'image size {config.width}x{config.height} too small (min 8x8)')
    if config.n_frames < 1:
        raise ValueError(f'n_frames must be >= 1, got {config.n_frames}')
    if not config.fps > 0 or not np.isfinite(config.fps):
        raise ValueError(f'fps must be positive and finite, got {config.fps}')
    if not np.isfinite(config.speed):
        raise ValueError(f'speed must be finite, got {config.speed}')
    for name in ('depth_noise', 'color_noise'):
        value = getattr(config, name)
        if not (value >= 0 and np.isfinite(value)):
            raise ValueError(f'{name} must be >= 0 and finite, got {value}')
    if not 0.0 <= config.depth_dropout < 1.0:
        raise ValueError(f'depth_dropout must be in [0, 1), got {config.depth_dropout}')
    for name, hi in (('registration_error', 0.1), ('flying_pixels', 1.0),
                     ('disparity_step', 4.0), ('exposure', 1.0), ('gain_sigma', 1.0),
                     ('gain_steps', 10.0), ('drop_rate', 0.5)):
        value = getattr(config, name)
        if not 0.0 <= value <= hi:
            raise ValueError(f'{name} must be in [0, {hi}], got {value}')
    if not (np.isfinite(config.ir_baseline) and abs(config.ir_baseline) <= 0.5):
        raise ValueError(f'ir_baseline must be within +-0.5 m, got {config.ir_baseline}')
    if not config.projector_baseline > 0:
        raise ValueError(f'projector_baseline must be > 0, got {config.projector_baseline}')
    if not 0.0 <= config.stamp_jitter < 0.5 / config.fps:
        raise ValueError(f'stamp_jitter must be in [0, half a frame period = '
                         f'{0.5 / config.fps:.4f} s) so stamps stay in order, got '
                         f'{config.stamp_jitter}')
    lo, hi = config.depth_range
    if not 0.0 <= lo < hi:
        raise ValueError(f'depth_range must be (near, far) with 0 <= near < far, got '
                         f'{config.depth_range}')


# --- Trajectory ----------------------------------------------------------------------

def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# Camera looking along world +x with its y axis down (-z) and x axis right (-y).
_R_LEVEL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def camera_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Return R_wc [3, 3] of a camera heading `yaw` (about z), pitched up, rolled (rad)."""
    return _rot_z(yaw) @ _rot_y(-pitch) @ _R_LEVEL @ _rot_z(roll)


class _Sinusoids:
    """A seeded sum of sinusoids: sum_k a_k sin(2 pi f_k t + phase_k)."""

    def __init__(self, rng, amps, freqs):
        self.amps = np.asarray(amps, dtype=np.float64)
        self.freqs = np.asarray(freqs, dtype=np.float64) * rng.uniform(0.8, 1.25, len(amps))
        self.phases = rng.uniform(0, 2 * np.pi, len(amps))

    def __call__(self, t: np.ndarray) -> np.ndarray:
        arg = 2 * np.pi * self.freqs[None] * t[:, None] + self.phases[None]
        return np.sin(arg) @ self.amps


def hand_held_poses(times: np.ndarray, seed: int, speed: float = 1.0,
                    yaw0: float = 0.0) -> np.ndarray:
    """Return the hand-held trajectory's poses T_wc [N, 4, 4] at `times` (s)."""
    rng = np.random.default_rng([seed, 2024])
    t = np.asarray(times, dtype=np.float64) * speed
    n_frames = len(t)
    x = _Sinusoids(rng, [0.3, 0.1, 0.002], [0.09, 0.23, 3.1])
    y = _Sinusoids(rng, [0.3, 0.1, 0.002], [0.07, 0.19, 2.7])
    z = _Sinusoids(rng, [0.08, 0.03, 0.0015], [0.11, 0.3, 3.7])
    yaw = _Sinusoids(rng, [0.55, 0.15, 0.003], [0.06, 0.17, 2.9])
    pitch = _Sinusoids(rng, [0.1, 0.04, 0.003], [0.08, 0.21, 3.3])
    roll = _Sinusoids(rng, [0.04, 0.02, 0.002], [0.1, 0.25, 2.3])
    yaw_t = yaw0 + yaw(t)
    pitch_t = -0.08 + pitch(t)
    roll_t = roll(t)
    pos = np.stack([x(t), y(t), 1.4 + z(t)], axis=1)
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    for i in range(n_frames):
        poses[i, :3, :3] = camera_rotation(yaw_t[i], pitch_t[i], roll_t[i])
        poses[i, :3, 3] = pos[i]
    return poses


def loop_poses(times: np.ndarray, seed: int, speed: float = 1.0) -> np.ndarray:
    """Return poses T_wc [N, 4, 4] at `times` (s) of a walk that circles the room.

    The camera goes round a circle of 0.35..0.55 m radius about the room centre once
    every LOOP_PERIOD_S, looking outward (+-20 deg of wobble), so every lap sees every
    wall again from a slightly different place and angle: each lap closes a loop.
    Height, pitch and the radius drift between laps; 2-4 Hz terms imitate hand jitter.
    """
    rng = np.random.default_rng([seed, 4711])
    t = np.asarray(times, dtype=np.float64) * speed
    phi = 2 * np.pi * t / LOOP_PERIOD_S + rng.uniform(0, 2 * np.pi)
    radius = 0.45 + _Sinusoids(rng, [0.07, 0.02], [0.029, 0.11])(t)
    z = 1.4 + _Sinusoids(rng, [0.07, 0.03, 0.0015], [0.05, 0.23, 3.7])(t)
    wobble = _Sinusoids(rng, [0.25, 0.1, 0.003], [0.083, 0.21, 2.9])(t)
    pitch = -0.08 + _Sinusoids(rng, [0.08, 0.03, 0.003], [0.061, 0.19, 3.3])(t)
    roll = _Sinusoids(rng, [0.03, 0.015, 0.002], [0.07, 0.23, 2.3])(t)
    sway = _Sinusoids(rng, [0.002], [3.1])(t)
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    for i in range(len(t)):
        poses[i, :3, :3] = camera_rotation(phi[i] + wobble[i], pitch[i], roll[i])
        poses[i, :3, 3] = [radius[i] * np.cos(phi[i]) + sway[i],
                           radius[i] * np.sin(phi[i]) - sway[i], z[i]]
    return poses


# --- Rendering -----------------------------------------------------------------------

@functools.lru_cache(maxsize=4)
def _camera_rays(camera: Camera) -> np.ndarray:
    """Return per-pixel ray directions [H*W, 3] with camera-frame z = 1 (read-only).

    With z = 1 the ray parameter of a hit is its z-depth.
    """
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64),
                       np.arange(camera.height, dtype=np.float64))
    d_c = np.stack([(u.ravel() - camera.cx) / camera.fx, (v.ravel() - camera.cy) / camera.fy,
                    np.ones(u.size)], axis=1)
    d_c.flags.writeable = False
    return d_c


def render_view(scene: Scene, camera: Camera, T_wc: np.ndarray) -> tuple:
    """Ray-cast the scene from pose T_wc [4, 4].

    Returns:
        (color [H, W, 3] uint8 RGB, depth [H, W] float32 z-depth in metres, 0 where no hit).
    """
    h, w = camera.height, camera.width
    d_c = _camera_rays(camera)
    R, o = T_wc[:3, :3], T_wc[:3, 3]
    d_w = d_c @ R.T
    z, sid = scene.cast(o, d_w, _box_rays(scene, camera, T_wc))
    hit = np.isfinite(z)
    rgb = np.zeros((h * w, 3), dtype=np.float32)
    # Group pixels by surface with one sort instead of a mask per surface.
    order = np.argsort(np.where(hit, sid, -1), kind='stable')
    ids, starts = np.unique(sid[order], return_index=True)
    ends = np.r_[starts[1:], len(order)]
    for k, a, b in zip(ids, starts, ends):
        if k < 0:
            continue
        m = order[a:b]
        surf = scene.surfaces[k]
        d_m, z_m = d_w[m], z[m]
        s, t = surf.coords(o + z_m[:, None] * d_m)
        # Footprint of one pixel on the surface (m), widened by the grazing angle.
        ray_len = np.sqrt(np.einsum('ij,ij->i', d_m, d_m))
        cos = np.abs(d_m @ surf.normal) / ray_len
        fw = z_m * ray_len / camera.fx / np.maximum(cos, 0.15)
        # float32 is ample for centimetre-scale patterns and halves the memory traffic.
        rgb[m] = surf.texture.color(s.astype(np.float32), t.astype(np.float32),
                                    fw.astype(np.float32)) * np.float32(surf.shade)
    color = np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8).reshape(h, w, 3)
    depth = np.where(hit, z, 0.0).astype(np.float32).reshape(h, w)
    return color, depth


def render_depth(scene: Scene, camera: Camera, T_wc: np.ndarray) -> np.ndarray:
    """Ray-cast only the z-depth [H, W] float32 (m, 0 where no hit) from pose T_wc."""
    d_w = _camera_rays(camera) @ T_wc[:3, :3].T
    z, _ = scene.cast(T_wc[:3, 3], d_w, _box_rays(scene, camera, T_wc))
    return np.where(np.isfinite(z), z, 0.0).astype(np.float32).reshape(camera.height,
                                                                       camera.width)


def _box_rays(scene: Scene, camera: Camera, T_wc: np.ndarray) -> list:
    """Return, per box, the pixel indices inside its projected bounding rectangle.

    Boxes cover a small part of the image; testing only their rectangle makes the slab
    tests cheap. The box is clipped at a near plane first, so the rectangle is exact
    (conservative) even when the box reaches behind the camera.
    """
    R, o = T_wc[:3, :3], T_wc[:3, 3]
    w, h = camera.width, camera.height
    near = 1e-3
    out = []
    for box in scene.boxes:
        e_c = (box.edges() - o) @ R                                    # [12, 2, 3]
        za, zb = e_c[:, 0, 2], e_c[:, 1, 2]
        pts = [e_c[:, 0][za > near], e_c[:, 1][zb > near]]
        crosses = (za > near) != (zb > near)
        if crosses.any():
            f = (near - za[crosses]) / (zb[crosses] - za[crosses])
            pts.append(e_c[crosses, 0] + f[:, None] * (e_c[crosses, 1] - e_c[crosses, 0]))
        pts = np.concatenate(pts)
        if len(pts) == 0:
            out.append(np.zeros(0, dtype=np.int64))
            continue
        uv = camera.project(pts)
        u0 = max(int(np.floor(uv[:, 0].min())) - 1, 0)
        v0 = max(int(np.floor(uv[:, 1].min())) - 1, 0)
        u1 = min(int(np.ceil(uv[:, 0].max())) + 1, w - 1)
        v1 = min(int(np.ceil(uv[:, 1].max())) + 1, h - 1)
        if u0 > u1 or v0 > v1:
            out.append(np.zeros(0, dtype=np.int64))
            continue
        rows, cols = np.arange(v0, v1 + 1), np.arange(u0, u1 + 1)
        out.append((rows[:, None] * w + cols[None]).ravel())
    return out


def add_sensor_noise(color: np.ndarray, depth: np.ndarray, config: SyntheticConfig,
                     index: int) -> tuple:
    """Return (color, depth) with the config's noise, seeded from (seed, index).

    Depth gets Gaussian noise of sigma depth_noise * z^2; depth_dropout of the pixels
    become 0, half in blobs and half in isolated specks; colour gets Gaussian noise.
    """
    rng = np.random.default_rng([config.seed, index, 99])
    h, w = depth.shape
    depth = depth.copy()
    valid = depth > 0
    if config.depth_noise > 0:
        sigma = config.depth_noise * depth.astype(np.float64) ** 2
        noisy_depth = depth + sigma * rng.standard_normal(depth.shape)
        depth = np.where(valid, np.maximum(noisy_depth, 1e-3), 0.0).astype(np.float32)
    if config.depth_dropout > 0:
        half = 0.5 * config.depth_dropout
        coarse = rng.random((max(2, h // 24), max(2, w // 24))).astype(np.float32)
        field = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
        blobs = field >= np.quantile(field, 1.0 - half)
        specks = rng.random((h, w)) < half
        depth[blobs | specks] = 0.0
    if config.color_noise > 0:
        c = color.astype(np.float64) + config.color_noise * rng.standard_normal(color.shape)
        color = np.clip(c + 0.5, 0, 255).astype(np.uint8)
    return color, depth


class SyntheticSequence:
    """A lazy, deterministic, random-access synthetic RGB-D sequence."""

    def __init__(self, config: SyntheticConfig = SyntheticConfig()):
        """Build the scene and the trajectory of `config` (frames render on access).

        Raises:
            ValueError: on an invalid config (unknown scene, bad size, negative noise...).
        """
        _validate(config)
        self.config = config
        self.camera = synthetic_camera(config.width, config.height)
        self.scene = build_scene(config.scene, config.seed)
        self.realistic = config.realistic_on()
        c = config
        if self.realistic:
            # Frame i was captured at tick ticks[i] (ticks the driver dropped are gone).
            self.ticks = sensor_model.kept_ticks(c.n_frames, c.drop_rate, c.seed)
            self.stamps = sensor_model.jittered_stamps(self.ticks, c.fps, c.stamp_jitter,
                                                       _STAMP0, c.seed)
            self.gains = sensor_model.gain_curve(int(self.ticks[-1]) + 1, c.fps, c.gain_sigma,
                                                 c.gain_steps, c.seed)[self.ticks]
            error = np.random.default_rng([c.seed, 555]).standard_normal(3)
            self.ir_offset = np.array([c.ir_baseline, 0.0, 0.0])
            # The offset the registration believes in: the calibration is a little off.
            self.ir_offset_registered = (self.ir_offset + c.registration_error * error
                                         / np.linalg.norm(error))
        else:
            self.ticks = np.arange(c.n_frames)
            self.stamps = _STAMP0 + np.arange(c.n_frames) / c.fps
            self.gains = np.ones(c.n_frames)
        self.gt_poses = self.poses_at(self.ticks / c.fps)
        self.dominant_directions = self.scene.dominant_directions.copy()

    def poses_at(self, times) -> np.ndarray:
        """Return the true poses T_wc [N, 4, 4] at capture times (s after the first tick)."""
        c = self.config
        if c.scene == 'loop_room':
            return loop_poses(np.asarray(times, dtype=np.float64), c.seed, c.speed)
        return hand_held_poses(np.asarray(times, dtype=np.float64), c.seed, c.speed)

    def __len__(self) -> int:
        return self.config.n_frames

    def __getitem__(self, i: int) -> RGBDFrame:
        """Render frame i (negative indices count from the end)."""
        n = len(self)
        if not isinstance(i, (int, np.integer)):
            raise TypeError(f'frame index must be an integer, got {type(i).__name__}')
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f'frame {i} out of range for a sequence of {n} frames')
        i = int(i)
        color, depth = render_view(self.scene, self.camera, self.gt_poses[i])
        if self.realistic:
            color, depth = self._sensor_defects(i, color, depth)
        color, depth = add_sensor_noise(color, depth, self.config, i)
        return RGBDFrame(float(self.stamps[i]), color, depth, self.camera,
                         self.gt_poses[i].copy(), i)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def _sensor_defects(self, i: int, color: np.ndarray, depth: np.ndarray) -> tuple:
        """Turn frame i's exact render into what the realistic sensor delivers."""
        c, cam, T = self.config, self.camera, self.gt_poses[i]
        rng = np.random.default_rng([c.seed, i, 7])
        measured = depth
        if c.ir_baseline != 0:
            T_ir = T.copy()
            T_ir[:3, 3] = T[:3, 3] + T[:3, :3] @ self.ir_offset
            measured = render_depth(self.scene, cam, T_ir)
        if c.disparity_step > 0:
            measured = sensor_model.quantise_disparity(measured, cam.fx, c.projector_baseline,
                                                       c.disparity_step)
        if c.flying_pixels > 0:
            measured = sensor_model.add_flying_pixels(measured, c.flying_pixels, rng)
        if c.ir_baseline != 0:
            measured = sensor_model.register_depth(measured, cam, self.ir_offset_registered)
        near, far = c.depth_range
        measured = np.where((measured >= near) & (measured <= far), measured,
                            0.0).astype(np.float32)
        image = color.astype(np.float32)
        if c.exposure > 0:
            t = self.ticks[i] / c.fps
            half = 0.5 * c.exposure / c.fps
            T_open, T_close = self.poses_at([t - half, t + half])
            image = sensor_model.motion_blur(color, depth, cam, T, T_open, T_close)
        if self.gains[i] != 1.0:
            image = image * np.float32(self.gains[i])
        return np.clip(image + 0.5, 0, 255).astype(np.uint8), measured

    def line_segments_world(self, include_painted: bool = False) -> np.ndarray:
        """Return ground-truth 3D edges [M, 2, 3] (world, metres).

        Room corners, wall-floor and wall-ceiling edges and box edges; with
        `include_painted`, also the outlines of doors, windows and posters on the walls.
        """
        segs = self.scene.structural_edges()
        if include_painted:
            segs = np.concatenate([segs, self.scene.painted_edges()], axis=0)
        return segs


# --- TUM RGB-D export ----------------------------------------------------------------

def _tum_header(kind: str, name: str, columns: str) -> str:
    return f'# {kind}\n# file: \'{name}\'\n# {columns}\n'


def write_tum_folder(seq: SyntheticSequence, out_dir, progress: bool = True,
                     jobs: int = 1) -> Path:
    """Write `seq` in the TUM RGB-D layout and return the folder.

    Layout: rgb/<stamp>.png, depth/<stamp>.png (uint16, metres x 5000, 0 = invalid),
    rgb.txt, depth.txt, groundtruth.txt (TUM '# ' headers), and camera.yaml with
    fx fy cx cy width height.

    Args:
        seq: the sequence.
        out_dir: the folder to write.
        progress: show a tqdm bar.
        jobs: render in this many worker processes (frames are independent; each
            worker rebuilds the sequence from its config, so the files are the same).
    """
    out = Path(out_dir)
    (out / 'rgb').mkdir(parents=True, exist_ok=True)
    (out / 'depth').mkdir(parents=True, exist_ok=True)
    name = f'synthetic_{seq.config.scene}_seed{seq.config.seed}'
    rgb_lines = [_tum_header('color images', name, 'timestamp filename')]
    depth_lines = [_tum_header('depth maps', name, 'timestamp filename')]
    gt_lines = [_tum_header('ground truth trajectory', name, 'timestamp tx ty tz qx qy qz qw')]
    bar = None
    if progress and is_terminal(sys.stderr):     # a bar only where it redraws in place
        try:
            from tqdm import tqdm
            bar = tqdm(total=len(seq), desc='synth', unit='frame')
        except ImportError:
            pass
    chunks = [range(a, min(a + 8, len(seq))) for a in range(0, len(seq), 8)]
    if jobs <= 1:
        results = (_write_frames(seq, out, chunk) for chunk in chunks)
        pool = None
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        pool = ProcessPoolExecutor(int(jobs), mp_context=multiprocessing.get_context('spawn'))
        results = pool.map(_write_frames_worker, [(seq.config, str(out), c) for c in chunks])
    try:
        for lines in results:
            for rgb, depth, gt in lines:
                rgb_lines.append(rgb)
                depth_lines.append(depth)
                gt_lines.append(gt)
            if bar is not None:
                bar.update(len(lines))
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
        if bar is not None:
            bar.close()
    (out / 'rgb.txt').write_text(''.join(rgb_lines))
    (out / 'depth.txt').write_text(''.join(depth_lines))
    (out / 'groundtruth.txt').write_text(''.join(gt_lines))
    cam = seq.camera
    (out / 'camera.yaml').write_text(
        f'# synthetic pinhole camera of {name} (no distortion)\n'
        f'fx: {cam.fx!r}\nfy: {cam.fy!r}\ncx: {cam.cx!r}\ncy: {cam.cy!r}\n'
        f'width: {cam.width}\nheight: {cam.height}\n')
    return out


_WORKER_SEQUENCES: dict = {}


def _write_frames_worker(job) -> list:
    """Render and write one chunk of frames in a worker process (see write_tum_folder)."""
    config, out, indices = job
    if config not in _WORKER_SEQUENCES:
        _WORKER_SEQUENCES.clear()
        _WORKER_SEQUENCES[config] = SyntheticSequence(config)
    return _write_frames(_WORKER_SEQUENCES[config], Path(out), indices)


def _write_frames(seq: SyntheticSequence, out: Path, indices) -> list:
    """Write frames `indices` as PNGs under `out`; return their (rgb, depth, gt) lines."""
    max_depth = 65535 / TUM_DEPTH_SCALE
    lines = []
    for i in indices:
        frame = seq[i]
        stamp = f'{frame.stamp:.6f}'
        bgr = cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR)
        depth = frame.depth
        too_far = depth > max_depth
        if too_far.any():
            print(f'synth: frame {frame.index}: {int(too_far.sum())} depth pixels beyond '
                  f'{max_depth:.2f} m set to 0 (16-bit TUM limit)', file=sys.stderr)
        d16 = np.where(too_far, 0, np.round(depth * TUM_DEPTH_SCALE)).astype(np.uint16)
        if not cv2.imwrite(str(out / 'rgb' / f'{stamp}.png'), bgr) or not cv2.imwrite(
                str(out / 'depth' / f'{stamp}.png'), d16):
            raise OSError(f'cannot write frame {frame.index} images under {out}')
        tum = pose_to_tum(frame.gt_pose)
        lines.append((f'{stamp} rgb/{stamp}.png\n', f'{stamp} depth/{stamp}.png\n',
                      stamp + ' ' + ' '.join(f'{x:.9f}' for x in tum) + '\n'))
    return lines


# --- `mmdslam synth` -----------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the `mmdslam synth` arguments to `parser`."""
    d = SyntheticConfig()
    parser.add_argument('out_dir', help='output folder (TUM RGB-D layout)')
    parser.add_argument('--scene', default=d.scene, choices=SCENES, help='scene to render')
    parser.add_argument('--frames', type=int, default=None,
                        help=f'number of frames (default {d.n_frames}; loop_room '
                        f'{LOOP_ROOM_FRAMES}, four laps)')
    parser.add_argument('--width', type=int, default=d.width, help='image width (px)')
    parser.add_argument('--height', type=int, default=d.height, help='image height (px)')
    parser.add_argument('--fps', type=float, default=d.fps, help='frame rate (Hz)')
    parser.add_argument('--speed', type=float, default=d.speed, help='trajectory speed factor')
    parser.add_argument('--noise', action='store_true',
                        help='Kinect-like sensor noise (depth z^2 noise, dropout, colour)')
    parser.add_argument('--realistic', action=argparse.BooleanOptionalAction, default=None,
                        help='realistic-sensor mode (offset IR depth, flying pixels, disparity '
                        'steps, motion blur, auto-exposure, dropped frames, stamp jitter); '
                        'default: on for loop_room only')
    parser.add_argument('--seed', type=int, default=d.seed, help='random seed')
    parser.add_argument('--jobs', type=int, default=1,
                        help='render in N worker processes (same files, N times faster on '
                        'N free cores)')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def run(args: argparse.Namespace) -> int:
    """Write the synthetic sequence and print the generation rate."""
    frames = scene_frames(args.scene) if args.frames is None else args.frames
    config = SyntheticConfig(scene=args.scene, width=args.width, height=args.height,
                             n_frames=frames, fps=args.fps, seed=args.seed,
                             speed=args.speed, realistic=args.realistic)
    if args.noise:
        config = noisy(config)
    try:
        seq = SyntheticSequence(config)
    except ValueError as exc:
        print(f'mmdslam synth: {exc}', file=sys.stderr)
        return 2
    start = time.perf_counter()
    try:
        out = write_tum_folder(seq, args.out_dir, progress=not args.no_progress,
                               jobs=args.jobs)
    except OSError as exc:
        print(f'mmdslam synth: {exc}', file=sys.stderr)
        return 1
    elapsed = time.perf_counter() - start
    dropped = int(seq.ticks[-1]) + 1 - len(seq)
    mode = f'realistic sensor, {dropped} frames dropped' if seq.realistic else 'exact sensor'
    print(f'wrote {len(seq)} frames ({config.width}x{config.height}, scene {config.scene}, '
          f'{mode}) to {out} in {elapsed:.1f} s: {len(seq) / elapsed:.2f} frames/s')
    return 0

"""The mapper core: keyframes in, Multi-Meta Gaussian map trained and rendered (§III-B).

Each training iteration samples one keyframe from a window of the most recent ones plus a
few random older ones, renders it at a level of its image pyramid (`schedule.pyramid_level`:
coarse first, the finest level, `train_scale`, only for a share of the iterations), applies
the loss of eq. 19 and lets the evolution strategy (Multi-Meta or plain 3DGS) edit the
Gaussians. `train_for` trains against a wall-clock budget per keyframe
(`schedule.TrainBudget`), so a live mapper never falls more than `max_lag_keyframes`
behind the tracker.

Real sensors: depth is registered to the colour camera when the two are not
(`registration`, estimated from the first keyframes), depth next to depth edges is left
out of the depth loss (mixed and flying pixels), and each keyframe has an affine
exposure term (gain and bias per channel) so exposure changes between frames do not
end up in the map's colours. The map's number of Gaussians is capped (`max_gaussians`):
new seeds make room by pruning the least opaque Gaussians.

Thread-safety: `add_keyframe` and `update_poses` only queue their input under a small
lock and return at once (the node calls them from ROS callbacks); the queue is applied
between iterations by the thread running `train`, which holds the model lock for each
step; `render`, `stats` and `save_ply` take the model lock too.
"""
from __future__ import annotations

import resource
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from mmdslam_ros import registration
from mmdslam_ros.camera import Camera
from mmdslam_ros.geometry import rotation_angle_deg, se3_inverse
from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.mapping import atlanta, init, ply, schedule
from mmdslam_ros.mapping.config import MapperConfig
from mmdslam_ros.mapping.evolution import align_axis_quats, classify, strategy_from_config
from mmdslam_ros.mapping.gaussians import LINE, STABLE, SURFACE, GaussianModel
from mmdslam_ros.mapping.losses import (
    direction_loss,
    l1_color,
    l1_depth,
    reference_directions,
    shape_loss,
    total_loss,
)
from mmdslam_ros.mapping.rasterizer import render as rasterize

COLOR_MODEL_TAG = 'mmdslam_color_model'   # PLY header comment: the map's colour camera
EXPOSURE_TAG = 'mmdslam_exposure'         # PLY header comment: one keyframe's stamp, exposure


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


def mask_depth_edges(depth: np.ndarray, rel: float) -> np.ndarray:
    """Return depth with pixels next to a relative depth jump above `rel` set to 0.

    At a depth edge a real sensor returns mixed or flying pixels, and a colour/depth
    registration error is largest there, so the depth loss should not trust them.
    """
    if rel <= 0:
        return depth
    d = depth.astype(np.float32)
    valid = d > 0
    big = np.where(valid, d, 0.0)
    small = np.where(valid, d, np.inf)
    kernel = np.ones((3, 3), np.uint8)
    hi = cv2.dilate(big, kernel)
    lo = cv2.erode(small, kernel)
    edge = valid & (hi - lo > rel * d)
    return np.where(edge, 0.0, d).astype(np.float32)


def peak_rss_mb() -> float:
    """Return this process's peak resident set size in MiB (Linux: ru_maxrss is KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def resolve_device(name: str | None) -> torch.device:
    """Return the torch device for 'auto' | 'cpu' | 'cuda' (or a torch device string)."""
    if name in (None, 'auto'):
        return torch.device('cuda' if torch.cuda.is_available() else 'cpu')
    if str(name).startswith('cuda') and not torch.cuda.is_available():
        raise ValueError(f'device {name!r} requested but CUDA is not available')
    return torch.device(name)


def check_keyframe(kf: Keyframe) -> np.ndarray:
    """Validate a keyframe; return its depth with NaN / inf / negative set to 0 (warned).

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


class Mapper:
    """Multi-Meta Gaussian Splatting mapper (CPU or CUDA)."""

    def __init__(self, config: MapperConfig = MapperConfig(), device: str | None = None):
        self.config = config
        self.device = resolve_device(device or config.device)
        torch.manual_seed(config.seed)
        self._rng = np.random.default_rng(config.seed)
        self.model = GaussianModel(config.sh_degree, self.device)
        self.strategy = strategy_from_config(config)
        self.strategy_state = self.strategy.initialize_state(1.0)
        self._make_optimizer(1.0)
        self.views: dict[int, TrainView] = {}
        self._segments: dict[int, np.ndarray] = {}   # line id -> [2, 3]
        self._anon_segments: list[np.ndarray] = []  # lines without ids
        self.atlanta_frame: atlanta.AtlantaFrame | None = None
        self._dir_cache: tuple | None = None
        self._pending: list[tuple[str, object]] = []
        self._pending_lock = threading.Lock()
        self._lock = threading.RLock()
        self.iteration = 0
        self._train_time = 0.0
        self._last: dict = {}
        self.scene_extent = 1.0
        self.budget = schedule.TrainBudget(config.keyframe_budget_s, config.max_lag_keyframes)
        self.color_model = registration.ColorModel()
        self._alignment: registration.EdgeAlignment | None = None   # made at the first kf
        self._raw: dict[int, tuple] = {}     # views to register again while estimating
        self.level_iterations = [0] * max(1, config.pyramid_levels)
        self.n_cap_pruned = 0
        self.n_refit_keyframes = 0     # keyframes whose correction re-owed their budget
        # True: every training step draws from all keyframes alike, not the recent window.
        # Live, the window follows the camera (recent keyframes plus a few random older
        # ones); once no new keyframes come (the sequence ended, the robot stopped), the
        # early keyframes are the least trained, and training all alike raises the map's
        # PSNR over the whole sequence (README, the 7-Scenes run). The mapper node's
        # parameter of the same name sets it.
        self.refine_all_keyframes = False
        # Keyframe exposures read from a PLY (a map loaded without its keyframes).
        self._loaded_exposures: tuple[np.ndarray, np.ndarray] | None = None

    # ----- input --------------------------------------------------------------------
    def add_keyframe(self, kf: Keyframe) -> None:
        """Queue a keyframe; it is validated now and added before the next iteration."""
        depth = check_keyframe(kf)
        with self._pending_lock:
            self._pending.append(('keyframe', (kf, depth)))

    def update_poses(self, poses: dict[int, np.ndarray]) -> None:
        """Queue corrected T_wc [4, 4] of keyframes by id (after bundle adjustment)."""
        clean = {}
        for kid, T in poses.items():
            T = np.asarray(T, dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise ValueError(f'pose of keyframe {kid} must be a finite 4x4 matrix')
            clean[int(kid)] = T
        with self._pending_lock:
            self._pending.append(('poses', clean))

    def apply_pending(self) -> int:
        """Apply queued keyframes and pose updates now; return how many items were applied."""
        with self._pending_lock:
            items, self._pending = self._pending, []
        if not items:
            return 0
        t0 = time.perf_counter()
        with self._lock:
            for kind, item in items:
                if kind == 'keyframe':
                    self._insert_keyframe(*item)
                    self.budget.add_keyframe()
                else:
                    self._move_keyframes(item)
        # Adding a keyframe is mapping time too: it counts against the budget.
        self.budget.spend(time.perf_counter() - t0)
        return len(items)

    def _move_keyframes(self, poses: dict[int, np.ndarray]) -> None:
        """Set corrected keyframe poses; each keyframe's Gaussians move rigidly with it.

        A Gaussian belongs to the keyframe that seeded it (its `anchor`), so after a loop
        closure or global BA the map follows the corrected trajectory at once instead of
        being trained, slowly and blurrily, from the old place to the new one.
        """
        deltas, refit = {}, 0
        for kid, T in poses.items():
            view = self.views.get(kid)
            if view is None:
                continue
            old, view.T_wc = view.T_wc, T
            delta = T @ se3_inverse(old)
            if np.abs(delta - np.eye(4)).max() > 1e-9:
                deltas[kid] = torch.as_tensor(delta, dtype=torch.float32)
            refit += bool(np.linalg.norm(T[:3, 3] - old[:3, 3]) > self.config.refit_move_m
                          or rotation_angle_deg(delta[:3, :3])[0] > self.config.refit_move_deg)
        if self.model.transform_anchored(deltas):
            self._dir_cache = None
        if refit:
            self.budget.grant(refit)
            self.n_refit_keyframes += refit

    def _insert_keyframe(self, kf: Keyframe, depth: np.ndarray) -> None:
        cfg = self.config
        if cfg.register_color:
            self._update_registration(kf, depth)
        camera, depth_c = self._sensor_to_color(kf.color, depth, kf.camera)
        T = np.asarray(kf.T_wc, dtype=np.float64)
        cam_i, color_i, depth_i = self._resize(kf.color, depth_c, camera, cfg.init_scale)
        alpha = None
        if len(self.model) > 0:
            alpha = self._render(cam_i, T).alpha.detach().cpu().numpy()
        seeds = [init.depth_seeds(color_i, depth_i, cam_i, T, cfg.init_stride, alpha,
                                  cfg.init_alpha, self._rng)]
        if len(kf.points_w):
            seeds.append(init.point_seeds(kf.points_w, kf.point_colors, cam_i, T,
                                          cfg.init_stride, alpha, cfg.init_alpha))
        seed = self._within_cap(init.merge_seeds(*seeds))
        if seed['means'].shape[0]:
            self.model.append(self._seed_rows(seed, depth_i, cam_i, T, kf.id))
        if cfg.use_multimeta and cfg.init_lines and len(kf.lines_w):
            self._seed_lines(kf.lines_w, color_i, depth_i, cam_i, T, alpha, kf.id)
        exposure = opt = None
        if cfg.exposure and self.views:
            # The first keyframe keeps gain 1 and bias 0: it fixes the map's colour scale.
            exposure = torch.zeros(2, 3, device=self.device, requires_grad=True)
            opt = torch.optim.Adam([exposure], lr=cfg.lr_exposure)
        view = TrainView(kf.id, camera, T, None, None, exposure=exposure, exposure_opt=opt,
                         stamp=float(kf.stamp))
        self._set_pyramid(view, kf.color, depth_c, camera)
        self.views[kf.id] = view
        if self._alignment is not None:
            self._raw[kf.id] = (kf.color, depth, kf.camera)
        self._add_lines(kf, depth)
        self._update_extent()

    def _sensor_to_color(self, color: np.ndarray, depth: np.ndarray, camera: Camera):
        """Return (colour camera, depth registered to it, depth edges masked)."""
        if self.config.register_color:
            depth = registration.register_depth(depth, self.color_model, camera)
            camera = self.color_model.color_camera(camera)
        return camera, mask_depth_edges(depth, self.config.depth_edge_rel)

    def _set_pyramid(self, view: TrainView, color: np.ndarray, depth: np.ndarray,
                     camera: Camera) -> None:
        levels = []
        for sc in schedule.pyramid_scales(self.config.train_scale, self.config.pyramid_levels):
            cam_l, color_l, depth_l = self._resize(color, depth, camera, sc)
            # Stored compactly (uint8 colour, float16 depth: ~2 MB per 640x480 keyframe
            # instead of ~6.5); `_step` converts the level it trains on.
            color_u8 = np.clip(color_l * 255.0 + 0.5, 0, 255).astype(np.uint8)
            levels.append((cam_l, torch.from_numpy(color_u8).to(self.device),
                           torch.from_numpy(depth_l.astype(np.float16)).to(self.device)))
        valid = depth[depth > 0]
        view.pyramid = levels
        view.camera, view.color, view.depth = levels[0]
        view.median_depth = float(np.median(valid)) if valid.size else 0.0

    def _update_registration(self, kf: Keyframe, depth: np.ndarray) -> None:
        """Add a keyframe to the colour<->depth estimate (first `register_keyframes` only).

        Views added before the estimate changed are registered again with the new one;
        after `register_keyframes` keyframes the estimate is frozen.
        """
        if self._alignment is None:
            if self.views:
                return                    # frozen
            self._alignment = registration.EdgeAlignment(kf.camera)
        if not self._alignment.add(kf.color, depth):
            return
        model = self._alignment.model()
        if model != self.color_model:
            self.color_model = model
            for vid, (color, raw, cam) in self._raw.items():
                cam_c, depth_c = self._sensor_to_color(color, raw, cam)
                self._set_pyramid(self.views[vid], color, depth_c, cam_c)
        if self._alignment.pairs >= self.config.register_keyframes:
            self._alignment = None
            self._raw.clear()

    @staticmethod
    def _resize(color: np.ndarray, depth: np.ndarray, camera: Camera, scale: float):
        """Return (camera, colour [h, w, 3] float in [0, 1], depth [h, w]) at `scale`."""
        w = max(1, int(round(camera.width * scale)))
        h = max(1, int(round(camera.height * scale)))
        if (w, h) == (camera.width, camera.height):
            return camera, color.astype(np.float32) / 255.0, depth.astype(np.float32)
        color_s = cv2.resize(color, (w, h), interpolation=cv2.INTER_AREA)
        # Nearest keeps depth edges sharp (no mixed foreground/background depths).
        depth_s = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        return camera.resized(w, h), color_s.astype(np.float32) / 255.0, depth_s

    def _within_cap(self, seed: dict) -> dict:
        """Return the seeds, after pruning the least opaque Gaussians to make room for them.

        The cap bounds memory on long runs; a new keyframe's area still gets its seeds.
        Only when the seeds alone exceed the cap is a random subset of them kept.
        """
        cap = self.config.max_gaussians
        n = seed['means'].shape[0]
        excess = len(self.model) + n - cap
        if excess > 0 and len(self.model) > 0:
            k = min(excess, len(self.model))
            with torch.no_grad():
                order = torch.argsort(self.model.opacities())
            mask = torch.zeros(len(self.model), dtype=torch.bool, device=self.device)
            mask[order[:k]] = True
            self.model.remove(mask)
            self.n_cap_pruned += k
            self._dir_cache = None
        room = max(cap - len(self.model), 0)
        if n <= room:
            return seed
        pick = self._rng.choice(n, room, replace=False)
        return {k: v[pick] for k, v in seed.items()}

    def _seed_rows(self, seed: dict, depth: np.ndarray, cam: Camera, T_wc: np.ndarray,
                   anchor: int) -> dict:
        """Build Weak Gaussian rows from seeds; with MMGE, planar ones start as flat discs.

        Plain 3DGS seeds isotropic spheres. With MMGE on (and `init_discs`), seeds on
        planar depth get the depth normal as their thin axis, so surfaces start as
        surfaces; they are still Weak, typed by `classify` of their initial scales like
        any other Weak Gaussian, and must keep that type through the TSS classifications
        to be promoted (§III-B2).
        """
        cfg, dev = self.config, self.device
        scales = np.asarray(seed['scales'], np.float64)
        quats = types = None
        if cfg.use_multimeta and cfg.init_discs:
            normals_c, planar = init.depth_normal_map(depth, cam, max(1, cfg.init_stride // 2))
            normals, ok = init.seed_normals(seed['means'], normals_c, planar, cam, T_wc)
            scales = init.flat_disc_scales(scales, ok, cfg.init_flatness)
            n_t = torch.as_tensor(normals, dtype=torch.float32, device=dev)
            n_t[~torch.as_tensor(ok, device=dev)] = torch.tensor([1.0, 0, 0], device=dev)
            quats = align_axis_quats(n_t)
            types = classify(torch.as_tensor(scales, dtype=torch.float32, device=dev),
                             cfg.line_ratio, cfg.surface_ratio)
        return GaussianModel.new_rows(
            torch.as_tensor(seed['means'], dtype=torch.float32, device=dev),
            torch.as_tensor(scales, dtype=torch.float32, device=dev),
            torch.as_tensor(seed['colors'], dtype=torch.float32, device=dev),
            opacity=0.5, quats=quats, sh_degree=cfg.sh_degree, types=types, anchor=anchor)

    def _seed_lines(self, lines_w, color_f, depth_s, cam, T, alpha, anchor: int) -> None:
        """MMGE: thin Weak line Gaussians along the keyframe's visible, uncovered 3D lines."""
        cfg, dev = self.config, self.device
        seed = self._within_cap(init.line_seeds(lines_w, color_f, depth_s, cam, T,
                                                cfg.init_stride, alpha, cfg.init_alpha,
                                                cfg.init_line_thin))
        if seed['means'].shape[0] == 0:
            return
        t = {k: torch.as_tensor(v, dtype=torch.float32, device=dev) for k, v in seed.items()}
        types = torch.full((t['means'].shape[0],), LINE, dtype=torch.int64, device=dev)
        self.model.append(GaussianModel.new_rows(
            t['means'], t['scales'], t['colors'], opacity=0.5,
            quats=align_axis_quats(t['dirs']), sh_degree=cfg.sh_degree, types=types,
            anchor=anchor))

    def _add_lines(self, kf: Keyframe, depth: np.ndarray) -> None:
        lines = np.asarray(kf.lines_w, dtype=np.float64).reshape(-1, 2, 3)
        ids = np.asarray(kf.line_ids).reshape(-1)
        ok = np.all(np.isfinite(lines.reshape(-1, 6)), axis=1)
        if len(ids) == len(lines):
            for i, seg in zip(ids[ok], lines[ok]):
                self._segments[int(i)] = seg
        else:
            self._anon_segments.extend(lines[ok])
        segs = self.segments()
        frame = atlanta.estimate_from_lines(segs) if len(segs) else None
        if frame is None:
            frame = atlanta.estimate_from_normals(
                atlanta.depth_normals(depth, kf.camera, kf.T_wc, stride=8))
        if frame is not None:
            self.atlanta_frame = frame
        self._dir_cache = None

    def segments(self) -> np.ndarray:
        """Return all known 3D line segments [M, 2, 3]."""
        segs = list(self._segments.values()) + self._anon_segments
        return np.array(segs).reshape(-1, 2, 3)

    def _update_extent(self) -> None:
        centres = np.array([v.T_wc[:3, 3] for v in self.views.values()])
        radius = 1.1 * np.linalg.norm(centres - centres.mean(0), axis=1).max()
        depths = [v.median_depth for v in self.views.values() if v.median_depth > 0]
        # Small hand-held baselines give a tiny camera radius; the scene depth is a
        # better size for the densification thresholds then.
        self.scene_extent = float(max(radius, np.median(depths) if depths else 1.0, 1e-3))
        self.strategy_state['scene_extent'] = self.scene_extent
        lr = self.config.lr_means * self.scene_extent
        for g in self.model.optimizer.param_groups:
            if g['name'] == 'means':
                g['lr'] = lr

    def _make_optimizer(self, extent: float) -> None:
        c = self.config
        self.model.create_optimizer({
            'means': c.lr_means * extent, 'quats': c.lr_quats, 'log_scales': c.lr_scales,
            'opacity_logits': c.lr_opacity, 'sh_dc': c.lr_sh_dc, 'sh_rest': c.lr_sh_rest})

    # ----- training -----------------------------------------------------------------
    def color_camera(self, camera: Camera) -> Camera:
        """Return the colour camera the map is trained in for a sensor camera (registration)."""
        return self.color_model.color_camera(camera) if self.config.register_color else camera

    def _render(self, camera: Camera, T_wc: np.ndarray, scales: torch.Tensor | None = None):
        m = self.model
        bg = torch.full((3,), float(self.config.background), device=self.device)
        scales = m.effective_scales() if scales is None else scales
        return rasterize(m.means, m.params['quats'], scales, m.opacities(),
                         m.render_colors(), camera, T_wc,
                         sh_degree=None if m.sh_degree == 0 else m.sh_degree,
                         background=bg, backend=self.config.backend)

    def _window(self) -> list[int]:
        ids = list(self.views)
        if self.refine_all_keyframes:
            return ids
        recent = ids[-self.config.window_size:]
        old = ids[:-self.config.window_size]
        if old and self.config.n_random_old > 0:
            k = min(len(old), self.config.n_random_old)
            recent = recent + [old[i] for i in self._rng.choice(len(old), k, replace=False)]
        return recent

    def train(self, iterations: int) -> dict:
        """Run `iterations` training steps (applying queued input between them).

        Returns:
            The last step's losses and the stats (see `stats`).
        """
        for _ in range(int(iterations)):
            self.apply_pending()
            if not self._one_step():
                break
        return {**self._last, **self.stats()}

    def train_for(self, max_s: float, idle: bool = False) -> int:
        """Train for up to `max_s` seconds of wall clock, spending the keyframe budget.

        Stops early when nothing is owed (`keyframe_budget_s` per keyframe, see
        `schedule.TrainBudget`) unless `idle`: then it trains on for the whole `max_s`
        (free time, e.g. while the tracker waits for frames). At least one step runs if
        anything is owed or `idle`.

        Returns:
            The number of iterations run.
        """
        end = time.perf_counter() + float(max_s)
        n = 0
        while True:
            self.apply_pending()
            if not idle and self.budget.done():
                break
            if n > 0 and time.perf_counter() >= end:
                break
            if not self._one_step():
                break
            n += 1
        return n

    def budget_done(self) -> bool:
        """Return True when the training time owed to the keyframes so far is spent.

        Queued input counts as owed: a keyframe grants training, and so does a pose
        correction that moves keyframes (`update_poses`).
        """
        with self._pending_lock:
            pending = bool(self._pending)
        return not pending and self.budget.done()

    def _one_step(self) -> bool:
        """Run one training step on a view of the window; False when there is nothing to train."""
        if not self.views or len(self.model) == 0:
            return False
        with self._lock:
            t0 = time.perf_counter()
            window = self._window()
            self._step(self.views[window[int(self._rng.integers(len(window)))]])
            dt = time.perf_counter() - t0
            self._train_time += dt
            self.budget.spend(dt)
        return True

    def _step(self, view: TrainView) -> None:
        cfg = self.config
        m = self.model
        self.iteration += 1
        level = schedule.pyramid_level(view.trained, len(view.pyramid), cfg.pyramid_warmup,
                                       cfg.pyramid_fine_share, self._rng)
        view.trained += 1
        self.level_iterations[level] += 1
        camera, color, depth = view.pyramid[level]
        color = color.to(torch.float32) / 255.0
        depth = depth.to(torch.float32)
        out = self._render(camera, view.T_wc)
        self.strategy.step_pre_backward(m, out, self.strategy_state, self.iteration)
        pred = out.color
        if view.exposure is not None:
            pred = apply_exposure(pred, view.exposure)
        l_rgb = l1_color(pred, color)
        l_depth = l1_depth(out.depth, depth)
        zero = out.color.sum() * 0
        l_shape, l_dir = zero, zero
        if cfg.use_structural_losses and cfg.use_multimeta:
            # Only the Gaussians this view sees, as for the photometric terms: one that is
            # out of view would get the structural gradient alone, and Adam, which
            # normalises each parameter's step, would reshape and turn it at the full
            # learning rate with nothing holding it to the images.
            vis = (out.radii.reshape(-1) > 0 if cfg.structural_visible_only
                   else torch.ones(len(m), dtype=torch.bool, device=self.device))
            # A term whose weight is 0 is neither computed nor back-propagated.
            if cfg.lambda_shape:
                l_shape = shape_loss(m.effective_scales(vis), m.types[vis])
            if cfg.lambda_dir:
                l_dir = self._direction_loss(vis)
        loss = total_loss(l_rgb, l_depth, l_shape, l_dir, cfg.lambda_depth, cfg.lambda_shape,
                          cfg.lambda_dir)
        loss.backward()
        m.optimizer.step()
        m.optimizer.zero_grad(set_to_none=True)
        if view.exposure_opt is not None:
            view.exposure_opt.step()
            view.exposure_opt.zero_grad(set_to_none=True)
        self.strategy.step_post_backward(m, out, self.strategy_state, self.iteration)
        self._last = {k: float(v.detach()) for k, v in (
            ('loss', loss), ('l_rgb', l_rgb), ('l_depth', l_depth), ('l_shape', l_shape),
            ('l_dir', l_dir))}

    def _direction_loss(self, visible: torch.Tensor) -> torch.Tensor:
        """L_dir of eq. 18 over line axes, plus surface normals guided to Atlanta directions.

        Args:
            visible: [N] bool, the Gaussians the loss may act on this iteration.
        """
        m = self.model
        key = (m.version, self.iteration // 25)
        if self._dir_cache is None or self._dir_cache[0] != key:
            segs = self.segments()
            seg_t = torch.as_tensor(segs, dtype=torch.float32, device=self.device) \
                if len(segs) else None
            atl = (torch.as_tensor(self.atlanta_frame.directions(), dtype=torch.float32,
                                   device=self.device) if self.atlanta_frame else None)
            cfg = self.config
            guided = (m.states == STABLE) if cfg.dir_stable_only else torch.ones_like(
                m.types, dtype=torch.bool)
            lines = torch.nonzero(guided & (m.types == LINE))[:, 0]
            surfs = torch.nonzero(guided & (m.types == SURFACE) & cfg.dir_surfaces)[:, 0]
            with torch.no_grad():
                ax_l, ax_s = m.dominant_axes(lines), m.dominant_axes(surfs)
            t_l, ok_l = _chunked_reference(m.means.detach()[lines], ax_l, seg_t, atl,
                                           cfg.dir_radius, cfg.atlanta_snap_deg,
                                           cfg.dir_segment_deg)
            t_s, ok_s = reference_directions(m.means.detach()[surfs], ax_s, None, atl,
                                             cfg.dir_radius, cfg.atlanta_snap_deg)
            idx = torch.cat([lines[ok_l], surfs[ok_s]])
            self._dir_cache = (key, idx, torch.cat([t_l[ok_l], t_s[ok_s]]))
        _, idx, targets = self._dir_cache
        seen = visible[idx]
        # Axes of the guided, visible rows only: the whole model's would cost several ms
        # per iteration at 20k Gaussians.
        return direction_loss(m.dominant_axes(idx[seen]), targets[seen])

    # ----- output -------------------------------------------------------------------
    def exposures(self) -> tuple[np.ndarray, np.ndarray]:
        """Return the keyframes' (stamps [K], exposures [K, 2, 3]) in time order.

        Exposure is log-gain and bias per channel (`apply_exposure`); the first keyframe's
        is the identity (it fixes the map's colour scale). Empty when the exposure term is
        off; a map loaded from a PLY returns the table saved with it.
        """
        if not self.views and self._loaded_exposures is not None:
            return self._loaded_exposures
        if not self.config.exposure or not self.views:
            return np.zeros(0), np.zeros((0, 2, 3))
        with self._lock:
            rows = sorted((v.stamp, np.zeros((2, 3)) if v.exposure is None
                           else v.exposure.detach().cpu().numpy().astype(np.float64))
                          for v in self.views.values())
        return np.array([r[0] for r in rows]), np.stack([r[1] for r in rows])

    def exposure_at(self, stamp: float) -> np.ndarray | None:
        """Return the exposure [2, 3] the map predicts at `stamp`, or None without one.

        A frame between two keyframes was taken with an exposure between theirs (auto-
        exposure drifts smoothly between keyframes a fraction of a second apart), so the
        keyframes' log-gains and biases are interpolated linearly in time and held
        constant before the first and after the last keyframe. Only keyframes enter:
        nothing is fitted to the frame itself.
        """
        stamps, values = self.exposures()
        if len(stamps) == 0 or stamp is None or not np.isfinite(stamp):
            return None
        flat = values.reshape(len(stamps), 6)
        return np.array([np.interp(float(stamp), stamps, flat[:, j])
                         for j in range(6)]).reshape(2, 3)

    @torch.no_grad()
    def render(self, camera: Camera, T_wc: np.ndarray, min_alpha: float = 0.2,
               stamp: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render the map at any camera and pose.

        `camera` is the sensor's (depth) camera, as in the keyframes; the map is rendered
        through the colour camera the registration estimated for it (the same camera
        when colour and depth are registered), so the colour compares with the sensor's
        colour image. With `stamp`, the colour goes through the exposure the map predicts
        at that time (`exposure_at`), as the sensor's image at that time would; without,
        the map's own colours (the first keyframe's exposure).

        Returns:
            color [H, W, 3] uint8, depth [H, W] float32 (alpha-normalised, 0 where alpha
            < min_alpha), alpha [H, W] float32.
        """
        colors, depth, alpha = self.render_exposures(camera, T_wc, [stamp], min_alpha)
        return colors[0], depth, alpha

    @torch.no_grad()
    def render_exposures(self, camera: Camera, T_wc: np.ndarray, stamps: list,
                         min_alpha: float = 0.2) -> tuple[list, np.ndarray, np.ndarray]:
        """Render one view once and return its colour through each stamp's exposure.

        As `render`, for several stamps (None: the map's own colours) from one
        rasterisation: the exposure is an affine colour transform of the render.

        Returns:
            ([color [H, W, 3] uint8 per stamp], depth [H, W] float32, alpha [H, W] float32).
        """
        with self._lock:
            if len(self.model) == 0:
                z = np.zeros((camera.height, camera.width), np.float32)
                blank = np.zeros((camera.height, camera.width, 3), np.uint8)
                return [blank.copy() for _ in stamps], z, z.copy()
            out = self._render(self.color_camera(camera), np.asarray(T_wc, dtype=np.float64))
            exposures = [self.exposure_at(s) if s is not None else None for s in stamps]
        alpha = out.alpha.cpu().numpy().astype(np.float32)
        colors = []
        for exposure in exposures:
            pred = out.color
            if exposure is not None:
                pred = apply_exposure(pred, torch.as_tensor(exposure, dtype=pred.dtype,
                                                            device=pred.device))
            colors.append((pred.clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8))
        depth = np.where(alpha >= min_alpha, out.depth.cpu().numpy() / np.maximum(alpha, 1e-6),
                         0.0).astype(np.float32)
        return colors, depth, alpha

    def stats(self) -> dict:
        """Return map statistics: sizes, counts by state x type, speed, last loss, memory."""
        with self._lock:
            m = self.model
            mem = sum(p.numel() * p.element_size() for p in m.params.values())
            return {'n_gaussians': len(m), 'counts': m.counts(), 'iterations': self.iteration,
                    'its_per_s': self.iteration / self._train_time if self._train_time else 0.0,
                    'keyframes': len(self.views), 'last_loss': self._last.get('loss'),
                    'param_bytes': int(mem), 'scene_extent': self.scene_extent,
                    'free_parameters': m.free_parameter_count(),
                    'max_gaussians': self.config.max_gaussians,
                    'cap_pruned': self.n_cap_pruned,
                    'refit_keyframes': self.n_refit_keyframes,
                    'peak_rss_mb': peak_rss_mb(),
                    'iterations_per_level': list(self.level_iterations),
                    'refine_all_keyframes': self.refine_all_keyframes,
                    'color_model': {'scale': self.color_model.scale,
                                    'tx': self.color_model.tx, 'ty': self.color_model.ty},
                    **self.budget.stats(),
                    'density': {k: v for k, v in self.strategy_state.items()
                                if k.startswith('n_')}}

    def save_ply(self, path: str | Path) -> Path:
        """Write the map as a 3DGS PLY (with mm_type / mm_state); return the path."""
        c = self.color_model
        note = [f'{COLOR_MODEL_TAG} {c.scale!r} {c.tx!r} {c.ty!r} {c._fx!r} {c._fy!r}']
        for stamp, e in zip(*self.exposures()):
            note.append(' '.join([EXPOSURE_TAG, repr(float(stamp))]
                                 + [repr(float(x)) for x in e.reshape(-1)]))
        with self._lock:
            return ply.save_ply(self.model, path, comments=tuple(note))

    def load_ply(self, path: str | Path) -> None:
        """Replace the map by the Gaussians of a PLY file (keyframes are kept)."""
        model = ply.load_ply(path, self.device)
        color_model = registration.ColorModel()
        exposures = []
        for line in ply.read_ply_comments(path):
            words = line.split()
            if len(words) == 6 and words[0] == COLOR_MODEL_TAG:
                s, tx, ty, fx, fy = map(float, words[1:])
                color_model = registration.ColorModel(s, tx, ty, _fx=fx, _fy=fy)
            elif len(words) == 8 and words[0] == EXPOSURE_TAG:
                exposures.append(tuple(map(float, words[1:])))
        exposures.sort()
        table = (np.array([e[0] for e in exposures]),
                 np.array([e[1:] for e in exposures]).reshape(-1, 2, 3))
        with self._lock:
            self.model = model
            self.color_model = color_model
            self._loaded_exposures = table
            self._make_optimizer(self.scene_extent)
            self.strategy_state = self.strategy.initialize_state(self.scene_extent)
            self._dir_cache = None

    @classmethod
    def from_ply(cls, path: str | Path, config: MapperConfig = MapperConfig(),
                 device: str | None = None) -> Mapper:
        """Build a mapper whose map is read from a PLY file."""
        mapper = cls(config, device)
        mapper.load_ply(path)
        return mapper


def apply_exposure(color: torch.Tensor, exposure: torch.Tensor) -> torch.Tensor:
    """Return colour [H, W, 3] through an affine exposure [2, 3]: exp(log-gain) c + bias."""
    return color * torch.exp(exposure[0]) + exposure[1]


def _chunked_reference(points, axes, segments, atl, radius, snap_deg, segment_deg,
                       chunk: int = 4096):
    """reference_directions in chunks, so N x M distances never fill the memory."""
    if points.shape[0] <= chunk:
        return reference_directions(points, axes, segments, atl, radius, snap_deg, segment_deg)
    parts = [reference_directions(points[i:i + chunk], axes[i:i + chunk], segments, atl,
                                  radius, snap_deg, segment_deg)
             for i in range(0, points.shape[0], chunk)]
    return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])

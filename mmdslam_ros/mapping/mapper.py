"""The mapper core: keyframes in, Multi-Meta Gaussian map trained and rendered (§III-B).

`Mapper` is the coordinator: it owns the model (`GaussianModel` and its Adam), the
evolution strategy and the training schedule (`schedule.TrainBudget`: wall-clock training
per keyframe, so a live mapper never falls more than `max_lag_keyframes` behind the
tracker), and hands each job to its module:

- `inputs`: the queue of keyframes and pose corrections, checked on arrival;
- `color_registration`: depth registered to the colour camera, depth edges masked;
- `views`: each keyframe's image pyramid on the device;
- `seeding`: a keyframe's new Gaussians, within the size cap (`max_gaussians`);
- `lines`: the tracker's 3D segments, the Atlanta frame, eq. 18's references;
- `training`: one step of eq. 19 on a view of the window, and the window itself;
- `exposure`: the per-keyframe affine exposure (gain and bias per channel);
- `ply`: the map as a 3DGS PLY with its colour model and exposures.

Thread-safety: `add_keyframe` and `update_poses` only queue their input and return at
once (the node calls them from ROS callbacks); the queue is applied between iterations by
the thread running `train`, which holds the model lock for each step; `render`, `stats`
and `save_ply` take the model lock too.
"""
from __future__ import annotations

import resource
import threading
import time
from pathlib import Path

import numpy as np
import torch

from mmdslam_ros.camera import Camera
from mmdslam_ros.geometry import rotation_angle_deg, se3_inverse
from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.mapping import exposure, filter3d, ply, schedule, seeding, training
from mmdslam_ros.mapping.color_registration import ColorRegistration
from mmdslam_ros.mapping.config import MapperConfig
from mmdslam_ros.mapping.evolution import strategy_from_config
from mmdslam_ros.mapping.gaussians import GaussianModel
from mmdslam_ros.mapping.inputs import KEYFRAME, POSES, InputQueue, check_keyframe, check_poses
from mmdslam_ros.mapping.lines import LineGuide
from mmdslam_ros.mapping.views import TrainView, resize, set_pyramid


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
        self.lines = LineGuide()
        self.registration = ColorRegistration(config.register_color, config.register_keyframes,
                                              config.depth_edge_rel)
        self._inputs = InputQueue()
        self._lock = threading.RLock()
        self.iteration = 0
        self._train_time = 0.0
        self._last: dict = {}
        self.scene_extent = 1.0
        self.budget = schedule.TrainBudget(config.keyframe_budget_s, config.max_lag_keyframes)
        self.level_iterations = [0] * max(1, config.pyramid_levels)
        self.n_cap_pruned = 0
        self.n_refit_keyframes = 0     # keyframes whose correction re-owed their budget
        # True: every training step draws from all keyframes alike, not the recent window.
        # Live, the window follows the camera (recent keyframes plus a few random older
        # ones); once no new keyframes come (the sequence ended, the robot stopped), the
        # early keyframes are the least trained, and training all alike raises the map's
        # PSNR over the whole sequence (BENCHMARKS.md, System: the 7-Scenes run). The mapper node's
        # parameter of the same name sets it.
        self.refine_all_keyframes = False
        # Keyframe exposures read from a PLY (a map loaded without its keyframes).
        self._loaded_exposures: tuple[np.ndarray, np.ndarray] | None = None
        self._filter_key: tuple | None = None

    # ----- input --------------------------------------------------------------------
    def add_keyframe(self, kf: Keyframe) -> None:
        """Queue a keyframe; it is validated now and added before the next iteration."""
        self._inputs.put(KEYFRAME, (kf, check_keyframe(kf)))

    def update_poses(self, poses: dict[int, np.ndarray]) -> None:
        """Queue corrected T_wc [4, 4] of keyframes by id (after bundle adjustment)."""
        self._inputs.put(POSES, check_poses(poses))

    def apply_pending(self) -> int:
        """Apply queued keyframes and pose updates now; return how many items were applied."""
        items = self._inputs.take()
        if not items:
            return 0
        t0 = time.perf_counter()
        with self._lock:
            for kind, item in items:
                if kind == KEYFRAME:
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
            self.lines.invalidate()
        if refit:
            self.budget.grant(refit)
            self.n_refit_keyframes += refit

    def _insert_keyframe(self, kf: Keyframe, depth: np.ndarray) -> None:
        cfg = self.config
        for vid, color, depth_c, cam_c in self.registration.update(kf, depth, not self.views):
            self._set_pyramid(self.views[vid], color, depth_c, cam_c)
        camera, depth_c = self.registration.to_color(kf.color, depth, kf.camera)
        T = np.asarray(kf.T_wc, dtype=np.float64)
        cam_i, color_i, depth_i = resize(kf.color, depth_c, camera, cfg.init_scale)
        alpha = None
        if len(self.model) > 0:
            out = training.render_model(self.model, cam_i, T, cfg)
            alpha = out.alpha.detach().cpu().numpy()
        pruned = seeding.seed_keyframe(self.model, kf, color_i, depth_i, cam_i, alpha, cfg,
                                       self._rng)
        self.n_cap_pruned += pruned
        exp = opt = None
        if cfg.exposure and self.views:
            # The first keyframe keeps gain 1 and bias 0: it fixes the map's colour scale.
            exp, opt = exposure.new_exposure(cfg.lr_exposure, self.device)
        view = TrainView(kf.id, camera, T, None, None, exposure=exp, exposure_opt=opt,
                         stamp=float(kf.stamp))
        self._set_pyramid(view, kf.color, depth_c, camera)
        self.views[kf.id] = view
        self.registration.remember(kf, depth)
        self.lines.add(kf, depth)
        self._update_extent()

    def _set_pyramid(self, view: TrainView, color: np.ndarray, depth: np.ndarray,
                     camera: Camera) -> None:
        set_pyramid(view, color, depth, camera, self.config.train_scale,
                    self.config.pyramid_levels, self.device)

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
        return self.registration.color_camera(camera)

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
        return not self._inputs.pending() and self.budget.done()

    def _one_step(self) -> bool:
        """Run one training step on a view of the window; False when there is nothing to train."""
        if not self.views or len(self.model) == 0:
            return False
        with self._lock:
            t0, cpu0 = time.perf_counter(), time.thread_time()
            window = training.window(list(self.views), self.config, self._rng,
                                     self.refine_all_keyframes)
            view = self.views[window[int(self._rng.integers(len(window)))]]
            self.iteration += 1
            self._refresh_filter()
            level, self._last = training.train_step(
                self.model, self.strategy, self.strategy_state, view, self.iteration,
                self.config, self._rng, self.lines)
            self.level_iterations[level] += 1
            self._train_time += time.perf_counter() - t0
            # The budget is charged this thread's CPU time: time it waits for a core (a
            # mapper niced below the live tracker) is not training, and stays owed.
            self.budget.spend(time.thread_time() - cpu0)
        return True

    def _refresh_filter(self) -> None:
        """Recompute the 3D filter's footprints after an edit of the map's rows (new
        seeds, density control: `model.version`), a new keyframe, and once per densify
        interval (the means and keyframe poses move)."""
        if self.config.filter_3d <= 0:
            return
        key = (self.model.version, len(self.views),
               self.iteration // max(1, self.config.densify_interval))
        if key != self._filter_key:
            filter3d.refresh(self.model, self.views.values(), self.config.filter_3d)
            self._filter_key = key

    @property
    def settled(self) -> bool:
        """True while the map only trains: no density control, no conversion.

        The end of a run's refinement (`mmdslam run --settle-share`) settles the map, as
        3DGS stops editing its Gaussians before its last iterations: Gaussians cloned or
        split near the end are never fitted. On the 7-Scenes piece the tail's edits tripled
        the map for no held-out PSNR (BENCHMARKS.md, System). The mapper node's parameter
        `settle` sets it.
        """
        return self.strategy.frozen

    @settled.setter
    def settled(self, on: bool) -> None:
        self.strategy.frozen = bool(on)

    # ----- output -------------------------------------------------------------------
    def exposures(self) -> tuple[np.ndarray, np.ndarray]:
        """Return the keyframes' (stamps [K], exposures [K, 2, 3]) in time order.

        Exposure is log-gain and bias per channel (`exposure.apply_exposure`); the first
        keyframe's is the identity (it fixes the map's colour scale). Empty when the
        exposure term is off; a map loaded from a PLY returns the table saved with it.
        """
        if not self.views and self._loaded_exposures is not None:
            return self._loaded_exposures
        if not self.config.exposure or not self.views:
            return np.zeros(0), np.zeros((0, 2, 3))
        with self._lock:
            return exposure.exposure_table(self.views.values())

    def exposure_at(self, stamp: float) -> np.ndarray | None:
        """Return the exposure [2, 3] the map predicts at `stamp`, or None without one.

        The keyframes' exposures interpolated in time (`exposure.interpolate`); only
        keyframes enter: nothing is fitted to the frame itself.
        """
        return exposure.interpolate(*self.exposures(), stamp)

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
            self._refresh_filter()
            out = training.render_model(self.model, self.color_camera(camera),
                                        np.asarray(T_wc, dtype=np.float64), self.config)
            exposures = [self.exposure_at(s) if s is not None else None for s in stamps]
        alpha = out.alpha.cpu().numpy().astype(np.float32)
        colors = []
        for e in exposures:
            pred = out.color
            if e is not None:
                pred = exposure.apply_exposure(pred, torch.as_tensor(e, dtype=pred.dtype,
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
            c = self.registration.model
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
                    'settled': self.settled,
                    'color_model': {'scale': c.scale, 'tx': c.tx, 'ty': c.ty},
                    **self.budget.stats(),
                    'density': {k: v for k, v in self.strategy_state.items()
                                if k.startswith('n_')}}

    def save_ply(self, path: str | Path) -> Path:
        """Write the map as a 3DGS PLY (with mm_type / mm_state); return the path."""
        stamps, values = self.exposures()
        with self._lock:
            return ply.save_map(self.model, path, self.registration.model, stamps, values)

    def load_ply(self, path: str | Path) -> None:
        """Replace the map by the Gaussians of a PLY file (keyframes are kept)."""
        model, color_model, table = ply.load_map(path, self.device)
        with self._lock:
            self.model = model
            self._filter_key = None
            self.registration.model = color_model
            self._loaded_exposures = table
            self._make_optimizer(self.scene_extent)
            self.strategy_state = self.strategy.initialize_state(self.scene_extent)
            self.lines.invalidate()

    @classmethod
    def from_ply(cls, path: str | Path, config: MapperConfig = MapperConfig(),
                 device: str | None = None) -> Mapper:
        """Build a mapper whose map is read from a PLY file."""
        mapper = cls(config, device)
        mapper.load_ply(path)
        return mapper

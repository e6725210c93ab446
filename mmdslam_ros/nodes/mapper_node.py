"""The mapper node: keyframe bundles in, a trained Gaussian map and renders out (DESIGN §4).

Bundle parts are collected by stamp (`keyframe_topics.BundleAssembler`); only whole
keyframes reach the `Mapper` core (paper §III-B); a bundle with a part lost (a later
keyframe's came first) or missing after `bundle_timeout_s` is warned about, counted and
dropped. `keyframe/path` moves the
keyframes after the tracker's bundle adjustment, keyframe by id (`keyframe_topics`), as
the plain pipeline does. A worker thread adds keyframes, applies pose corrections and
trains what they owe by the rule the plain pipeline follows too
(`schedule.KeyframeTraining`: `keyframe_budget_s` or `iterations_per_keyframe` per
keyframe), in chunks, and on when idle if `train_when_idle`. The keyframe records
themselves live in the `Mapper` core only. It renders the latest keyframe's view to `~/render`
at `render_rate_hz`. `~/save_map` writes the PLY; so does shutdown (Ctrl-C loses nothing).
`~/load_map` replaces the Gaussians by a PLY that `~/save_map` wrote (`map_file`) to go on
training; a file that is not one is refused with the reason and the map is left as it was.
Bundle timeouts, the render rate and the stats / `/diagnostics` periods follow the node's
clock, so they honour `use_sim_time`. `torch_threads`, `refine_all_keyframes` and `settle`
may be changed at run time (the worker applies them before its next step): once tracking is
done, `mmdslam run` gives the mapper every core and has it train every keyframe alike, then
settle the map.
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import threading
import time
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path as PathMsg
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from std_msgs.msg import String
from std_srvs.srv import Trigger

from mmdslam_ros.input_warnings import WarningCounters
from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.mapping import schedule
from mmdslam_ros.mapping.config import MapperConfig
from mmdslam_ros.mapping.mapper import Mapper
from mmdslam_ros.nodes import diagnostics, keyframe_topics, messages, params
from mmdslam_ros.nodes.common import (
    add_node_arguments,
    bundle_qos,
    lower_priority,
    publish_unless_shutting_down,
    reliable_qos,
    ros_argv,
    spin_node,
)
from mmdslam_ros.nodes.node_configs import (
    MAPPER_RANGES,
    MapperNodeConfig,
)


class MapperNode(Node):
    """ROS 2 node around the Multi-Meta Gaussian Mapper core."""

    def __init__(self, node_name: str = 'mapper', **kwargs):
        super().__init__(node_name, **kwargs)
        self.node_cfg = params.declare_config(self, MapperNodeConfig)
        self.mapper_cfg = params.declare_config(self, MapperConfig)
        params.add_validation(self, [MapperNodeConfig, MapperConfig], MAPPER_RANGES,
                              on_change=self._on_params)
        cfg = self.node_cfg
        self.warnings = WarningCounters(self.get_logger(), cfg.warn_period_s)
        self.assembler = keyframe_topics.BundleAssembler(
            cfg.bundle_timeout_s, warn=lambda m: self.warnings.warn('bundle_dropped', m))
        self.mapper = Mapper(self.mapper_cfg)
        self.mapper.refine_all_keyframes = cfg.refine_all_keyframes
        self.mapper.settled = cfg.settle
        self.counts = collections.Counter()
        self.training = schedule.KeyframeTraining(self.mapper_cfg)
        self._stamps: dict[int, int] = {}     # keyframe id -> its bundle's stamp (ns)
        # What ~/render shows: the latest keyframe's view (id, stamp s, camera, T_wc).
        self._view: tuple | None = None
        self._lock = threading.Condition()
        self._train_lock = threading.Lock()
        # Callers other than the worker waiting for _train_lock (save, load): the worker
        # re-takes the lock after every chunk, so it lets them go first.
        self._lock_waiters = 0
        # torch_threads for the worker to apply before its next step, at start-up and when
        # changed: torch's thread count is per thread, and the worker trains. (The tracker
        # shares these cores: oversubscribed OpenMP threads stall badly.)
        self._want_threads: int | None = cfg.torch_threads or None
        self._new_kfs: collections.deque = collections.deque()
        self._path: PathMsg | None = None
        self._busy = False
        # A path taken by the worker but not applied yet: until the step that applies it
        # has booked the training it re-owes (`budget_left`), it still counts as pending.
        self._path_in_step = False
        self._stop = False
        self._last_render = 0.0
        self._last_stats = 0.0
        self._diag_prev: tuple | None = None   # (node clock s, stats) at the last report
        self._priority: dict = {}             # what `training_nice` gave the worker

        qos = bundle_qos(cfg.bundle_qos_depth)
        types = {'color': Image, 'depth': Image, 'camera_info': CameraInfo,
                 'pose': PoseStamped, 'points': PointCloud2, 'lines': PointCloud2}
        for part, msg_type in types.items():
            self.create_subscription(msg_type, f'keyframe/{part}',
                                     lambda msg, p=part: self._on_part(p, msg), qos)
        self.create_subscription(PathMsg, 'keyframe/path', self._on_path, qos)
        self.pub_render = self.create_publisher(Image, '~/render', reliable_qos(2))
        self.pub_stats = self.create_publisher(String, '~/stats', reliable_qos(10))
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', reliable_qos(10))
        self.create_service(Trigger, '~/save_map', self._on_save_map)
        self.create_service(Trigger, '~/load_map', self._on_load_map)
        self.create_timer(0.5, self._on_timer)
        if cfg.diagnostics_period_s > 0:
            self.create_timer(cfg.diagnostics_period_s, self.publish_diagnostics)
        self._worker = threading.Thread(target=self._work, name='mapper-worker', daemon=True)
        self._worker.start()
        self.get_logger().info('mapper waiting for keyframe bundles on keyframe/*')

    # --- callbacks (never block on training) ---------------------------------------------------
    def _now(self) -> float:
        """Return the node's clock in seconds (sim time when use_sim_time is set)."""
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_part(self, part: str, msg) -> None:
        with self._lock:
            kf = self.assembler.add(part, msg, self._now())
            if kf is not None:
                self._new_kfs.append(kf)
                self.counts['bundles_received'] += 1
                self._lock.notify()

    def _on_path(self, msg: PathMsg) -> None:
        with self._lock:
            self._path = msg
            self.counts['paths_received'] += 1
            self._lock.notify()

    def _on_timer(self) -> None:
        now = self._now()
        with self._lock:
            self.assembler.expire(now)
        if now - self._last_stats >= self.node_cfg.stats_period_s or now < self._last_stats:
            self.publish_stats()

    # --- worker --------------------------------------------------------------------------------
    def _work(self) -> None:
        self._priority = lower_priority(self.node_cfg.training_nice)
        while True:
            with self._lock:
                idle = not self._stamps or (self._owed() <= 0
                                            and not self.node_cfg.train_when_idle)
                if not self._new_kfs and self._path is None and idle and not self._stop:
                    self._lock.wait(0.2)
                while self._lock_waiters and not self._stop:
                    self._lock.wait(0.05)
                threads, self._want_threads = self._want_threads, None
                if self._stop:
                    return
                new = list(self._new_kfs)
                self._new_kfs.clear()
                path, self._path = self._path, None
                self._path_in_step = path is not None
                self._busy = True
            try:
                if threads:
                    import torch
                    torch.set_num_threads(threads)   # on the thread that trains
                self._step(new, path)
            except Exception as exc:  # noqa: BLE001 - keep mapping after a bad step
                self.warnings.warn('mapper_error', f'mapping step failed: {exc!r}')
                time.sleep(0.1)
            finally:
                with self._lock:
                    self._busy = self._path_in_step = False
                    self._lock.notify_all()

    def _on_params(self, changes: dict) -> None:
        # `ros2 param set /mapper torch_threads N`: e.g. all cores once tracking is done.
        if changes.get('torch_threads', 0) > 0:
            with self._lock:
                self._want_threads = int(changes['torch_threads'])
                self._lock.notify_all()
        if 'refine_all_keyframes' in changes:
            # Read by the worker's next step; a bool needs no hand-over.
            self.mapper.refine_all_keyframes = bool(changes['refine_all_keyframes'])
        if 'settle' in changes:
            self.mapper.settled = bool(changes['settle'])

    @contextlib.contextmanager
    def _train_access(self):
        """Hold `_train_lock` from outside the worker, which yields it at its next chunk."""
        with self._lock:
            self._lock_waiters += 1
        try:
            with self._train_lock:
                yield
        finally:
            with self._lock:
                self._lock_waiters -= 1
                self._lock.notify_all()

    def _step(self, new: list[Keyframe], path: PathMsg | None) -> None:
        with self._train_lock:
            for kf in new:
                try:
                    self.mapper.add_keyframe(kf)
                except ValueError as exc:
                    self.warnings.warn('keyframe_rejected', f'mapper rejected keyframe '
                                       f'{kf.id}: {exc}')
                    continue
                self._added(kf)
            if path is not None:
                self._apply_path(path)
            if not self._stamps:
                return
            if self._owed() > 0 or self.node_cfg.train_when_idle:
                self._train_chunk()
        now = self._now()
        if self.node_cfg.render_rate_hz > 0 and (
                now - self._last_render >= 1.0 / self.node_cfg.render_rate_hz
                or now < self._last_render):       # a replayed clock restarted
            self._last_render = now
            self.publish_render()

    def _added(self, kf: Keyframe) -> None:
        """Book a keyframe the core has taken: its debt, its stamp, the render's view."""
        self._stamps[kf.id] = int(round(kf.stamp * 1e9))
        self._view = (kf.id, kf.stamp, kf.camera, kf.T_wc)
        self.training.keyframe_added()
        self.counts['keyframes_added'] += 1

    def _owed(self) -> int:
        """Return the training still owed (`schedule.KeyframeTraining.owed`)."""
        return self.training.owed(self.mapper)

    def _train_chunk(self) -> None:
        # Caller holds `_train_lock`; a chunk returns to the worker to look at its inputs.
        self.counts['iterations'] += self.training.train(
            self.mapper, chunk=self.node_cfg.train_chunk, max_s=schedule.CHUNK_S,
            idle=self.node_cfg.train_when_idle)

    def _apply_path(self, msg: PathMsg) -> None:
        try:
            poses = messages.keyframe_path_poses(msg)
        except ValueError as exc:
            self.warnings.warn('bad_path', f'keyframe/path ignored: {exc}')
            return
        # By id; the stamp tells a keyframe from one of the same id before a tracker reset.
        updates = {i: T for i, (ns, T) in poses.items() if self._stamps.get(i) == ns}
        if updates:
            self.mapper.update_poses(updates)
            if self._view is not None and self._view[0] in updates:
                self._view = (*self._view[:3], updates[self._view[0]])
            self.counts['pose_updates'] += 1

    def wait_idle(self, timeout_s: float) -> bool:
        """Block until received keyframes are added and their training budget is spent."""
        end = time.monotonic() + timeout_s
        with self._lock:
            while self._new_kfs or self._busy or self._owed() > 0 or self._path is not None:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._lock.wait(min(left, 0.1))
        return True

    # --- output --------------------------------------------------------------------------------
    def publish_render(self) -> None:
        """Render the latest keyframe's view and publish it on ~/render (rgb8)."""
        if self._view is None:
            return
        kf_id, stamp, camera, T_wc = self._view
        with self._train_lock:
            color, _, _ = self.mapper.render(camera, T_wc)
        msg = messages.color_image_msg(np.asarray(color), stamp,
                                       messages.keyframe_frame_id(kf_id))
        publish_unless_shutting_down(self, self.pub_render, msg)
        self.counts['renders'] += 1

    def stats(self) -> dict:
        """Return what ~/stats publishes: the core's statistics plus the node's counters."""
        with self._lock:
            a = self.assembler.counters
            out = {'counts': dict(self.counts), 'warnings': self.warnings.snapshot(),
                   'bundles': {'completed': a.completed, 'timed_out': a.timed_out,
                               'malformed': a.malformed, 'duplicate_part': a.duplicate_part,
                               'late_part': a.late_part, 'pending': self.assembler.pending()},
                   'its_per_s': (self.counts['iterations'] / self.training.train_s
                                 if self.training.train_s > 0 else 0.0),
                   'train_s': self.training.train_s,
                   'budget_left': self._owed(),
                   'path_pending': self._path is not None or self._path_in_step,
                   'pid': os.getpid(), 'training_priority': dict(self._priority)}
        try:
            core = self.mapper.stats()
            out['mapper'] = {k: v for k, v in core.items()
                             if isinstance(v, (int, float, str, bool))}
        except Exception as exc:  # noqa: BLE001 - stats must not take the node down
            out['mapper'] = {'error': repr(exc)}
        return out

    def publish_stats(self) -> None:
        """Publish ~/stats (std_msgs/String JSON)."""
        self._last_stats = self._now()
        publish_unless_shutting_down(self, self.pub_stats,
                                     String(data=json.dumps(self.stats())))

    def save_map(self, out_dir: str | Path | None = None) -> Path:
        """Write map.ply to `out_dir` (default: the output_dir parameter); return its path."""
        out = Path(out_dir or self.node_cfg.output_dir)
        out.mkdir(parents=True, exist_ok=True)
        path = out / 'map.ply'
        with self._lock:
            # The path the worker has not taken yet still belongs in the saved map; keyframes
            # it has not taken are not added here (destroy_node adds them first).
            pending_path, self._path = self._path, None
        with self._train_access():
            if pending_path is not None:
                self._apply_path(pending_path)
            self.mapper.apply_pending()      # keyframes and poses queued in the core
            self.mapper.save_ply(path)
        return path

    def _on_save_map(self, request, response):
        t0 = time.perf_counter()
        try:
            path = self.save_map()
            self.get_logger().info(f'map saved to {path} in {time.perf_counter() - t0:.2f} s')
        except (OSError, ValueError, RuntimeError) as exc:
            response.success, response.message = False, f'save_map failed: {exc}'
            return response
        response.success, response.message = True, str(path)
        return response

    def load_map(self, path: str | Path | None = None) -> Path:
        """Replace the Gaussians by those of a PLY written by ~/save_map; return its path.

        Keyframes stay, so training goes on over the loaded map.

        Raises:
            ValueError: the file is missing, not a PLY, or not a Multi-Meta map this
                mapper can continue (the current map is then left untouched).
        """
        # The parameters as set now (`ros2 param set /mapper map_file ...` then the call).
        path = Path(path or self.get_parameter('map_file').value
                    or Path(self.get_parameter('output_dir').value) / 'map.ply')
        check_map_file(path, self.mapper_cfg.sh_degree)
        with self._train_access():
            self.mapper.load_ply(path)
        self.counts['maps_loaded'] += 1
        return path

    def _on_load_map(self, request, response):
        try:
            path = self.load_map()
        except (OSError, ValueError) as exc:
            self.get_logger().error(f'load_map failed: {exc}')
            response.success, response.message = False, f'load_map failed: {exc}'
            return response
        n = len(self.mapper.model)
        self.get_logger().info(f'loaded {n} Gaussians from {path}')
        response.success, response.message = True, f'{path}: {n} Gaussians'
        return response

    def publish_diagnostics(self) -> None:
        """Publish the mapper's status on /diagnostics (levels: diagnostics module)."""
        now = self.get_clock().now()
        t = now.nanoseconds * 1e-9
        stats = self.stats()
        prev_t, prev_stats = self._diag_prev or (None, None)
        elapsed = t - prev_t if prev_t is not None else self.node_cfg.diagnostics_period_s
        status = diagnostics.mapper_status(stats, prev_stats, elapsed,
                                           self.get_fully_qualified_name())
        self._diag_prev = (t, stats)
        publish_unless_shutting_down(self, self.pub_diag,
                                     messages.diagnostic_array(now.to_msg(), [status]))

    def destroy_node(self):
        """Add keyframes still queued, stop the worker and save the map if configured."""
        with self._lock:
            self._stop = True
            self._lock.notify_all()
        self._worker.join(timeout=60.0)
        pending = list(self._new_kfs)
        self._new_kfs.clear()
        try:
            for kf in pending:
                self.mapper.add_keyframe(kf)
                self._added(kf)
            if self.node_cfg.save_on_shutdown and self._stamps:
                path = self.save_map()
                self.get_logger().info(f'map saved to {path}')
        except Exception as exc:  # noqa: BLE001 - report, then finish shutting down
            self.get_logger().error(f'saving the map on shutdown failed: {exc!r}')
        return super().destroy_node()


def check_map_file(path: Path, sh_degree: int) -> None:
    """Raise ValueError naming why `path` is not a map this mapper can load.

    Reads the header and vertices only; nothing is changed.
    """
    from mmdslam_ros.mapping.ply import EXTRA, property_names, read_ply_vertices
    if not path.is_file():
        raise ValueError(f'{path}: no such file')
    names = set(read_ply_vertices(path).dtype.names or ())
    missing = [n for n in EXTRA if n not in names]
    if missing:
        raise ValueError(f'{path}: not a map written by ~/save_map (no Multi-Meta fields '
                         f'{missing}; a plain 3DGS or point-cloud PLY cannot continue a '
                         'session)')
    expected = set(property_names(sh_degree))
    if names != expected:
        have = sum(1 for n in names if n.startswith('f_rest_'))
        raise ValueError(f'{path}: its properties do not match sh_degree {sh_degree} '
                         f'({have} f_rest values, expected {3 * ((sh_degree + 1) ** 2 - 1)}'
                         f'; differing: {sorted(names ^ expected)[:6]})')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add `mmdslam mapper` options: a parameter file and pass-through ROS arguments."""
    add_node_arguments(parser, 'mapper')


def run(args: argparse.Namespace) -> int:
    """Run the mapper node (`mmdslam mapper`)."""
    return spin_node(MapperNode, ros_argv(args))


def main(argv: list[str] | None = None) -> int:
    """Console entry point `mapper` (accepts --ros-args ...)."""
    return spin_node(MapperNode, argv)


if __name__ == '__main__':
    raise SystemExit(main())

"""The tracker node: RGB-D topics in, poses, maps and keyframe bundles out (DESIGN §4).

Callbacks only pair colour and depth by stamp (`sync.StampSynchronizer`) and queue the
pair; a worker thread converts the messages, runs the `Tracker` core (paper §III-A; in a
child process, `tracking.tracker_process`, unless `tracker_process` is false, with two
frames in it so that one is tracked while the other's outputs are published) and
publishes. The frame queue is bounded (latest wins when the tracker falls behind); every
problem with the input (wrong encoding, size mismatch, missing camera_info, NaN or
negative depth, stamps going backwards, dropped frames) is counted, warned about at most
once per `warn_period_s`, visible on `~/state` and summed up on `/diagnostics` (OK / WARN /
ERROR, `diagnostics.tracker_status`) every `diagnostics_period_s` of the node's clock.

Poses, paths, lines and map points are published in the REP 105 `map_frame` (the base
frame at the first frame, `tf_tree`); TF carries map -> odom -> base and the static
base -> camera optical and map -> world frames where tf2_ros exists. Keyframe bundles
stay in the tracker's own `world_frame`, the frame the mapper trains in. Stamps are the
images' stamps; timers follow the node's clock, so `use_sim_time` with a replayed
`/clock` works. `~/optimize` runs global bundle adjustment now.

Keyframes are never dropped: the bundle topics are reliable with a deep history, and a
keyframe is published as soon as the tracker makes it (see `keyframe_topics`).
Parameters: every `TrackerConfig` field plus `TrackerNodeConfig`; changes to them are
validated when set; queue bound, map rate, warning period, frames and output folder apply
at once, the others at the next `~/reset`.
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import threading
import time
import traceback
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.qos import (
    QoSDurabilityPolicy,
    QoSHistoryPolicy,
    QoSProfile,
    QoSReliabilityPolicy,
)
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from std_msgs.msg import String
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from mmdslam_ros.frame import RGBDFrame
from mmdslam_ros.input_warnings import WarningCounters, stamp_not_after, track_result_warning
from mmdslam_ros.nodes import diagnostics, messages, params
from mmdslam_ros.nodes.common import (
    add_node_arguments,
    bundle_qos,
    publish_unless_shutting_down,
    reliable_qos,
    ros_argv,
    sensor_qos,
    spin_node,
)
from mmdslam_ros.nodes.messages import msg_to_image, stamp_to_ns
from mmdslam_ros.nodes.node_configs import (
    LIVE_PARAMETERS,
    TRACKER_RANGES,
    TrackerNodeConfig,
)
from mmdslam_ros.nodes.sync import StampSynchronizer
from mmdslam_ros.nodes.tf_broadcast import TfBroadcaster
from mmdslam_ros.tf_tree import Rep105Frames, transform_from_xyz_rpy
from mmdslam_ros.tracking.config import TrackerConfig
from mmdslam_ros.tracking.tracker import Tracker
from mmdslam_ros.tracking.tracker_process import TrackerProcess, TrackerProcessError
from mmdslam_ros.undistortion import undistorter_for

COLOR_ENCODINGS = ('rgb8', 'bgr8', 'mono8')
DEPTH_ENCODINGS = ('16UC1', 'mono16', '32FC1')


class TrackerNode(Node):
    """ROS 2 node around the point-line Tracker core."""

    def __init__(self, node_name: str = 'tracker', **kwargs):
        super().__init__(node_name, **kwargs)
        self.node_cfg = params.declare_config(self, TrackerNodeConfig)
        self.tracker_cfg = params.declare_config(self, TrackerConfig)
        params.add_validation(self, [TrackerNodeConfig, TrackerConfig], TRACKER_RANGES,
                              on_change=self._on_params)
        cfg = self.node_cfg
        self.warnings = WarningCounters(self.get_logger(), cfg.warn_period_s)
        self.sync = StampSynchronizer(cfg.approx_sync, cfg.approx_sync_max_interval,
                                      cfg.queue_size)
        self.tracker: Tracker | None = None
        self._undistort_key = None             # (camera, model, D) the undistorter is for
        self._undistorter = None
        self.camera_info: CameraInfo | None = None
        self.counts = collections.Counter()   # frames_in, frames_tracked, keyframes_sent, ...
        self.last_state = 'waiting'
        self.track_time_s = 0.0                # summed Tracker.track time (tracker FPS)
        self._last_message = ''
        self._lock = threading.Condition()
        self._sync_lock = threading.Lock()     # synchroniser and camera_info
        self._waiting_info: list = []          # pairs that came before any camera_info
        self._queue: collections.deque = collections.deque()
        self._ahead: tuple | None = None       # (queued item, its RGBDFrame) converted early
        self._in_flight: collections.deque = collections.deque()  # (stamp, pending, t_in)
        self._busy = False
        self._stop = False
        self._last_stamp_ns: int | None = None
        self._sent_kf_ids: set[int] = set()    # keyframes whose bundle is published
        self._kf_path_sent_for = 0             # keyframes_sent at the last keyframe/path
        self._prev_pose: tuple | None = None   # (stamp, T_wc) last published
        self._frames_since_map = 0
        self._path_builder = messages.PathBuilder()   # ~/path, reusing unchanged poses
        self._publish_lock = threading.RLock()  # keyframe publishing: worker and ~/optimize
        self._latency = [0.0, 0]               # arrival -> pose published: sum (s), frames
        self._diag_prev: tuple | None = None   # (node clock s, state) at the last report
        self.frames = Rep105Frames(camera_extrinsic(cfg))

        # Reliable inputs keep all samples: a writer then waits for this reader instead of
        # overwriting what the callbacks have not taken yet (lossless bag replay).
        in_qos = sensor_qos(cfg.queue_size) if cfg.sensor_qos else QoSProfile(
            history=QoSHistoryPolicy.KEEP_ALL, reliability=QoSReliabilityPolicy.RELIABLE,
            durability=QoSDurabilityPolicy.VOLATILE)
        # One group per input: on a MultiThreadedExecutor the three topics are drained in
        # parallel, while each topic's messages are still handled in arrival order.
        self.create_subscription(Image, cfg.color_topic, self._on_color, in_qos,
                                 callback_group=MutuallyExclusiveCallbackGroup())
        self.create_subscription(Image, cfg.depth_topic, self._on_depth, in_qos,
                                 callback_group=MutuallyExclusiveCallbackGroup())
        self.create_subscription(CameraInfo, cfg.camera_info_topic, self._on_info, in_qos,
                                 callback_group=MutuallyExclusiveCallbackGroup())

        out = reliable_qos(10)
        self.pub_pose = self.create_publisher(PoseStamped, '~/pose', out)
        self.pub_path = self.create_publisher(PathMsg, '~/path', out)
        self.pub_odom = self.create_publisher(Odometry, '~/odom', out)
        self.pub_lines = self.create_publisher(MarkerArray, '~/lines', out)
        self.pub_points = self.create_publisher(PointCloud2, '~/map_points', out)
        self.pub_state = self.create_publisher(String, '~/state', out)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', reliable_qos(10))
        self.tf = TfBroadcaster(self, cfg.publish_tf)
        # Without publish_camera_tf the extrinsic comes from TF (a robot description).
        self._extrinsic_from_tf = self.tf.enabled and not cfg.publish_camera_tf
        self._send_static_tf()
        if self._extrinsic_from_tf:
            self.tf.lookup(cfg.base_frame, cfg.camera_optical_frame)  # starts the listener
        kf_qos = bundle_qos(cfg.bundle_qos_depth)
        self.pub_bundle = {
            'color': self.create_publisher(Image, 'keyframe/color', kf_qos),
            'depth': self.create_publisher(Image, 'keyframe/depth', kf_qos),
            'camera_info': self.create_publisher(CameraInfo, 'keyframe/camera_info', kf_qos),
            'pose': self.create_publisher(PoseStamped, 'keyframe/pose', kf_qos),
            'points': self.create_publisher(PointCloud2, 'keyframe/points', kf_qos),
            'lines': self.create_publisher(PointCloud2, 'keyframe/lines', kf_qos),
        }
        self.pub_kf_path = self.create_publisher(PathMsg, 'keyframe/path', kf_qos)
        self.create_service(Trigger, '~/reset', self._on_reset)
        self.create_service(Trigger, '~/save_map', self._on_save_map)
        # Global BA takes seconds: its own group keeps the other callbacks running.
        self.create_service(Trigger, '~/optimize', self._on_optimize,
                            callback_group=MutuallyExclusiveCallbackGroup())
        self.create_timer(1.0, self._check_inputs)
        if cfg.diagnostics_period_s > 0:
            self.create_timer(cfg.diagnostics_period_s, self.publish_diagnostics)
        self._spare: TrackerProcess | None = None
        self._spawn_core()
        self._worker = threading.Thread(target=self._work, name='tracker-worker', daemon=True)
        self._worker.start()
        self.get_logger().info(
            f'tracker waiting for {cfg.color_topic}, {cfg.depth_topic}, '
            f'{cfg.camera_info_topic} ({"approximate" if cfg.approx_sync else "exact"} sync)')

    def _on_params(self, changes: dict) -> None:
        live = {k: v for k, v in changes.items() if k in LIVE_PARAMETERS}
        if live:
            self.node_cfg = dataclasses.replace(self.node_cfg, **live)
            self.warnings.period_s = self.node_cfg.warn_period_s

    # --- input callbacks (never block) -------------------------------------------------------
    def _on_info(self, msg: CameraInfo) -> None:
        with self._sync_lock:
            self.camera_info = msg
            waiting, self._waiting_info = self._waiting_info, []
            self._enqueue(waiting)

    def _on_color(self, msg: Image) -> None:
        with self._sync_lock:     # held while queueing too, so frames keep stamp order
            self.counts['color_in'] += 1
            self._enqueue(self.sync.add_color(stamp_to_ns(msg.header.stamp), msg))

    def _on_depth(self, msg: Image) -> None:
        with self._sync_lock:
            self.counts['depth_in'] += 1
            self._enqueue(self.sync.add_depth(stamp_to_ns(msg.header.stamp), msg))

    def _enqueue(self, pairs) -> None:
        """Queue synchronised pairs for the worker (caller holds `_sync_lock`)."""
        for ns, color, depth in pairs:
            info = self.camera_info
            if info is None:
                # Hold a few frames: camera_info often arrives just after the first
                # images; beyond queue_size the oldest is dropped and counted.
                self._waiting_info.append((ns, color, depth))
                if len(self._waiting_info) > self.node_cfg.queue_size:
                    self._waiting_info.pop(0)
                    self.counts['frames_dropped_no_camera_info'] += 1
                self.warnings.warn('missing_camera_info',
                                   f'no camera_info on {self.node_cfg.camera_info_topic} '
                                   'yet; holding frames until it arrives')
                continue
            with self._lock:
                if self._last_stamp_ns is not None and ns <= self._last_stamp_ns:
                    self.warnings.warn(*stamp_not_after(ns * 1e-9, self._last_stamp_ns * 1e-9),
                                       stamp=ns * 1e-9)
                    continue
                self._last_stamp_ns = ns
                self.counts['frames_in'] += 1
                while len(self._queue) >= self.node_cfg.max_pending_frames:
                    self._queue.popleft()
                    self.warnings.warn('frames_dropped_behind',
                                       'tracker falls behind the camera; dropping the '
                                       'oldest queued frame (latest wins)')
                self._queue.append((ns, color, depth, info, time.monotonic()))
                self._lock.notify()

    def _check_inputs(self) -> None:
        if self.camera_info is None and self.counts['frames_in'] == 0 and (
                self.counts['color_in'] or self.counts['depth_in']):
            self.warnings.warn('missing_camera_info',
                               f'images arrive but no camera_info on '
                               f'{self.node_cfg.camera_info_topic}; still waiting')
        self._publish_state()

    # --- worker --------------------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            with self._lock:
                if not self._queue and not self._stop and not self._in_flight:
                    self._lock.wait(0.5)
                if self._stop:
                    return
                item = self._queue.popleft() if self._queue else None
                upcoming = self._queue[0] if self._queue else None
                self._busy = True
            try:
                if item is None and self._in_flight:
                    self._collect()
                elif item is None:
                    self._poll_corrections()
                else:
                    self._process(*item, upcoming=upcoming)
            except Exception as exc:  # noqa: BLE001 - a bad frame must not kill the node
                where = traceback.extract_tb(exc.__traceback__)[-1]
                self.warnings.warn('tracker_error', f'tracking failed on a frame: {exc!r} '
                                   f'({Path(where.filename).name}:{where.lineno})')
            finally:
                with self._lock:
                    self._busy = False
                    self._lock.notify_all()

    def wait_idle(self, timeout_s: float) -> bool:
        """Block until every queued frame is tracked and published; False on timeout."""
        end = time.monotonic() + timeout_s
        with self._lock:
            while self._queue or self._busy or self._in_flight:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._lock.wait(min(left, 0.1))
        return True

    def _process(self, ns: int, color_msg: Image, depth_msg: Image, info: CameraInfo,
                 t_in: float | None = None, upcoming: tuple | None = None) -> None:
        item = (ns, color_msg, depth_msg, info, t_in)
        ahead, self._ahead = self._ahead, None
        if ahead is not None and all(a is b for a, b in zip(ahead[0][:4], item[:4])):
            frame = ahead[1]                # converted (and any problem reported) already
        else:
            frame = self._to_frame(ns, color_msg, depth_msg, info)
        if frame is None:
            return
        # A frame already queued behind this one: the tracker extracts its features while
        # it fits this one (Tracker.track's next_frame). One that is dropped before its
        # turn (latest wins) only costs that extraction.
        next_frame = None
        if upcoming is not None:
            next_frame = self._to_frame(*upcoming[:4])
            if next_frame is not None:     # numbered as the frame after this one
                next_frame = dataclasses.replace(next_frame, index=frame.index + 1)
            self._ahead = (upcoming, next_frame)
            if next_frame is not None and next_frame.camera != frame.camera:
                next_frame = None
        if self.tracker is None:
            self.tracker = self._new_tracker(frame.camera)
        elif frame.camera != self.tracker.input_camera:
            self.warnings.warn('camera_changed',
                               f'camera_info changed to {frame.camera} mid-run; frames '
                               'dropped (call ~/reset to start over with it)')
            return
        if not isinstance(self.tracker, TrackerProcess):
            self._finish(frame.stamp, self.tracker.track(frame, next_frame), t_in)
            return
        # Two frames in the tracker's process: it starts on this one as soon as it is done
        # with the one before, whose outputs this thread then publishes.
        with_map = self._map_due_at(len(self._in_flight) + 1) and any(self._map_listeners())
        pending = self.tracker.submit(frame, next_frame, with_map=with_map)
        self._in_flight.append((frame.stamp, pending, t_in))
        if len(self._in_flight) > 1 or upcoming is None:
            self._collect()

    def _collect(self) -> None:
        """Wait for the oldest frame in the tracker's process; publish its outputs."""
        stamp, pending, t_in = self._in_flight.popleft()
        self._finish(stamp, pending.result(), t_in)

    def _finish(self, stamp: float, result, t_in: float | None) -> None:
        self.counts['frames_tracked'] += 1
        self.track_time_s += result.time_ms / 1e3
        self.last_state = result.state
        self._last_message = result.message
        problem = track_result_warning(result)
        if problem is not None:
            self.warnings.warn(*problem, stamp=stamp)
        self._publish_keyframes()
        self._publish_frame(stamp, result)
        if t_in is not None:
            self._latency[0] += time.monotonic() - t_in
            self._latency[1] += 1

    def _map_due_at(self, n: int) -> bool:
        """Whether publishing the n-th frame from now publishes the map (~/path, ...)."""
        return (self._frames_since_map + n) % self.node_cfg.publish_map_every_n == 0

    def _spawn_core(self) -> None:
        """Keep a started core process ready for the next tracker (`tracker_process`)."""
        # It starts with the node (and at a reset), so its imports are done before the
        # first frame (the camera, from camera_info, comes with that frame).
        if not self.node_cfg.tracker_process:
            self._drop_spare()
        elif self._spare is None:
            try:
                self._spare = TrackerProcess()
            except TrackerProcessError as exc:
                self.get_logger().warning(f'{exc}; tracking in this process instead')

    def _drop_spare(self) -> None:
        if self._spare is not None:
            self._spare.shutdown()
            self._spare = None

    def _new_tracker(self, camera):
        # Skips are reported as node warnings (track_result_warning), not by the core.
        spare, self._spare = self._spare, None
        if self.node_cfg.tracker_process:
            try:
                core = spare if spare is not None and not spare.failed else TrackerProcess()
                core.start(camera, self.tracker_cfg, warn_skips=False)
                return core
            except TrackerProcessError as exc:
                self.get_logger().warning(f'{exc}; tracking in this process instead')
        tracker = Tracker(camera, self.tracker_cfg)
        tracker.warn_skips = False
        return tracker

    def _poll_corrections(self) -> None:
        # Local BA runs on the tracker's own thread and may finish after the last frame.
        if self.tracker is not None:
            self._publish_keyframes()

    def _to_frame(self, ns, color_msg, depth_msg, info) -> RGBDFrame | None:
        if color_msg.encoding not in COLOR_ENCODINGS:
            self.warnings.warn('bad_encoding', f'colour encoding {color_msg.encoding!r} is '
                               f'not one of {COLOR_ENCODINGS}; frame dropped')
            return None
        if depth_msg.encoding not in DEPTH_ENCODINGS:
            self.warnings.warn('bad_encoding', f'depth encoding {depth_msg.encoding!r} is '
                               f'not one of {DEPTH_ENCODINGS}; frame dropped')
            return None
        try:
            camera = messages.camera_info_to_camera(info)
            color = msg_to_image(color_msg)
            depth = msg_to_image(depth_msg)
        except ValueError as exc:
            self.warnings.warn('bad_image', f'cannot decode a frame: {exc}; dropped')
            return None
        if color.ndim == 2:
            color = np.repeat(color[..., None], 3, axis=2)
        if color.shape[:2] != depth.shape or color.shape[:2] != (camera.height, camera.width):
            self.warnings.warn('size_mismatch',
                               f'colour {color.shape[1]}x{color.shape[0]}, depth '
                               f'{depth.shape[1]}x{depth.shape[0]} and camera_info '
                               f'{camera.width}x{camera.height} disagree; frame dropped')
            return None
        bad = _count_invalid_depth(depth_msg)
        if bad:
            self.warnings.warn('invalid_depth', f'{bad} depth pixels are NaN, inf or '
                               'negative; treated as invalid')
        undistort = self._undistorter_for(camera, info)
        if undistort is not None:
            # Tracking and mapping model a pinhole camera: the images of K without D.
            color, depth = undistort.images(color, depth)
        return RGBDFrame(stamp=ns * 1e-9, color=color, depth=depth, camera=camera,
                         index=self.counts['frames_tracked'])

    def _undistorter_for(self, camera, info: CameraInfo):
        key = (camera, info.distortion_model, tuple(float(v) for v in info.d))
        if key != self._undistort_key:
            self._undistort_key = key
            try:
                self._undistorter = undistorter_for(camera, info.distortion_model, key[2])
            except ValueError as exc:
                self._undistorter = None
                self.warnings.warn('distortion_ignored', f'camera_info distortion is not '
                                   f'usable ({exc}); images are used as they are')
        return self._undistorter

    # --- output --------------------------------------------------------------------------------
    def _publish_keyframes(self) -> None:
        with self._publish_lock:
            for kf in self.tracker.pop_keyframes():
                self._sent_kf_ids.add(kf.id)
                for part, msg in messages.keyframe_to_messages(
                        kf, self.node_cfg.world_frame).items():
                    self.pub_bundle[part].publish(msg)
                self.counts['keyframes_sent'] += 1
            corrections = self.tracker.pop_pose_corrections()
            if corrections:
                self._correct_odom()
            if corrections or self.counts['keyframes_sent'] > self._kf_path_sent_for:
                self._kf_path_sent_for = self.counts['keyframes_sent']
                self.publish_keyframe_path()

    def publish_keyframe_path(self) -> None:
        """Publish every sent keyframe's pose (after BA) by keyframe id (`keyframe_topics`)."""
        sent = {i: p for i, p in self.keyframe_poses().items() if i in self._sent_kf_ids}
        if not sent:
            return
        self.pub_kf_path.publish(messages.keyframe_path_msg(sent, self.node_cfg.world_frame))
        self.counts['kf_paths_sent'] += 1

    def keyframe_poses(self) -> dict:
        """Return {keyframe id: (stamp, T_wc)} of the tracker's keyframes ({} before a frame)."""
        return self.tracker.keyframe_poses() if self.tracker is not None else {}

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Return the stamps [N] and poses T_wc [N, 4, 4] of every tracked frame."""
        if self.tracker is None:
            return np.zeros(0), np.zeros((0, 4, 4))
        return self.tracker.trajectory()

    def close_tracker(self) -> bool:
        """Stop the tracker's back-end threads (no frame comes any more); False if none ran."""
        if self.tracker is None:
            return False
        self.tracker.close()
        return True

    def _correct_odom(self) -> None:
        # BA moved the latest frame: that jump goes into map -> odom (REP 105), odom -> base
        # stays continuous.
        if self._prev_pose is None:
            return
        stamps, poses = self.tracker.trajectory(last=2)
        # The frame last published: the last one, or the one before where the tracker's
        # process is a frame further already.
        at = np.flatnonzero(np.abs(stamps - self._prev_pose[0]) <= 1e-6)
        if not len(at):
            return
        now = poses[at[-1]]
        before = self._prev_pose[1]
        self.frames.correct(before, now)
        self._prev_pose = (self._prev_pose[0], now)
        cfg = self.node_cfg
        self.tf.send([messages.transform_stamped(self.frames.T_map_odom, self._prev_pose[0],
                                                 cfg.map_frame, cfg.odom_frame)])

    def _publish_frame(self, stamp: float, result) -> None:
        cfg = self.node_cfg
        if result.state != 'skipped':
            self._update_extrinsic()
            T_map_cam = self.frames.camera_in_map(result.T_wc)
            prev = None
            if self._prev_pose is not None:
                prev = (self._prev_pose[0], self.frames.camera_in_map(self._prev_pose[1]))
            self.pub_pose.publish(messages.pose_stamped(T_map_cam, stamp, cfg.map_frame))
            self.pub_odom.publish(messages.odometry_msg(T_map_cam, stamp, cfg.map_frame,
                                                        cfg.camera_optical_frame, prev))
            self._prev_pose = (stamp, result.T_wc)
            T_map_odom, T_odom_base = self.frames.track(result.T_wc)
            if self.tf.enabled:
                self.tf.send([
                    messages.transform_stamped(T_map_odom, stamp, cfg.map_frame, cfg.odom_frame),
                    messages.transform_stamped(T_odom_base, stamp, cfg.odom_frame,
                                               cfg.base_frame)])
        self._frames_since_map += 1
        if self._frames_since_map >= cfg.publish_map_every_n:
            self.publish_map(stamp)
        self._publish_state()

    def _send_static_tf(self) -> None:
        cfg = self.node_cfg
        now = self.get_clock().now().to_msg()
        static = [messages.transform_stamped(self.frames.world_in_map, now, cfg.map_frame,
                                             cfg.world_frame)]
        if cfg.publish_camera_tf:
            static.append(messages.transform_stamped(self.frames.T_base_cam, now,
                                                     cfg.base_frame, cfg.camera_optical_frame))
        self.tf.send_static(static)

    def _update_extrinsic(self) -> None:
        # publish_camera_tf false: a robot description publishes base -> camera. Read it
        # at the first frame (the map frame is fixed from then on); without it, warn once
        # and keep the base_to_camera_* parameters.
        if not self._extrinsic_from_tf:
            return
        self._extrinsic_from_tf = False
        cfg = self.node_cfg
        T = self.tf.lookup(cfg.base_frame, cfg.camera_optical_frame)
        if T is None:
            self.get_logger().warning(
                f'no TF {cfg.base_frame} -> {cfg.camera_optical_frame} at the first frame '
                '(publish_camera_tf is false); using the base_to_camera_* parameters')
            return
        self.frames = Rep105Frames(T)
        self._send_static_tf()

    def publish_map(self, stamp: float | None = None) -> None:
        """Publish ~/path, ~/lines and ~/map_points of the current map (in map_frame).

        Each is built only while it has a subscriber (a tool like RViz): a large map
        costs tens of milliseconds a publication, which nobody listening should pay.
        """
        if self.tracker is None:
            return
        self._frames_since_map = 0
        path, lines, points = self._map_listeners()
        if not (path or lines or points):
            return
        fid = self.node_cfg.map_frame
        if path or stamp is None:
            stamps, poses = self.tracker.trajectory()
            if stamp is None:
                stamp = float(stamps[-1]) if len(stamps) else 0.0
            if path and len(stamps):
                self.pub_path.publish(self._path_builder.build(
                    stamps, self.frames.camera_in_map(poses), fid))
        if lines:
            self.pub_lines.publish(messages.line_markers(
                self.frames.points_in_map(self.tracker.line_map()), stamp, fid))
        if points:
            self.pub_points.publish(messages.xyz_cloud(
                self.frames.points_in_map(self.tracker.map_points()), stamp, fid))

    def _map_listeners(self) -> tuple[bool, bool, bool]:
        """Whether ~/path, ~/lines and ~/map_points each have a subscriber."""
        return tuple(pub.get_subscription_count() > 0
                     for pub in (self.pub_path, self.pub_lines, self.pub_points))

    def optimize(self) -> dict:
        """Run the tracker's global BA now, then publish the moved keyframes and path.

        Raises:
            ValueError: nothing tracked yet.
        """
        if self.tracker is None:
            raise ValueError('nothing tracked yet')
        report = self.tracker.optimize_global()
        self._publish_keyframes()      # the corrections: keyframe/path, map -> odom
        self.publish_map()
        return report

    def publish_diagnostics(self) -> None:
        """Publish the tracker's status on /diagnostics (levels: diagnostics module)."""
        now = self.get_clock().now()
        t = now.nanoseconds * 1e-9
        state = self.state()
        lat_sum, lat_n = self._latency
        self._latency = [0.0, 0]
        prev_t, prev_state = self._diag_prev or (None, None)
        elapsed = t - prev_t if prev_t is not None else self.node_cfg.diagnostics_period_s
        cfg = self.node_cfg
        status = diagnostics.tracker_status(
            state, prev_state, elapsed, self.get_fully_qualified_name(),
            (cfg.color_topic, cfg.depth_topic, cfg.camera_info_topic),
            latency_ms=1e3 * lat_sum / lat_n if lat_n else None)
        self._diag_prev = (t, state)
        publish_unless_shutting_down(self, self.pub_diag,
                                     messages.diagnostic_array(now.to_msg(), [status]))

    def state(self) -> dict:
        """Return what ~/state publishes: tracking state, counters and warning counts."""
        stats = dict(self.tracker.stats) if self.tracker is not None else {}
        sync = self.sync.counters
        return {'state': self.last_state, 'message': self._last_message,
                'counts': dict(self.counts), 'warnings': self.warnings.snapshot(),
                'sync': {'matched': sync.matched, 'dropped_color': sync.dropped_color,
                         'dropped_depth': sync.dropped_depth, 'duplicate': sync.duplicate,
                         'pending': list(self.sync.pending())},
                'tracker': {k: v for k, v in stats.items()
                            if isinstance(v, (int, float, str, bool))}}

    def _publish_state(self) -> None:
        publish_unless_shutting_down(self, self.pub_state,
                                     String(data=json.dumps(self.state())))

    # --- services ------------------------------------------------------------------------------
    def _on_reset(self, request, response):
        with self._sync_lock, self._lock:
            self._queue.clear()
            while self._busy:
                self._lock.wait(0.1)
            self._ahead = None
            self.node_cfg = params.read_config(self, TrackerNodeConfig)
            self.tracker_cfg = params.read_config(self, TrackerConfig)
            self._end_tracker()
            self.tracker = None
            self._in_flight.clear()          # the old map's last frames: not published
            self._spawn_core()
            self._sent_kf_ids.clear()       # the next tracker numbers keyframes from 0 again
            self.sync.clear()
            self._last_stamp_ns = None
            self._prev_pose = None
            self.frames = Rep105Frames(camera_extrinsic(self.node_cfg))
            self._extrinsic_from_tf = self.tf.enabled and not self.node_cfg.publish_camera_tf
            self.last_state = 'waiting'
            self.counts['resets'] += 1
        response.success = True
        response.message = 'tracker reset; the next frame starts a new map'
        return response

    def _on_save_map(self, request, response):
        try:
            paths = self.save_map(self.node_cfg.output_dir)
        except (OSError, ValueError) as exc:
            response.success, response.message = False, f'save_map failed: {exc}'
            return response
        response.success = True
        response.message = ' '.join(str(p) for p in paths)
        return response

    def _on_optimize(self, request, response):
        try:
            report = self.optimize()
        except (ValueError, RuntimeError) as exc:
            response.success, response.message = False, f'optimize failed: {exc}'
            return response
        response.success = bool(report.get('ok', False))
        response.message = json.dumps(report, default=str)
        return response

    def save_map(self, out_dir: str | Path) -> list[Path]:
        """Write trajectory.txt (TUM, every tracked frame) and lines.txt; return the paths."""
        from mmdslam_ros.evaluation.trajectory import write_tum_trajectory
        if self.tracker is None:
            raise ValueError('nothing tracked yet')
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        stamps, poses = self.tracker.trajectory()
        traj = out / 'trajectory.txt'
        write_tum_trajectory(traj, stamps, poses)
        lines = out / 'lines.txt'
        np.savetxt(lines, self.tracker.line_map().reshape(-1, 6), fmt='%.6f',
                   header='x1 y1 z1 x2 y2 z2 (world, metres), one 3D line segment per row')
        return [traj, lines]

    def destroy_node(self):
        """Stop the worker (after the frame in hand) and the tracker's threads."""
        with self._lock:
            self._stop = True
            self._lock.notify_all()
        self._worker.join(timeout=30.0)
        self._end_tracker()
        self._drop_spare()
        return super().destroy_node()

    def _end_tracker(self) -> None:
        # Stops the back end's threads, and the tracker's process where it has one; its
        # trajectory and keyframe poses stay readable.
        if self.tracker is None:
            return
        self.tracker.close()
        if isinstance(self.tracker, TrackerProcess):
            self.tracker.trajectory()
            self.tracker.keyframe_poses()
            self.tracker.shutdown()


def camera_extrinsic(cfg: TrackerNodeConfig) -> np.ndarray:
    """Return T_base_cam [4, 4] of the base_to_camera_* parameters."""
    return transform_from_xyz_rpy(cfg.base_to_camera_x, cfg.base_to_camera_y,
                                  cfg.base_to_camera_z, cfg.base_to_camera_roll,
                                  cfg.base_to_camera_pitch, cfg.base_to_camera_yaw)


def _count_invalid_depth(msg: Image) -> int:
    if msg.encoding != '32FC1' or msg.step != 4 * msg.width:
        return 0
    dtype = '>f4' if msg.is_bigendian else '<f4'
    # A view of the message buffer: the frame's own decode already made one copy.
    d = np.frombuffer(msg.data, dtype=dtype, count=msg.width * msg.height)
    return int(np.count_nonzero(~np.isfinite(d) | (d < 0)))


# --- entry points ---------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add `mmdslam tracker` options: a parameter file and pass-through ROS arguments."""
    add_node_arguments(parser, 'tracker')


def run(args: argparse.Namespace) -> int:
    """Run the tracker node (`mmdslam tracker`)."""
    return spin_node(TrackerNode, ros_argv(args))


def main(argv: list[str] | None = None) -> int:
    """Console entry point `tracker` (accepts --ros-args ...)."""
    return spin_node(TrackerNode, argv)


if __name__ == '__main__':
    raise SystemExit(main())

"""The point-line RGB-D tracker (paper §III-A): initialise, track, decide keyframes.

Per frame: extract ORB points and EDLines+LBD lines, predict the pose with a constant
velocity model, match the local map (landmarks of the keyframes covisible with the
reference keyframe) by projection, and refine the pose with the four error terms of
eqs. 1-6 (point 2D / point RGB-D / line 2D / line 3D) under Huber with chi-square
outlier rounds. Keyframes are decided ORB-SLAM-style and handed to the back end
(`backend.BackEnd`: local BA of eq. 7, loop closing, global BA, on its threads or
inline), whose pose corrections the tracker passes on. When too few inliers remain the
tracker is lost and relocalises against keyframes without a new map.

Frames are stored relative to their reference keyframe, so BA corrections of the
keyframes move the whole trajectory, as in ORB-SLAM.

A sensor whose colour and depth come from two cameras (Kinect v1) is tracked in the
colour camera (`color_registration`): depth is warped into the colour image with the map
of `mmdslam_ros.registration`, given or estimated on the first frame.
"""
from __future__ import annotations

import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from mmdslam_ros import registration
from mmdslam_ros.camera import Camera
from mmdslam_ros.frame import RGBDFrame
from mmdslam_ros.geometry import se3_exp, se3_inverse, se3_log, transform_points
from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.tracking import line_reliability, native
from mmdslam_ros.tracking.ba_problem import PoseObservations, refine_pose
from mmdslam_ros.tracking.backend import BackEnd
from mmdslam_ros.tracking.config import TrackerConfig, TrackingConfig
from mmdslam_ros.tracking.features import (
    FeatureExtractor,
    FrameFeatures,
    LineFeatures,
    clean_depth,
)
from mmdslam_ros.tracking.landmarks import Map, MapKeyframe
from mmdslam_ros.tracking.local_mapping import create_landmarks
from mmdslam_ros.tracking.matching import match_by_projection, match_lines
from mmdslam_ros.tracking.relocalisation import relocalise

STATES = ('initialised', 'ok', 'lost', 'relocalised', 'skipped')
# A velocity measured over one time step predicts at most this many steps ahead: beyond,
# a gap in the stream (a dropout of seconds) is no longer bridged by constant velocity.
MAX_EXTRAPOLATION = 5.0


def orthonormalise(T: np.ndarray) -> np.ndarray:
    """Project the rotation of a 4x4 transform back onto SO(3) (SVD).

    Poses are chained every frame (velocity model, frames relative to keyframes); without
    this, round-off in R grows geometrically and the pose turns into a similarity.
    """
    U, _, Vt = np.linalg.svd(T[:3, :3])
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return out


@dataclass
class TrackResult:
    """The outcome of tracking one frame."""

    stamp: float
    T_wc: np.ndarray           # [4, 4] camera-to-world estimate (last good pose if lost)
    state: str                 # one of STATES
    is_keyframe: bool
    keyframe_id: int | None    # the new keyframe's id when is_keyframe
    n_points: int              # point inliers of the pose fit
    n_lines: int               # line inliers of the pose fit
    time_ms: float
    message: str = ''


@dataclass
class _FrameState:
    """What tracking one frame yields: pose, matches and their inlier flags."""

    T_cw: np.ndarray
    point_lm: np.ndarray       # [N] map point id per keypoint (-1 none), inliers only
    line_lm: np.ndarray        # [M] map line id per segment (-1 none), inliers only
    n_points: int
    n_lines: int


class Tracker:
    """Track RGB-D frames of one camera against a point-line map."""

    def __init__(self, camera: Camera, config: TrackerConfig = TrackerConfig()):
        """Create a tracker for `camera` images; the back end's threads start if configured.

        Raises:
            ValueError: `config.color_registration` is not 'off', 'auto' or 'fixed'.
        """
        self.input_camera = camera
        self.cfg = config
        self.px = camera.width / 640.0
        self.color_model, self._estimate_pending = self._initial_color_model(
            camera, config.tracking)
        # Features are tracked in the colour image, so the tracker's camera is the colour
        # camera: the given one unless the sensor's two images are not registered.
        self.camera = self.color_model.color_camera(camera)
        self.extractor = FeatureExtractor(self.camera, config.features)
        self.backend: BackEnd | None = None
        self._prefetch_pool: ThreadPoolExecutor | None = None
        self._prefetch: tuple | None = None          # (next frame, Future of its _prepare)
        # Build (or load) the C++ kernels now: a first build takes seconds, which belong to
        # start-up, not to the first frame's tracking time.
        native.is_available()
        self.reset()

    # --- lifecycle -----------------------------------------------------------------------
    def reset(self) -> None:
        """Drop the map and trajectory; the next frame initialises a new map."""
        self.close()
        self.map = Map()
        cfg = self.cfg
        self.backend = BackEnd(self.map, self.camera, ba=cfg.ba, loop=cfg.loop,
                               dense=cfg.dense, matching=cfg.matching,
                               depth_min=cfg.tracking.depth_min)
        self._pred_ref = (0, None, np.eye(4))       # (map epoch, ref id, T_wc) at prediction
        self._initialised = False
        self._lost = False
        self._ref_kf: int | None = None
        self._last_rel: np.ndarray | None = None    # T_ref_c of the last tracked frame
        self._velocity = np.eye(4)                  # T_c(k) c(k-1)
        self._velocity_known = False                # measured between two tracked frames
        self._velocity_dt = 0.0                     # seconds it spans (stamp(k) - stamp(k-1))
        self._last_stamp: float | None = None
        self._prev_depth: np.ndarray | None = None
        self._sensor_depth: np.ndarray | None = None  # this frame's depth before registration
        self._stale = False
        self._frames_since_kf = 0
        self._frames: list[tuple[float, int, np.ndarray]] = []
        self._records: list[Keyframe] = []
        # Skipped frames warn (warnings.warn) unless the caller reports result.message
        # itself (the tracker node): warnings.catch_warnings around track() would not be
        # thread-safe on a worker thread.
        self.warn_skips = True
        self.stats = {'frames': 0, 'keyframes': 0, 'lost': 0, 'relocalised': 0, 'skipped': 0,
                      'ba_runs': 0, 'mean_ba_ms': 0.0, 'lines_matched': 0,
                      'line_residuals': 0, 'loops_detected': 0, 'loops_accepted': 0,
                      'loops_rejected': 0, 'global_ba_count': 0, 'global_ba_ms': 0.0,
                      'stale_depth': 0, 'prefetched': 0}

    @staticmethod
    def _initial_color_model(camera: Camera, cfg: TrackingConfig):
        mode = cfg.color_registration
        if mode not in ('off', 'auto', 'fixed'):
            raise ValueError(f"TrackerConfig.color_registration is {mode!r}: expected 'off', "
                             "'auto' or 'fixed'")
        identity = registration.ColorModel(_fx=camera.fx, _fy=camera.fy)
        if mode != 'fixed':
            return identity, mode == 'auto'
        if not (np.isfinite(cfg.color_scale) and 0.5 <= cfg.color_scale <= 2.0):
            raise ValueError(f'TrackerConfig.color_scale is {cfg.color_scale}: expected the '
                             'ratio of the colour to the given focal length, in [0.5, 2]')
        px = camera.width / 640.0
        return registration.ColorModel(float(cfg.color_scale), cfg.color_shift_x * px,
                                       cfg.color_shift_y * px, 0.0, 0.0, camera.fx,
                                       camera.fy), False

    def _estimate_color_model(self, color: np.ndarray, depth: np.ndarray) -> None:
        """Estimate the colour/depth registration on the first frame ('auto').

        Edges of colour and depth are aligned (`registration.estimate`); a registered
        sensor comes out as the identity and changes nothing. Otherwise the tracker
        switches to the colour camera before it builds its map.
        """
        self._estimate_pending = False
        model = registration.estimate(color, depth, self.input_camera)
        if model.is_identity:
            return
        stats = dict(self.stats)
        self.color_model = model
        self.camera = model.color_camera(self.input_camera)
        self.extractor = FeatureExtractor(self.camera, self.cfg.features)
        self.reset()
        self.stats.update(stats)

    def close(self) -> None:
        """Stop the back end's threads (after their queued keyframes) and the prefetch."""
        self._take_prefetched(None)
        if self._prefetch_pool is not None:
            self._prefetch_pool.shutdown()
            self._prefetch_pool = None
        if self.backend is not None:
            self.backend.close()
            self._after_mapping()

    def optimize_global(self) -> dict:
        """Run global BA, then the dense keyframe edges, now (blocking; eq. 7).

        The new keyframe poses reach the mapper through `pop_pose_corrections`.

        Returns:
            The report of `BackEnd.optimize_global` (ok, keyframes, points, lines,
            iterations, initial_cost, final_cost, time_ms, message, dense).
        """
        report = self.backend.optimize_global()
        self._after_mapping()
        return report

    # --- public queries --------------------------------------------------------------------
    def pop_keyframes(self) -> list[Keyframe]:
        """Return the keyframe records made since the last call."""
        out, self._records = self._records, []
        return out

    def pop_pose_corrections(self) -> dict[int, np.ndarray] | None:
        """Return {keyframe id: T_wc} of all keyframes after the BAs since the last call."""
        return self.backend.pop_corrections()

    def keyframe_poses(self) -> dict[int, tuple[float, np.ndarray]]:
        """Return {keyframe id: (stamp, T_wc)} of every keyframe (culled ones included)."""
        with self.map.lock:
            return self.map.all_poses()

    def map_points(self) -> np.ndarray:
        """Return the alive map points [N, 3] (world)."""
        with self.map.lock:
            pts = self.map.points
            return pts.pos[pts.alive].copy()

    def line_ids(self) -> np.ndarray:
        """Return the ids [M] of the alive map lines (rows of `line_map`)."""
        with self.map.lock:
            return np.flatnonzero(self.map.lines.alive)

    def line_map(self) -> np.ndarray:
        """Return the alive 3D line segments [M, 2, 3] (world)."""
        with self.map.lock:
            ln = self.map.lines
            return np.stack([ln.P[ln.alive], ln.Q[ln.alive]], axis=1).copy()

    def trajectory(self, last: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Return stamps [N] and T_wc [N, 4, 4] of every tracked frame (after BA), or of
        the `last` ones only (the cost is per frame returned)."""
        frames = self._frames if last is None else self._frames[max(0, len(self._frames) - last):]
        with self.map.lock:
            poses = [self.map.pose_wc(ref) @ rel for _, ref, rel in frames]
        stamps = np.array([s for s, _, _ in frames])
        return stamps, (np.array(poses) if poses else np.zeros((0, 4, 4)))

    # --- tracking ----------------------------------------------------------------------------
    def track(self, frame: RGBDFrame, next_frame: RGBDFrame | None = None) -> TrackResult:
        """Track one frame and return its pose and state (never raises on bad input).

        Args:
            frame: the frame to track.
            next_frame: the frame that will be tracked next, where the caller has it
                already (a file, a bag, a queue): its features are then extracted on a
                worker thread while this frame is matched and fitted, and the next call
                picks them up. Features do not depend on the pose, so the result is the
                same with or without it.
        """
        t0 = time.perf_counter()
        self.stats['frames'] += 1
        problem = self._check_frame(frame)
        prepared = self._take_prefetched(frame)
        if problem:
            return self._skip(frame, problem, t0)
        if prepared is None:
            prepared = self._prepare(frame)
        else:
            self.stats['prefetched'] += 1
        if next_frame is not None and self._initialised:
            job = self._prefetcher().submit(self._prefetch_job, next_frame)
            self._prefetch = (next_frame, job)
        if isinstance(prepared, str):
            return self._skip(frame, prepared, t0)
        depth, self._sensor_depth, feats = prepared
        self._last_stamp = frame.stamp
        stale = self._stale_depth(frame.depth)
        self._stale = False
        if stale and self._initialised:
            # The depth image repeats the previous one (a driver or dataset that re-sends
            # the last depth when a new one is late): it shows the scene from the last
            # pose, so this frame is tracked from its colour alone (eq. 1 / eq. 3 rows)
            # and makes no keyframe.
            self.stats['stale_depth'] += 1
            self._stale = True
            feats.points.depth[:] = 0.0
            feats = FrameFeatures(feats.points, LineFeatures.empty())
        if not self._initialised:
            return self._initialise(frame, feats, depth, t0)
        if self._lost:
            return self._try_relocalise(frame, feats, depth, t0)
        state = self._track_local_map(feats, stamp=frame.stamp)
        if state is None:
            self._lost = True
            result = self._try_relocalise(frame, feats, depth, t0)
            if result.state == 'lost':
                result.message = 'tracking lost: too few inliers; ' + result.message
            return result
        return self._accept(frame, feats, depth, state, 'ok', t0)

    def _prepare(self, frame: RGBDFrame):
        """Clean and register a frame's depth and extract its features.

        Returns (registered depth, sensor depth, FrameFeatures), or the reason to skip the
        frame. Reads only what is fixed once tracking has started (the colour model), so
        it may run on the prefetch thread (`track`'s `next_frame`).
        """
        tcfg = self.cfg.tracking
        depth = clean_depth(frame.depth, tcfg.depth_min, tcfg.depth_max)
        valid = np.count_nonzero(depth) / depth.size
        if valid < tcfg.min_valid_depth:
            return (f'frame {frame.index}: only {100 * valid:.1f}% of depth '
                    'pixels are valid (NaN, zero or out of range)')
        if self._estimate_pending and not self._initialised:
            self._estimate_color_model(np.ascontiguousarray(frame.color), depth)
        # Depth seen by another camera than colour: look it up where colour sees it. The
        # mapper gets keyframes as the sensor gave them (it registers them itself).
        sensor_depth = depth
        depth = registration.register_depth(depth, self.color_model, self.input_camera)
        gray = cv2.cvtColor(np.ascontiguousarray(frame.color), cv2.COLOR_RGB2GRAY)
        # Lines, their 3D fit and their LBD descriptors come from the extractor's worker
        # thread while ORB runs here (see FeatureExtractor.extract).
        feats = self.extractor.extract(gray, depth)
        n_depth = int(np.count_nonzero(feats.points.depth > 0))
        if len(feats.points) < tcfg.min_features or n_depth < tcfg.min_features // 2:
            return (f'frame {frame.index}: too few features '
                    f'({len(feats.points)} ORB, {n_depth} with depth)')
        return depth, sensor_depth, feats

    def _prefetch_job(self, frame: RGBDFrame):
        """`_prepare` on the prefetch thread, for a frame of the expected image sizes only
        (None otherwise: `track` checks and reports that frame itself)."""
        return None if self._check_images(frame) else self._prepare(frame)

    def _prefetcher(self) -> ThreadPoolExecutor:
        if self._prefetch_pool is None:
            self._prefetch_pool = ThreadPoolExecutor(1, thread_name_prefix='prefetch')
        return self._prefetch_pool

    def _take_prefetched(self, frame: RGBDFrame):
        """Return what the prefetch thread prepared for `frame`, or None.

        Always waits for a pending prefetch first: the extractor's detectors are used by
        one thread at a time. A prefetch of another frame (the caller changed its mind) is
        dropped; its exception, if any, is re-raised only when it was for this frame.
        """
        if self._prefetch is None:
            return None
        (pending, future), self._prefetch = self._prefetch, None
        if pending is not frame:
            future.exception()
            return None
        return future.result()

    def _stale_depth(self, depth: np.ndarray) -> bool:
        """Return whether `depth` equals the previous frame's depth (and remember it)."""
        depth = np.asarray(depth)
        prev, self._prev_depth = self._prev_depth, depth.copy()
        if prev is None or prev.shape != depth.shape:
            return False
        # A sparse grid of pixels tells almost every new frame apart at 1/64 of the cost.
        return (np.array_equal(prev[::8, ::8], depth[::8, ::8], equal_nan=True)
                and np.array_equal(prev, depth, equal_nan=True))

    def _check_images(self, frame: RGBDFrame) -> str:
        h, w = self.camera.height, self.camera.width
        color, depth = np.asarray(frame.color), np.asarray(frame.depth)
        if color.shape != (h, w, 3) or color.dtype != np.uint8:
            return (f'frame {frame.index}: colour is {color.shape} {color.dtype}, '
                    f'expected ({h}, {w}, 3) uint8')
        if depth.shape != (h, w):
            return f'frame {frame.index}: depth is {depth.shape}, expected ({h}, {w})'
        return ''

    def _check_frame(self, frame: RGBDFrame) -> str:
        problem = self._check_images(frame)
        if problem:
            return problem
        if self._last_stamp is not None and not frame.stamp > self._last_stamp:
            return (f'frame {frame.index}: stamp {frame.stamp:.6f} is not after the last '
                    f'tracked one {self._last_stamp:.6f}')
        return ''

    def _skip(self, frame: RGBDFrame, message: str, t0: float) -> TrackResult:
        self.stats['skipped'] += 1
        if self.warn_skips:
            warnings.warn(message, stacklevel=3)
        return TrackResult(frame.stamp, self._current_T_wc(), 'skipped', False, None, 0, 0,
                           self._elapsed(t0), message)

    @staticmethod
    def _elapsed(t0: float) -> float:
        return 1e3 * (time.perf_counter() - t0)

    def _current_T_wc(self) -> np.ndarray:
        if self._ref_kf is None or self._last_rel is None:
            return np.eye(4)
        with self.map.lock:
            return self.map.pose_wc(self._ref_kf) @ self._last_rel

    def _predict_locked(self, stamp: float) -> tuple[np.ndarray, float]:
        """Return the constant-velocity T_cw prediction for a frame at `stamp` and its span
        in velocity steps (`_motion`); call it holding `map.lock`.

        It remembers the map's frame the prediction is in (epoch, reference keyframe and
        its pose) in the same critical section as the caller's snapshot of the local map,
        so a loop correction or global BA landing afterwards is carried over exactly once
        (`_after_map_move`); one landing in between would have been carried twice.
        """
        T_ref = self.map.pose_wc(self._ref_kf).copy()
        self._pred_ref = (self.map.epoch, self._ref_kf, T_ref)
        motion, span = self._motion(stamp)
        return motion @ se3_inverse(T_ref @ self._last_rel), span

    def _motion(self, stamp: float) -> tuple[np.ndarray, float]:
        """The constant-velocity motion from the last tracked frame to one at `stamp`, and
        the motion prior's std factor.

        Constant in time, not per frame: a sensor that drops a frame (USB cameras do) or
        delivers one late moves the camera by more than one frame's motion, and the frame
        after such a gap by one again. The measured velocity is scaled along its geodesic
        to this frame's time step (at most MAX_EXTRAPOLATION of its own span), and the
        motion prior's stds grow by the same factor (never below 1).
        """
        if not self._velocity_known or not self._frames or self._velocity_dt <= 0:
            return self._velocity, 1.0
        ratio = (stamp - self._frames[-1][0]) / self._velocity_dt
        if not np.isfinite(ratio) or ratio <= 0 or abs(ratio - 1.0) < 1e-6:
            return self._velocity, 1.0      # even stamps: the measured motion as it is
        ratio = min(ratio, MAX_EXTRAPOLATION)
        return se3_exp(ratio * se3_log(self._velocity)), max(1.0, ratio)

    # --- initialisation and keyframes ---------------------------------------------------
    def _initialise(self, frame, feats: FrameFeatures, depth, t0) -> TrackResult:
        # Identity gauge: the first camera is the world frame (ATE aligns it later).
        T_wc = np.eye(4)
        n_pts, n_lines = len(feats.points), len(feats.lines)
        state = _FrameState(np.eye(4), np.full(n_pts, -1), np.full(n_lines, -1), 0, 0)
        kf = self._make_keyframe(frame, feats, depth, state, T_wc)
        self._initialised = True
        self._ref_kf = kf.id
        self._last_rel = np.eye(4)
        self._velocity = np.eye(4)
        self._velocity_known = False
        self._frames.append((frame.stamp, kf.id, np.eye(4)))
        self.backend.submit(kf)
        self._after_mapping()
        m = self.color_model
        note = ('' if m.is_identity else f'; depth registered to colour (focal x{m.scale:.3f}, '
                f'principal point shifted by ({m.tx:.1f}, {m.ty:.1f}) px)')
        return TrackResult(frame.stamp, T_wc, 'initialised', True, kf.id,
                           int(np.count_nonzero(kf.point_lm >= 0)),
                           int(np.count_nonzero(kf.line_lm >= 0)), self._elapsed(t0),
                           f'map initialised with {np.count_nonzero(kf.point_lm >= 0)} points '
                           f'and {np.count_nonzero(kf.line_lm >= 0)} lines' + note)

    def _make_keyframe(self, frame, feats, depth, state: _FrameState, T_wc) -> MapKeyframe:
        kf = MapKeyframe(self.map.new_keyframe_id(), frame.stamp, T_wc.copy(), feats,
                      state.point_lm.copy(), state.line_lm.copy(), frame.color, depth,
                      self.camera)
        with self.map.lock:
            create_landmarks(self.map, kf)
            kf.n_tracked = int(np.count_nonzero(kf.point_lm >= 0))
            kf.n_tracked_lines = int(np.count_nonzero(kf.line_lm >= 0))
            self.map.add_keyframe(kf)
            self._records.append(self._record(kf))
        self.stats['keyframes'] += 1
        self._frames_since_kf = 0
        return kf

    def _record(self, kf: MapKeyframe) -> Keyframe:
        pid = kf.point_lm[kf.point_lm >= 0]
        lid = kf.line_lm[kf.line_lm >= 0]
        pts, lns = self.map.points, self.map.lines
        # The colour camera shares the depth camera's pose (registration.ColorModel), so
        # the keyframe goes out in the sensor's camera with the sensor's depth: the mapper
        # trains and renders every sensor camera alike whether or not tracking registered.
        depth, camera = kf.depth, kf.camera
        if not self.color_model.is_identity and self._sensor_depth is not None:
            depth, camera = self._sensor_depth, self.input_camera
        return Keyframe(kf.id, kf.stamp, kf.color, depth, camera, kf.T_wc.copy(),
                        pid.astype(np.int64), pts.pos[pid].copy(), pts.color[pid].copy(),
                        lid.astype(np.int64),
                        np.stack([lns.P[lid], lns.Q[lid]], axis=1).reshape(-1, 2, 3))

    def _need_keyframe(self, state: _FrameState) -> bool:
        cfg = self.cfg.keyframes
        if self._stale or self._frames_since_kf < cfg.kf_min_frames:
            return False
        if self._frames_since_kf >= cfg.kf_max_frames:
            return True
        with self.map.lock:
            ref = self.map.keyframes[self.map.live_id(self._ref_kf)]
            min_obs = 1 if len(self.map.keyframes) == 1 else 2
            lm = ref.point_lm[ref.point_lm >= 0]
            ref_tracked = int(np.count_nonzero(self.map.points.n_obs[lm] >= min_obs))
            ref_lines = ref.n_tracked_lines
        if state.n_points < cfg.kf_ratio * ref_tracked:
            return True
        return (self.cfg.features.use_lines and ref_lines >= 10
                and state.n_lines < cfg.kf_line_ratio * ref_lines)

    def _accept(self, frame, feats, depth, state: _FrameState, label: str, t0) -> TrackResult:
        state.T_cw = orthonormalise(state.T_cw)
        kf = None
        # One critical section from carrying the pose into the map's current frame to
        # storing it relative to its reference keyframe (and making a keyframe at it): a
        # correction landing in between would leave this frame, and the keyframe made at
        # it, in the frame the map had before (a jump of the correction's size).
        with self.map.lock:
            T_wc = self._after_map_move(se3_inverse(state.T_cw), label)
            state.T_cw = se3_inverse(T_wc)
            last_T_wc = self._current_T_wc()
            self._velocity = (orthonormalise(state.T_cw @ last_T_wc) if label == 'ok'
                              else np.eye(4))
            self._velocity_known = label == 'ok'
            self._velocity_dt = frame.stamp - self._frames[-1][0] if self._frames else 0.0
            self._frames_since_kf += 1
            if self._need_keyframe(state) or label == 'relocalised':
                kf = self._make_keyframe(frame, feats, depth, state, T_wc)
                self._ref_kf = kf.id
            T_ref = self.map.pose_wc(self._ref_kf)
            self._last_rel = orthonormalise(se3_inverse(T_ref) @ T_wc)
            self._frames.append((frame.stamp, self._ref_kf, self._last_rel.copy()))
        kf_id = None if kf is None else kf.id
        if kf is not None:
            self.backend.submit(kf)     # outside the lock: local mapping takes it too
        self._after_mapping()
        return TrackResult(frame.stamp, T_wc, label, kf_id is not None, kf_id, state.n_points,
                           state.n_lines, self._elapsed(t0))

    def _after_map_move(self, T_wc: np.ndarray, label: str) -> np.ndarray:
        # A loop correction or global BA during this frame's fit moved the map under it:
        # carry the pose along with its reference keyframe.
        epoch, ref, T_ref_then = self._pred_ref
        with self.map.lock:
            if label != 'ok' or epoch == self.map.epoch or ref != self._ref_kf:
                return T_wc
            T_ref_now = self.map.pose_wc(ref)
        return orthonormalise(T_ref_now @ se3_inverse(T_ref_then) @ T_wc)

    def _after_mapping(self) -> None:
        self.stats.update(self.backend.stats())

    # --- matching and pose fit ------------------------------------------------------------------
    def _track_local_map(self, feats: FrameFeatures, T_cw_pred: np.ndarray | None = None,
                         kf_ids: list[int] | None = None, stamp: float = 0.0
                         ) -> _FrameState | None:
        """Match and fit against the local map (T_cw_pred None: the motion prediction for
        a frame at `stamp`, also the motion prior once the velocity is measured)."""
        cfg = self.cfg.matching
        prior = None                         # (predicted T_cw, std factor)
        with self.map.lock:
            if T_cw_pred is None:
                T_cw_pred, span = self._predict_locked(stamp)
                if self._velocity_known:
                    prior = (T_cw_pred, span)
            kf_ids = kf_ids or self.map.covisible(self._ref_kf, self.cfg.ba.local_window)
            pt_ids = self.map.local_points(kf_ids)
            P_w = self.map.points.pos[pt_ids]
            P_desc = self.map.points.desc[pt_ids]
            if self.cfg.features.use_lines:
                ln_ids = self.map.local_lines(kf_ids)
                L_P, L_Q = self.map.lines.P[ln_ids], self.map.lines.Q[ln_ids]
                L_desc = self.map.lines.desc[ln_ids]
                L_scale = line_reliability.info_scale(self.map.lines, ln_ids)
            else:
                ln_ids = np.zeros(0, np.int64)
        state = None
        for radius in (cfg.match_radius_coarse, 3 * cfg.match_radius_coarse):
            state = self._match_and_fit(feats, T_cw_pred, pt_ids, P_w, P_desc, radius * self.px,
                                        coarse=True, prior=prior)
            if state is not None:
                break
        if state is None:
            return None
        # Second pass: with a good pose, a tight radius finds many more correct matches.
        fine = self._match_and_fit(feats, state.T_cw, pt_ids, P_w, P_desc,
                                   cfg.match_radius_fine * self.px,
                                   lines=((ln_ids, L_P, L_Q, L_desc, L_scale) if len(ln_ids)
                                          else None),
                                   prior=prior)
        state = fine if fine is not None else state
        self._count_visibility(state.T_cw, pt_ids, P_w, state)
        return state

    def _match_and_fit(self, feats, T_cw, pt_ids, P_w, P_desc, radius, lines=None,
                       coarse=False, prior=None):
        cfg, cam = self.cfg.matching, self.camera
        min_inliers = self.cfg.tracking.min_inliers
        P_c = transform_points(T_cw, P_w)
        front = P_c[:, 2] > self.cfg.tracking.depth_min
        uv = np.full((len(P_c), 2), -1e6)
        uv[front] = cam.project(P_c[front])
        inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & \
            (uv[:, 1] < cam.height)
        sel = np.flatnonzero(inside)
        qi, ti, _ = match_by_projection(uv[sel], P_desc[sel], feats.points.uv, feats.points.desc,
                                        radius, cfg.match_max_hamming, cfg.match_ratio)
        qi = sel[qi]
        if len(qi) < min_inliers:
            return None
        obs = PoseObservations.from_points(P_w[qi], feats.points, ti)
        line_q = line_t = np.zeros(0, np.int64)
        if lines is not None:
            ln_ids, L_P, L_Q, L_desc, L_scale = lines
            line_q, line_t = self._match_lines(T_cw, L_P, L_Q, L_desc, feats)
            obs = obs.with_lines(L_P[line_q], L_Q[line_q], feats.lines, line_t, T_cw,
                                 None if L_scale is None else L_scale[line_q])
        if prior is not None:
            tcfg = self.cfg.tracking
            T_pred, factor = prior
            obs = obs.with_prior(T_pred, tcfg.motion_prior_sigma_m * factor,
                                 tcfg.motion_prior_sigma_deg * factor)
        T_new, p_in, l_in = refine_pose(T_cw, obs, cam, self.cfg.ba, coarse)
        n_pts = int(np.count_nonzero(p_in))
        if n_pts < min_inliers or not np.all(np.isfinite(T_new)):
            return None
        point_lm = np.full(len(feats.points), -1, np.int64)
        point_lm[ti[p_in]] = pt_ids[qi[p_in]]
        line_lm = np.full(len(feats.lines), -1, np.int64)
        if lines is not None and len(line_q):
            line_lm[line_t[l_in]] = lines[0][line_q[l_in]]
            self.stats['lines_matched'] += len(line_q)
            self.stats['line_residuals'] += int(np.count_nonzero(l_in))
        return _FrameState(T_new, point_lm, line_lm, n_pts, int(np.count_nonzero(l_in)))

    def _match_lines(self, T_cw, L_P, L_Q, L_desc, feats: FrameFeatures):
        cfg, cam = self.cfg.matching, self.camera
        if len(feats.lines) == 0 or len(L_P) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        Pc, Qc = transform_points(T_cw, L_P), transform_points(T_cw, L_Q)
        z_min = self.cfg.tracking.depth_min
        front = np.flatnonzero((Pc[:, 2] > z_min) & (Qc[:, 2] > z_min))
        if len(front) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        seg_pred = np.hstack([cam.project(Pc[front]), cam.project(Qc[front])])
        lines = feats.lines
        qi, ti, _ = match_lines(seg_pred, L_desc[front], lines.seg, lines.desc,
                                cfg.line_max_angle_deg, cfg.line_max_dist * self.px,
                                cfg.line_max_hamming, cfg.line_ratio)
        return front[qi], ti

    def _count_visibility(self, T_cw, pt_ids, P_w, state: _FrameState) -> None:
        cam = self.camera
        P_c = transform_points(T_cw, P_w)
        front = P_c[:, 2] > self.cfg.tracking.depth_min
        uv = np.full((len(P_c), 2), -1.0)
        uv[front] = cam.project(P_c[front])
        visible = front & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & \
            (uv[:, 1] < cam.height)
        found = state.point_lm[state.point_lm >= 0]
        with self.map.lock:
            np.add.at(self.map.points._cols['visible'], pt_ids[visible], 1)
            np.add.at(self.map.points._cols['found'], found, 1)

    # --- relocalisation -------------------------------------------------------------------------
    def _try_relocalise(self, frame, feats, depth, t0) -> TrackResult:
        found = relocalise(self.map, feats, self.camera, self.cfg.tracking, self.cfg.matching)
        if found is not None:
            kf_id, T_cw = found
            state = self._track_local_map(feats, T_cw,
                                          self.map.covisible(kf_id, self.cfg.ba.local_window))
            if state is not None and state.n_points >= self.cfg.tracking.reloc_min_inliers:
                self._lost = False
                self._ref_kf = kf_id
                self.stats['relocalised'] += 1
                result = self._accept(frame, feats, depth, state, 'relocalised', t0)
                result.message = f'relocalised against keyframe {kf_id}'
                return result
        self.stats['lost'] += 1  # frames spent lost
        return TrackResult(frame.stamp, self._current_T_wc(), 'lost', False, None, 0, 0,
                           self._elapsed(t0), 'relocalisation failed')

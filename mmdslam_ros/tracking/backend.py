"""The tracking back end: one owner for local mapping, loop closing and global BA.

As ORB-SLAM3's `System` owns `LocalMapping` and `LoopClosing`, `BackEnd` builds and owns
every job that optimises the keyframe map after the frame tracker has made a keyframe
(paper §III-A):

- local mapping (`local_mapping.LocalMapper`): landmark culling and the local BA of
  eq. 7 over the new keyframe's covisible window, then keyframe culling;
- loop closing (`loop_closing.LoopCloser`): each keyframe local mapping has finished is
  checked for a revisited place; a verified loop is corrected in a pose graph, its
  landmarks fused, and the map refined by global BA;
- global BA on request (`optimize_global`, eq. 7 over the whole map) followed by the
  dense keyframe edges of `dense_refine`;
- the correction queue: every optimisation that moves keyframes publishes all keyframe
  poses, and `pop_corrections` hands the newest set out once (to the Gaussian mapper);
- the BA child process (`ba_process`), started here when solves go there.

With `BAConfig.local_mapping_thread` local mapping and loop closing run on a thread each
(keyframes flow tracker -> local mapping -> loop closing); without it both run inline in
`submit`, so a run is repeatable (the benches' deterministic mode). Locks: `ba_lock`
serialises the optimisations that write the map (local BA, a loop correction, dense
refinement); `global_lock` serialises global BAs, which run beside local BA. The frame
tracker takes neither: it only takes the map's own lock for short reads and writes.
"""
from __future__ import annotations

import threading
import warnings

import numpy as np

from mmdslam_ros.camera import Camera
from mmdslam_ros.tracking import ba_process
from mmdslam_ros.tracking.config import BAConfig, DenseConfig, LoopConfig, MatchingConfig
from mmdslam_ros.tracking.dense_refine import refine_keyframes
from mmdslam_ros.tracking.global_ba import global_bundle_adjust
from mmdslam_ros.tracking.landmarks import Map, MapKeyframe
from mmdslam_ros.tracking.local_mapping import LocalMapper, use_child_process
from mmdslam_ros.tracking.loop_closing import LoopCloser


class BackEnd:
    """Run local BA, loop closing and global BA over one map; hand out pose corrections."""

    def __init__(self, map_: Map, camera: Camera, *, ba: BAConfig, loop: LoopConfig,
                 dense: DenseConfig, matching: MatchingConfig, depth_min: float):
        """Build the back end of `map_` and start its threads if `ba.local_mapping_thread`.

        Args:
            map_: the tracker's map; camera: the intrinsics of its keyframes.
            ba: error model, optimisers and local mapping; loop: loop closing (off, or a
                vocabulary that cannot be read: a warning, and no loop closing); dense:
                the dense refinement after `optimize_global`.
            matching: descriptor thresholds, which loop verification and fusion reuse.
            depth_min: nearest usable depth (m), for projecting landmarks when fusing.
        """
        self.map = map_
        self.camera = camera
        self.ba_cfg = ba
        self.dense_cfg = dense
        self.ba_lock = threading.RLock()
        self.global_lock = threading.Lock()
        self._corrections: dict[int, np.ndarray] | None = None
        self._corr_lock = threading.Lock()
        self._own_gba = [0, 0.0]                    # optimize_global calls: count, ms
        threaded = ba.local_mapping_thread
        if use_child_process(ba):
            # It imports NumPy while the first frames are tracked.
            ba_process.start(ba.ba_child_nice)
        self.loop_closer: LoopCloser | None = None
        if loop.use_loop_closing:
            try:
                self.loop_closer = LoopCloser(map_, camera, loop, ba, matching, depth_min,
                                              self.ba_lock, self.global_lock, threaded,
                                              publish=self.publish)
            except (OSError, ValueError) as exc:
                warnings.warn(f'loop closing disabled: {exc}', RuntimeWarning, stacklevel=4)
        self.local_mapper = LocalMapper(
            map_, camera, ba, self.ba_lock, threaded, publish=self.publish,
            then=self.loop_closer.submit if self.loop_closer is not None else None,
            retired=self.loop_closer.forget if self.loop_closer is not None else None)

    def submit(self, kf: MapKeyframe) -> None:
        """Hand over a new keyframe (its landmarks made): local BA, then loop closing."""
        self.local_mapper.submit(kf)

    def optimize_global(self) -> dict:
        """Run global BA over all keyframes, points and lines now (blocking; eq. 7).

        Waits for a global BA already running (after a loop), not for tracking or local
        BA. Then, with `dense_gaps` > 0, ICP edges between neighbouring keyframes refine
        the keyframes in a pose graph (`dense_refine`). The new poses are published.

        Returns:
            The report of `global_ba.global_bundle_adjust` (ok, keyframes, points, lines,
            iterations, initial_cost, final_cost, time_ms, message), with the dense
            refinement's report under 'dense' (None when it did not run).
        """
        with self.global_lock:
            report = global_bundle_adjust(self.map, self.camera, self.ba_cfg)
            dense = (refine_keyframes(self.map, self.camera, self.dense_cfg, self.ba_cfg,
                                      self.ba_lock)
                     if report['ok'] and self.dense_cfg.dense_gaps > 0 else None)
        report['dense'] = dense
        if report['ok']:
            self._own_gba[0] += 1
            self._own_gba[1] += report['time_ms'] + (dense['time_ms'] if dense else 0.0)
            self.publish()
        return report

    def publish(self) -> None:
        """Make every keyframe's pose now {keyframe id: T_wc} the next pop (culled ones at
        their parent's pose: the mapper keeps what it seeded from them)."""
        with self.map.lock:
            poses = {i: T for i, (_, T) in self.map.all_poses().items()}
        with self._corr_lock:
            self._corrections = poses

    def pop_corrections(self) -> dict[int, np.ndarray] | None:
        """Return {keyframe id: T_wc} of all keyframes after the last publish, once; else None."""
        with self._corr_lock:
            out, self._corrections = self._corrections, None
            return out

    def stats(self) -> dict:
        """Return the counters: local BA runs and mean ms, loops, global BAs and their ms."""
        lm = self.local_mapper
        loop = self.loop_closer.counts if self.loop_closer is not None else {}
        out = {'ba_runs': lm.ba_runs, 'mean_ba_ms': lm.mean_ba_ms,
               'keyframes_culled': lm.culled}
        for key in ('loops_detected', 'loops_accepted', 'loops_rejected'):
            out[key] = loop.get(key, 0)
        out['global_ba_count'] = self._own_gba[0] + loop.get('global_ba_count', 0)
        out['global_ba_ms'] = self._own_gba[1] + loop.get('global_ba_ms', 0.0)
        return out

    def close(self) -> None:
        """Finish the queued keyframes (local mapping, then loop closing); stop the threads."""
        self.local_mapper.close()
        if self.loop_closer is not None:
            self.loop_closer.close()

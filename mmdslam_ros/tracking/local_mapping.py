"""Local mapping: new landmarks, culling, local BA over the covisible window (eq. 7) and
keyframe culling after it (`keyframe_culling`).

New keyframes get map points for their unmatched keypoints with depth and map lines for
their unmatched depth-fitted segments (done at once, on the tracking thread, so the next
frame can match them). The mapper thread then culls landmarks that are rarely found
where they should be visible, and runs local BA over the keyframe and its covisible
neighbours (`local_window` keyframes free; others that see those landmarks, and the
first keyframe, fixed), writing poses and landmarks back under the map lock and
publishing the keyframe poses as corrections. The BA itself is solved in a child process
(`ba_process`) when local mapping is threaded, so it does not hold the GIL. The back end
(`backend.BackEnd`) owns it, its lock and its correction queue, and passes each mapped
keyframe on to loop closing.
"""
from __future__ import annotations

import queue
import threading
import time
import warnings

import numpy as np

from mmdslam_ros.camera import Camera
from mmdslam_ros.geometry import se3_inverse, transform_points
from mmdslam_ros.tracking import ba_process, line_reliability
from mmdslam_ros.tracking.ba_problem import BAObservations, orient_observations
from mmdslam_ros.tracking.config import BAConfig
from mmdslam_ros.tracking.keyframe_culling import cull_keyframes
from mmdslam_ros.tracking.landmarks import Map, MapKeyframe, id_mask

COLLAPSED_LINE = 0.25    # a map line shorter than this share of its length at birth is culled


def create_landmarks(map_: Map, kf: MapKeyframe) -> None:
    """Create map points / lines for the keyframe's unmatched features that have depth."""
    pts = kf.features.points
    new = np.flatnonzero((kf.point_lm < 0) & (pts.depth > 0))
    if len(new):
        P_c = kf.camera.backproject(pts.uv[new], pts.depth[new])
        P_w = transform_points(kf.T_wc, P_c)
        normal = P_w - kf.T_wc[:3, 3]
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
        h, w = kf.color.shape[:2]
        u = np.clip(np.rint(pts.uv[new, 0]).astype(int), 0, w - 1)
        v = np.clip(np.rint(pts.uv[new, 1]).astype(int), 0, h - 1)
        ids = map_.points.add(pos=P_w, desc=pts.desc[new], normal=normal,
                              color=kf.color[v, u], first_kf=np.full(len(new), kf.id),
                              found=np.ones(len(new)), visible=np.ones(len(new)))
        kf.point_lm[new] = ids
    lines = kf.features.lines
    new_l = np.flatnonzero(kf.line_lm < 0)
    if len(new_l):
        ids = map_.lines.add(P=transform_points(kf.T_wc, lines.P_c[new_l]),
                             Q=transform_points(kf.T_wc, lines.Q_c[new_l]),
                             length0=np.linalg.norm(lines.P_c[new_l] - lines.Q_c[new_l], axis=1),
                             desc=lines.desc[new_l], first_kf=np.full(len(new_l), kf.id),
                             found=np.ones(len(new_l)), visible=np.ones(len(new_l)))
        kf.line_lm[new_l] = ids


class LocalMapper:
    """Consume keyframes: cull landmarks and run local BA, on a thread or inline."""

    def __init__(self, map_: Map, camera: Camera, cfg: BAConfig, ba_lock, threaded: bool,
                 publish, then=None, retired=None):
        """Start the mapping thread if `threaded`.

        Args:
            map_: the tracker's map; camera: its intrinsics; cfg: the BA section.
            ba_lock: serialises the optimisations that write the map (BackEnd.ba_lock).
            threaded: process keyframes on a thread of its own (else inline in `submit`).
            publish: callable() that queues every keyframe's pose after a local BA.
            then: callable(kf) for each keyframe once mapped (loop closing), or None.
            retired: callable(ids) told the keyframes culled after a local BA, or None.
        """
        self.map = map_
        self.camera = camera
        self.cfg = cfg
        self.ba_runs = 0
        self.ba_ms_total = 0.0
        self.ba_lock = ba_lock
        self._publish = publish
        self._then = then
        self._retired = retired
        self.culled = 0
        self._queue: queue.Queue = queue.Queue()
        self._thread = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name='local_mapping', daemon=True)
            self._thread.start()

    @property
    def mean_ba_ms(self) -> float:
        """Mean wall time of one local BA (ms)."""
        return self.ba_ms_total / self.ba_runs if self.ba_runs else 0.0

    def submit(self, kf: MapKeyframe) -> None:
        """Queue a keyframe (or process it now when running inline)."""
        if self._thread is None:
            self.process(kf)
        else:
            self._queue.put(kf)

    def close(self) -> None:
        """Finish the queued keyframes and stop the thread."""
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None

    def _run(self) -> None:
        while True:
            kf = self._queue.get()
            if kf is None:
                return
            # Several queued keyframes: optimise once, around the newest.
            while not self._queue.empty():
                nxt = self._queue.get()
                if nxt is None:
                    self._process_safely(kf)
                    return
                self._cull(kf)
                kf = nxt
            self._process_safely(kf)

    def _process_safely(self, kf: MapKeyframe) -> None:
        try:
            self.process(kf)
        except Exception as exc:  # noqa: BLE001 - the thread must survive a failed BA
            warnings.warn(f'local mapping of keyframe {kf.id} failed: {exc!r}', RuntimeWarning,
                          stacklevel=2)

    def process(self, kf: MapKeyframe) -> None:
        """Cull landmarks around `kf` and run local BA over its covisible window."""
        with self.ba_lock:
            self._cull(kf)
            t0 = time.perf_counter()
            if self._local_ba(kf):
                self.ba_runs += 1
                self.ba_ms_total += 1e3 * (time.perf_counter() - t0)
                with self.map.lock:
                    culled = cull_keyframes(self.map, kf, self.cfg)
                if culled:
                    self.culled += len(culled)
                    if self._retired is not None:
                        self._retired(culled)
        kf.processed = True
        if self._then is not None:
            self._then(kf)

    def _cull(self, kf: MapKeyframe) -> None:
        with self.map.lock:
            pts = self.map.points
            recent = pts.alive & (pts.first_kf >= kf.id - 3) & (pts.first_kf < kf.id)
            ratio = pts.found / np.maximum(pts.visible, 1)
            bad = recent & (pts.visible >= 5) & (ratio < self.cfg.cull_min_ratio)
            # Three keyframes after its birth a point must have been seen again.
            bad |= pts.alive & (pts.first_kf == kf.id - 3) & (pts.n_obs < 2)
            self.map.cull_points(np.flatnonzero(bad))
            ln = self.map.lines
            recent_l = ln.alive & (ln.first_kf >= kf.id - 3) & (ln.first_kf < kf.id)
            bad_l = recent_l & (ln.visible >= 5) & (ln.found / np.maximum(ln.visible, 1) <
                                                     self.cfg.cull_min_ratio)
            # A line BA shrank to a point: the endpoint-to-line error (eq. 3) is zero where
            # both endpoints meet at the crossing of the observed lines, and only d_P
            # (line_omega) holds them apart.
            bad_l |= ln.alive & (np.linalg.norm(ln.P - ln.Q, axis=1) <
                                 COLLAPSED_LINE * ln.length0)
            self.map.cull_lines(np.flatnonzero(bad_l))

    def _local_ba(self, kf: MapKeyframe) -> bool:
        cfg = self.cfg
        with self.map.lock:
            window = self.map.covisible(kf.id, cfg.local_window)
            pt_ids = self.map.local_points(window)
            ln_ids = self.map.local_lines(window)   # none when lines are off
            # Fixed keyframes anchor the window's landmarks; the ones sharing most suffice
            # and keep the problem from growing with the map.
            in_local = id_mask(pt_ids, len(self.map.points))
            shared = [(np.count_nonzero(in_local[k.point_lm]), i)
                      for i, k in self.map.keyframes.items() if i not in window]
            seen_by = [i for n, i in sorted(shared, reverse=True)[:cfg.local_window] if n > 0]
            kf_ids = window + seen_by
            fixed = np.array([i not in window or i == 0 for i in kf_ids])
            if fixed.all() or len(pt_ids) == 0:
                return False
            if not fixed.any():
                fixed[np.argmin(kf_ids)] = True  # the gauge needs one fixed pose
            kfs = [self.map.keyframes[i] for i in kf_ids]
            epoch = self.map.epoch
            poses_cw = np.array([se3_inverse(k.T_wc) for k in kfs])
            points = self.map.points.pos[pt_ids].copy()
            lines = np.hstack([self.map.lines.P[ln_ids], self.map.lines.Q[ln_ids]])
            obs, refs = gather_observations(self.map, kfs, pt_ids, in_local, ln_ids,
                                            poses_cw, lines)
        new_poses, new_points, new_lines, p_in, l_in, res = ba_process.solve(
            use_child_process(cfg), poses_cw, fixed, points, lines, obs, self.camera, cfg)
        if not (np.isfinite(new_poses).all() and np.isfinite(new_points).all()):
            warnings.warn(f'local BA at keyframe {kf.id} diverged; results dropped',
                          RuntimeWarning, stacklevel=2)
            return False
        with self.map.lock:
            if self.map.epoch != epoch:
                return False  # a global BA moved the map meanwhile: this result is stale
            for k, is_fixed, T_cw in zip(kfs, fixed, new_poses):
                if not is_fixed:
                    k.T_wc = se3_inverse(T_cw)
            alive = self.map.points.alive[pt_ids]
            self.map.points._cols['pos'][pt_ids[alive]] = new_points[alive]
            if len(ln_ids):
                alive_l = self.map.lines.alive[ln_ids]
                self.map.lines._cols['P'][ln_ids[alive_l]] = new_lines[alive_l, :3]
                self.map.lines._cols['Q'][ln_ids[alive_l]] = new_lines[alive_l, 3:]
                if cfg.line_reliability:
                    update_line_noise(self.map, ln_ids, obs, l_in, res)
            # Outlier observations are erased, as ORB-SLAM does after local BA.
            pt_kf, pt_feat, ln_kf, ln_feat = refs
            for pose_i in np.unique(pt_kf[~p_in]):
                kfs[pose_i].point_lm[pt_feat[~p_in & (pt_kf == pose_i)]] = -1
            for pose_i in np.unique(ln_kf[~l_in]):
                kfs[pose_i].line_lm[ln_feat[~l_in & (ln_kf == pose_i)]] = -1
            self._publish()     # every keyframe's pose, as this write left them
        return True


def use_child_process(cfg: BAConfig) -> bool:
    """Whether BA solves go to the child process: threaded local mapping and the switch."""
    return cfg.ba_child_process and cfg.local_mapping_thread


def update_line_noise(map_: Map, ln_ids: np.ndarray, obs: BAObservations, l_in: np.ndarray,
                      res) -> None:
    """Re-estimate the noise of the BA's lines from its final residuals (caller holds
    the map lock); the χ² are taken back to the configured model."""
    chi2 = dict(zip(res.names, res.chi2))
    if 'line_2d' not in chi2 or len(obs.ln_lm) == 0:
        return
    scale = np.ones((len(obs.ln_lm), 2)) if obs.ln_scale is None else obs.ln_scale
    has_3d = np.ones(len(obs.ln_lm), bool) if obs.ln_occluding is None else ~obs.ln_occluding
    line_reliability.update_from_ba(map_.lines, ln_ids, obs.ln_lm, chi2['line_2d'] / scale[:, 0],
                                    chi2['line_3d'] / scale[:, 1], l_in, has_3d)


def gather_observations(map_: Map, kfs: list, pt_ids: np.ndarray, in_pts: np.ndarray,
                        ln_ids: np.ndarray, poses_cw: np.ndarray, lines: np.ndarray
                        ) -> tuple:
    """Collect the BA observations that keyframes `kfs` make of landmarks `pt_ids`/`ln_ids`.

    Args:
        map_: the map (the caller holds its lock).
        kfs: keyframes in pose-index order; poses_cw: [K, 4, 4] their poses.
        pt_ids, ln_ids: sorted landmark ids [L], [M]; in_pts: id_mask(pt_ids, ...).
        lines: [M, 6] endpoints [P, Q] of ln_ids.

    Returns:
        (BAObservations, (point pose idx, keypoint idx, line pose idx, segment idx)).
    """
    # pt_ids / ln_ids are sorted (np.unique), so searchsorted maps ids to rows;
    # in_pts is id_mask(pt_ids, ...), already built for the fixed keyframes.
    cols = {k: [] for k in ('pp', 'pl', 'uv', 'd', 's2', 'pf', 'lp', 'll', 'seg', 'bp',
                            'bq', 'lf', 'occ')}
    in_lns = id_mask(ln_ids, len(map_.lines))
    for k_i, kf in enumerate(kfs):
        feat = np.flatnonzero(in_pts[kf.point_lm])
        pts = kf.features.points
        cols['pp'].append(np.full(len(feat), k_i))
        cols['pl'].append(np.searchsorted(pt_ids, kf.point_lm[feat]))
        cols['uv'].append(pts.uv[feat])
        cols['d'].append(pts.depth[feat])
        cols['s2'].append(pts.sigma2[feat])
        cols['pf'].append(feat)
        if len(ln_ids):
            lf = np.flatnonzero(in_lns[kf.line_lm])
            li = np.searchsorted(ln_ids, kf.line_lm[lf])
            lns = kf.features.lines
            seg, bp, bq = orient_observations(lines[li, :3], lines[li, 3:], lns.seg[lf],
                                              lns.P_c[lf], lns.Q_c[lf], poses_cw[k_i])
            cols['lp'].append(np.full(len(lf), k_i))
            cols['ll'].append(li)
            cols['seg'].append(seg)
            cols['bp'].append(bp)
            cols['bq'].append(bq)
            cols['lf'].append(lf)
            cols['occ'].append(lns.occluding[lf])

    def cat(name, shape):
        return np.concatenate(cols[name]) if cols[name] else np.zeros(shape)
    obs = BAObservations(cat('pp', 0).astype(np.int64), cat('pl', 0).astype(np.int64),
                         cat('uv', (0, 2)), cat('d', 0), cat('s2', 0),
                         cat('lp', 0).astype(np.int64), cat('ll', 0).astype(np.int64),
                         cat('seg', (0, 4)), cat('bp', (0, 3)), cat('bq', (0, 3)),
                         cat('occ', 0).astype(bool))
    obs.ln_scale = line_reliability.info_scale(map_.lines, ln_ids[obs.ln_lm])
    refs = (obs.pt_pose, cat('pf', 0).astype(np.int64), obs.ln_pose,
            cat('lf', 0).astype(np.int64))
    return obs, refs


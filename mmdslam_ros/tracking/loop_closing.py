"""Loop closing: detect a revisited place, correct the drift, fuse the map (paper §III-A).

For every keyframe local mapping has finished, on a thread of its own (or inline in the
deterministic mode), as ORB-SLAM does:

1. Detection: the keyframe's ORB bag of words queries the keyframe database
   (`place_recognition`). Its covisible neighbours and the last `loop_min_gap`
   keyframes are excluded; a candidate must score at least as high as the keyframe's
   least similar close neighbour, and be found again by `loop_consistency` consecutive
   keyframes (the same place: the candidate or one of its covisible neighbours).
2. Verification: ORB matches between the keyframe and the map points around the
   candidate, PnP RANSAC (cv2.solvePnPRansac) and the pose-only fit with the RGB-D rows
   of eq. 2 (depth) on its inliers seed a pose; the candidate's points projected with it
   are matched again within a few pixels (ORB-SLAM's guided search), and the pose fit on
   all of those must keep `loop_min_inliers`. The result is the keyframe's pose in the
   old map: an SE(3) loop constraint.
3. Correction: a pose graph over all keyframes (consecutive and covisibility edges from
   the current estimates plus the loop edge; `pose_graph`) spreads the error; every
   landmark moves with the keyframe that created it.
4. Fusion: map points and lines around the candidate are projected into the keyframes
   around the loop; where they match a feature that already has a landmark, that
   duplicate is replaced by the old landmark everywhere.
5. Global BA (eq. 7, `global_ba`) over everything, then new keyframe poses are
   published as corrections for the mapper.

Steps 3-4 hold `BackEnd.ba_lock` (local BA waits for them, a fraction of a second);
global BA runs beside local BA. Tracking never waits for either: it only takes the map
lock for short reads and writes, and carries a frame fitted while the map moved along
with its reference keyframe.
"""
from __future__ import annotations

import queue
import threading
import time
import warnings

import cv2
import numpy as np

from mmdslam_ros.camera import Camera
from mmdslam_ros.geometry import rotation_angle_deg, se3_inverse, transform_points
from mmdslam_ros.tracking.ba_problem import PoseObservations, refine_pose
from mmdslam_ros.tracking.config import BAConfig, LoopConfig, MatchingConfig
from mmdslam_ros.tracking.global_ba import (
    global_bundle_adjust,
    move_landmarks,
    propagate_corrections,
)
from mmdslam_ros.tracking.landmarks import Map, MapKeyframe
from mmdslam_ros.tracking.matching import match_brute_force, match_by_projection, match_lines
from mmdslam_ros.tracking.place_recognition import KeyframeDatabase, Vocabulary
from mmdslam_ros.tracking.pose_graph import PoseGraph, isotropic_info, optimize_pose_graph

COVIS_EDGE_MIN = 100      # shared points that make a covisibility edge (ORB-SLAM's value)
_FUSE_MAX_HAMMING = 50    # ORB distance accepted when fusing duplicated points
_FUSE_DEPTH_TOL = 0.05    # relative depth agreement of a fused point with its keypoint


class LoopCloser:
    """Detect and close loops over the keyframes that local mapping has processed."""

    def __init__(self, map_: Map, camera: Camera, cfg: LoopConfig, ba: BAConfig,
                 matching: MatchingConfig, depth_min: float, ba_lock, global_lock,
                 threaded: bool, vocabulary: Vocabulary | None = None, publish=None):
        """Create the database; start the thread when `threaded`.

        Args:
            map_: the tracker's map; camera: its intrinsics; cfg: the loop section.
            ba: the error model and optimisers (verification, pose graph, global BA).
            matching: descriptor thresholds of verification and fusion.
            depth_min: nearest usable depth (m) of a landmark projected when fusing.
            ba_lock: serialises the local map optimisations (BackEnd.ba_lock).
            global_lock: serialises global BAs (BackEnd.global_lock).
            threaded: handle keyframes on a thread of its own (else inline in `submit`).
            vocabulary: ORB vocabulary (default: `cfg.vocabulary_path`, else the shipped
                one).
            publish: callable() that publishes the corrected keyframe poses.

        Raises:
            FileNotFoundError: the vocabulary file does not exist (the message names it).
            ValueError: the file is not a vocabulary (the message names it).
        """
        self.map = map_
        self.camera = camera
        self.cfg = cfg
        self.ba = ba
        self.matching = matching
        self.depth_min = depth_min
        self.ba_lock = ba_lock
        self.global_lock = global_lock
        if vocabulary is None:
            vocabulary = (Vocabulary.load(cfg.vocabulary_path) if cfg.vocabulary_path
                          else Vocabulary.load())
        self.vocab = vocabulary
        self.db = KeyframeDatabase()
        self.publish = publish
        self.counts = {'loops_detected': 0, 'loops_accepted': 0, 'loops_rejected': 0,
                       'global_ba_count': 0, 'global_ba_ms': 0.0}
        self.loops: list[dict] = []   # one record per corrected loop
        self._groups: list[tuple[set, int]] = []   # consistent places of the last keyframe
        self._forget: list[int] = []                # culled keyframes to drop from the db
        self._forget_lock = threading.Lock()
        self._last_loop_kf = -(1 << 30)
        self._last_gba_kf = 0                       # keyframe id at the last global BA
        self._queue: queue.Queue = queue.Queue()
        self._thread = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name='loop_closing', daemon=True)
            self._thread.start()

    def forget(self, kf_ids) -> None:
        """Drop culled keyframes from the place database (from any thread)."""
        with self._forget_lock:
            self._forget.extend(kf_ids)

    def submit(self, kf: MapKeyframe) -> None:
        """Queue a processed keyframe (or handle it now when running inline)."""
        if self._thread is None:
            self._process_safely(kf)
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
            self._process_safely(kf)

    def _process_safely(self, kf: MapKeyframe) -> None:
        try:
            self.process(kf)
        except Exception as exc:  # noqa: BLE001 - the thread must survive a failed loop
            warnings.warn(f'loop closing at keyframe {kf.id} failed: {exc!r}', RuntimeWarning,
                          stacklevel=2)

    # --- the pipeline ----------------------------------------------------------------------
    def process(self, kf: MapKeyframe) -> bool:
        """Add `kf` to the database; detect, verify and close a loop. True if closed."""
        with self._forget_lock:
            forget, self._forget = self._forget, []
        for kf_id in forget:
            self.db.remove(kf_id)
        if kf.id not in self.map.keyframes:
            return False        # culled while it waited here
        bow = self.vocab.bow(kf.features.points.desc)
        try:
            candidates = self.detect(kf, bow)
        finally:
            self.db.add(kf.id, bow)
        for cand in candidates:
            self.counts['loops_detected'] += 1
            found = self.verify(kf, cand)
            if found is None or not self.correct(kf, cand, *found):
                self.counts['loops_rejected'] += 1
                continue
            self.counts['loops_accepted'] += 1
            return True
        if self._global_ba_due(kf.id):
            if self._global_ba(kf.id)['ok'] and self.publish is not None:
                self.publish()
        return False

    def _global_ba_due(self, kf_id: int) -> bool:
        """Whether the map has grown enough since the last global BA to run one without a
        loop: by `global_ba_growth` times its keyframes then, and `global_ba_min_keyframes`."""
        cfg = self.cfg
        return cfg.global_ba_growth > 0 and kf_id >= max(
            self._last_gba_kf + cfg.global_ba_min_keyframes,
            cfg.global_ba_growth * self._last_gba_kf)

    def _global_ba(self, kf_id: int) -> dict:
        """Run global BA over the whole map now (eq. 7) and count it."""
        with self.global_lock:
            gba = global_bundle_adjust(self.map, self.camera, self.ba)
        if gba['ok']:
            self.counts['global_ba_count'] += 1
            self.counts['global_ba_ms'] += gba['time_ms']
        self._last_gba_kf = kf_id
        return gba

    def detect(self, kf: MapKeyframe, bow: dict) -> list[int]:
        """Return candidate keyframe ids that are consistent over recent keyframes."""
        cfg = self.cfg
        if kf.id - self._last_loop_kf < cfg.loop_min_gap:
            return []
        with self.map.lock:
            neighbours = self.map.covisible(kf.id, 30)
        exclude = set(neighbours) | {i for i in self.db.vectors if i > kf.id - cfg.loop_min_gap}
        close = self.db.scores(bow, [n for n in neighbours[1:11] if n in self.db.vectors])
        min_score = max(cfg.loop_min_score, float(close.min()) if len(close) else 0.0)
        found = self.db.query(bow, cfg.loop_candidates, exclude, min_score)
        groups, consistent = [], []
        for cand, _ in found:
            with self.map.lock:
                group = set(self.map.covisible(cand, 10))
            count = 1 + max((c for g, c in self._groups if g & group), default=0)
            groups.append((group, count))
            if count >= cfg.loop_consistency:
                consistent.append(cand)
        self._groups = groups
        return consistent

    def verify(self, kf: MapKeyframe, cand: int) -> tuple | None:
        """Return (T_cw of `kf` in the candidate's map, inliers) or None if unconfirmed.

        As ORB-SLAM: descriptor matches seed a pose (PnP RANSAC, at least
        `loop_min_seed_inliers`), the map points around the candidate are projected with
        it to find the matches a change of viewpoint hid from the descriptors alone
        (`loop_search_radius`), and the RGB-D pose fit on all of them must keep
        `loop_min_inliers`.
        """
        cfg, cam = self.cfg, self.camera
        with self.map.lock:
            area = self.map.covisible(cand, 5)
            pt_ids = self.map.local_points(area)
            P_w = self.map.points.pos[pt_ids].copy()
            desc = self.map.points.desc[pt_ids].copy()
        pts = kf.features.points
        qa, tb = match_brute_force(pts.desc, desc, self.matching.match_max_hamming, 0.8)
        if len(qa) < cfg.loop_min_matches:
            return None
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            P_w[tb].astype(np.float64), pts.uv[qa].astype(np.float64), cam.K, None,
            iterationsCount=300, reprojectionError=4.0 * cam.width / 640.0,
            confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
        if not ok or inl is None or len(inl) < cfg.loop_min_seed_inliers:
            return None
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = np.ravel(tvec)
        inl = np.ravel(inl)
        # The seed pose with the depth rows (eq. 2), then the guided search from it.
        obs = PoseObservations.from_points(P_w[tb[inl]], pts, qa[inl])
        T_cw, p_in, _ = refine_pose(T, obs, cam, self.ba)
        if int(np.count_nonzero(p_in)) < cfg.loop_min_seed_inliers or \
                not np.isfinite(T_cw).all():
            return None
        feat, lm = self._search_by_projection(T_cw, P_w, desc, pts)
        if len(feat) < cfg.loop_min_inliers:
            return None
        obs = PoseObservations.from_points(P_w[lm], pts, feat)
        T_cw, p_in, _ = refine_pose(T_cw, obs, cam, self.ba)
        if int(np.count_nonzero(p_in)) < cfg.loop_min_inliers or not np.isfinite(T_cw).all():
            return None
        return T_cw, int(np.count_nonzero(p_in))

    def _in_view(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return (indices, pixels) of the camera-frame points X [N, 3] the image sees."""
        cam = self.camera
        front = np.flatnonzero(X[:, 2] > self.depth_min)
        uv = cam.project(X[front])
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & \
            (uv[:, 1] < cam.height)
        return front[inside], uv[inside]

    def _search_by_projection(self, T_cw, P_w, desc, pts) -> tuple[np.ndarray, np.ndarray]:
        """Return (keypoint, area point) index pairs matched around the points' projection."""
        sel, uv = self._in_view(transform_points(T_cw, P_w))
        qi, ti, _ = match_by_projection(uv, desc[sel], pts.uv, pts.desc,
                                        self.cfg.loop_search_radius * self.camera.width / 640.0,
                                        self.matching.match_max_hamming,
                                        self.matching.match_ratio)
        return ti, sel[qi]

    def correct(self, kf: MapKeyframe, cand: int, T_cw_loop: np.ndarray, n_inliers: int) -> bool:
        """Close the loop kf -> cand: pose graph, landmark transfer, fusion, global BA.

        A candidate local mapping culled since it was found is replaced by the keyframe that
        holds its place (the loop edge is measured against the map, not that keyframe);
        returns False, changing nothing, when `kf` itself was culled.
        """
        t0 = time.perf_counter()
        cfg = self.cfg
        with self.ba_lock:
            with self.map.lock:
                if kf.id not in self.map.keyframes:
                    return False
                cand = self.map.live_id(cand)
                graph, ids, n_pts, n_lns = self._pose_graph(kf, cand, T_cw_loop, n_inliers)
                T_old = graph.T_wc.copy()
            T_new, report = optimize_pose_graph(graph, self.ba.pose_graph_backend,
                                                self.ba.pose_graph_iterations)
            with self.map.lock:
                corr = {i: T_new[n] @ se3_inverse(T_old[n]) for n, i in enumerate(ids)}
                for n, i in enumerate(ids):
                    self.map.keyframes[i].T_wc = T_new[n]
                move_landmarks(self.map, corr, n_pts, n_lns)
                propagate_corrections(self.map, corr, ids, n_pts, n_lns)
                fused_p, fused_l = self._fuse(kf, cand)
                self.map.epoch += 1
        if self.publish is not None:
            self.publish()
        gba = self._global_ba(kf.id) if cfg.loop_global_ba else None
        self._last_loop_kf = kf.id
        self._groups = []
        C = corr[kf.id]
        self.loops.append({
            'keyframe': kf.id, 'candidate': cand, 'inliers': n_inliers,
            'correction_m': float(np.linalg.norm(C[:3, 3])),
            'correction_deg': float(rotation_angle_deg(C[:3, :3])[0]),
            'pose_graph': report, 'fused_points': fused_p, 'fused_lines': fused_l,
            'global_ba': gba, 'time_ms': 1e3 * (time.perf_counter() - t0)})
        if self.publish is not None:
            self.publish()
        return True

    # --- correction helpers (the caller holds the map lock) --------------------------------------
    def _pose_graph(self, kf: MapKeyframe, cand: int, T_cw_loop: np.ndarray, n_inliers: int
                    ) -> tuple:
        ids = sorted(self.map.keyframes)
        index = {i: n for n, i in enumerate(ids)}
        T = np.array([self.map.keyframes[i].T_wc for i in ids])
        ei = list(range(len(ids) - 1))
        ej = list(range(1, len(ids)))
        # Covisibility edges: shared point counts of all pairs at once (M Mᵀ).
        covis = self.map.shared_points(ids)
        rows, cols = self.map.strong_pairs(covis, COVIS_EDGE_MIN, 2)
        ei += rows.tolist()
        ej += cols.tolist()
        Z = [se3_inverse(T[i]) @ T[j] for i, j in zip(ei, ej)]
        # An edge is as certain as the observations behind it: information grows with the
        # shared points, so the correction lands where the map is weakly tied (there the
        # drift was made), not spread evenly over the loop.
        weight = [float(covis[i, j]) for i, j in zip(ei, ej)]
        # The loop edge: the keyframe's pose measured in the candidate's (old) map.
        ei.append(index[cand])
        ej.append(index[kf.id])
        Z.append(se3_inverse(T[index[cand]]) @ se3_inverse(T_cw_loop))
        weight.append(float(n_inliers))
        weight = np.clip(np.array(weight) / COVIS_EDGE_MIN, 1e-2, 10.0)
        fixed = np.zeros(len(ids), bool)
        fixed[0] = True
        fixed[index[cand]] = True
        graph = PoseGraph(T, ei, ej, np.array(Z), isotropic_info(len(ei), weight=weight),
                          fixed)
        return graph, ids, len(self.map.points), len(self.map.lines)

    def _fuse(self, kf: MapKeyframe, cand: int) -> tuple[int, int]:
        """Replace the landmarks duplicated around the loop by the old ones; return counts."""
        cam = self.camera
        px = cam.width / 640.0
        cur_area = self.map.covisible(kf.id, 10)
        old_area = [k for k in self.map.covisible(cand, 10) if k not in cur_area]
        pts, lns = self.map.points, self.map.lines
        old_pts = np.setdiff1d(self.map.local_points(old_area), self.map.local_points(cur_area))
        # No map lines when lines are off.
        old_lns = np.setdiff1d(self.map.local_lines(old_area), self.map.local_lines(cur_area))
        remap_p = np.arange(len(pts))
        remap_l = np.arange(len(lns))
        n_p = n_l = 0
        for k in cur_area:
            other = self.map.keyframes[k]
            T_cw = se3_inverse(other.T_wc)
            n_p += self._fuse_points(other, T_cw, old_pts, remap_p, px)
            if len(old_lns) and len(other.features.lines):
                n_l += self._fuse_lines(other, T_cw, old_lns, remap_l, px)
        for table, remap in ((pts, remap_p), (lns, remap_l)):
            dup = np.flatnonzero(remap != np.arange(len(remap)))
            if len(dup):
                np.add.at(table._cols['found'], remap[dup], table.found[dup])
                np.add.at(table._cols['visible'], remap[dup], table.visible[dup])
                table._cols['alive'][dup] = False
        for kf_ in self.map.keyframes.values():
            for lm, remap in ((kf_.point_lm, remap_p), (kf_.line_lm, remap_l)):
                has = lm >= 0
                lm[has] = remap[lm[has]]
        # Observation counts from scratch: fusion moved observations between landmarks.
        pts._cols['n_obs'][:len(pts)] = 0
        lns._cols['n_obs'][:len(lns)] = 0
        for kf_ in self.map.keyframes.values():
            np.add.at(pts._cols['n_obs'], kf_.point_lm[kf_.point_lm >= 0], 1)
            np.add.at(lns._cols['n_obs'], kf_.line_lm[kf_.line_lm >= 0], 1)
        return n_p, n_l

    def _fuse_points(self, kf: MapKeyframe, T_cw, old_pts, remap, px) -> int:
        if len(old_pts) == 0:
            return 0
        X = transform_points(T_cw, self.map.points.pos[old_pts])
        sel, uv = self._in_view(X)
        feats = kf.features.points
        qi, ti, _ = match_by_projection(uv, self.map.points.desc[old_pts[sel]], feats.uv,
                                        feats.desc, self.cfg.loop_fuse_radius * px,
                                        _FUSE_MAX_HAMMING, 0.9)
        z, d = X[sel[qi], 2], feats.depth[ti]
        good = (d <= 0) | (np.abs(d - z) < _FUSE_DEPTH_TOL * z)
        qi, ti = qi[good], ti[good]
        old = old_pts[sel[qi]]
        existing = kf.point_lm[ti]
        kf.point_lm[ti[existing < 0]] = old[existing < 0]
        dup = (existing >= 0) & (existing != old)
        remap[existing[dup]] = old[dup]
        return int(np.count_nonzero(dup))

    def _fuse_lines(self, kf: MapKeyframe, T_cw, old_lns, remap, px) -> int:
        m, cam = self.matching, self.camera
        lns = self.map.lines
        Pc, Qc = transform_points(T_cw, lns.P[old_lns]), transform_points(T_cw, lns.Q[old_lns])
        front = np.flatnonzero((Pc[:, 2] > self.depth_min) & (Qc[:, 2] > self.depth_min))
        if len(front) == 0:
            return 0
        seg = np.hstack([cam.project(Pc[front]), cam.project(Qc[front])])
        feats = kf.features.lines
        qi, ti, _ = match_lines(seg, lns.desc[old_lns[front]], feats.seg, feats.desc,
                                m.line_max_angle_deg, self.cfg.loop_fuse_radius * px,
                                m.line_max_hamming, m.line_ratio)
        old = old_lns[front[qi]]
        existing = kf.line_lm[ti]
        kf.line_lm[ti[existing < 0]] = old[existing < 0]
        dup = (existing >= 0) & (existing != old)
        remap[existing[dup]] = old[dup]
        return int(np.count_nonzero(dup))

"""Dense depth edges between neighbouring keyframes, refined in a pose graph.

Feature BA fixes each keyframe from a few hundred keypoints and segments; the relative
motion of two keyframes a few frames apart is known far better from all of their depth.
After global BA (`BackEnd.optimize_global`: the ~/optimize service and the end of
`mmdslam run`) each keyframe is aligned to its next `dense_gaps` keyframes by
point-to-plane ICP of its depth onto theirs (projective association, KinectFusion-style),
and those alignments join the BA's own relative poses in one pose graph over all
keyframes: between consecutive keyframes, and between every pair further apart than
local BA's window that shares `dense_covis_min` map points (ORB-SLAM's essential graph),
so a revisit BA tied stays tied. Landmarks move with the keyframe that created them, as
after a loop, and the mapper's Gaussians with the keyframe that seeded them
(`Mapper.update_poses`).
`dense_gaps` 0 turns it off.

Measured with `mmdslam bench tracking --deterministic --final-ba` (300 frames, lines on;
`--set dense_gaps=0` / 2): 7-Scenes piece 1.92 / 1.72 cm ATE (RPE 1.95 / 1.28
deg/s), loop_room (realistic sensor) 0.455 / 0.251 cm, lowtex_lines 0.258 / 0.197,
atlanta_room 0.097 / 0.094, office_boxes 0.101 / 0.099; the bench's GBA ms column (global
BA plus this step) goes from 2.2 to 9.4 s on the 7-Scenes piece (73 keyframes) and from
0.4-1.8 to 4.4-5.2 s on the synthetic rooms. In an offline experiment (a script, not
shipped: a gtsam pose graph over every 4th frame of a 7-Scenes trajectory, keyframe ATE),
full-resolution normals (noisier) or quarter-resolution surfaces made it worse (2.57 /
1.98 cm against 1.55 at half resolution), and so did edges to the next four keyframes
(1.79). ICP from a start more than about a centimetre off can slide along
flat walls into a wrong minimum; the gate against the BA's relative pose
(`dense_max_step_m` / `dense_max_step_deg`) drops only gross failures.
With the chain alone (`dense_covis_min` 0, before 2026-12-24) the graph held a revisit only
through the chain, and on loop_room's four laps the refinement undid the global BA's work:
deterministic, lines on / off, loop_room seed 0 0.268 / 0.331 cm after the global BA and
0.539 / 0.458 after the refinement; with every covisible pair 0.234 / 0.292, with the
revisits only (lines on) 0.227 (BENCHMARKS).
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass

import numpy as np

from mmdslam_ros.camera import Camera
from mmdslam_ros.geometry import rotation_angle_deg, se3_inverse
from mmdslam_ros.tracking.config import BAConfig, DenseConfig
from mmdslam_ros.tracking.global_ba import move_landmarks, propagate_corrections
from mmdslam_ros.tracking.landmarks import Map
from mmdslam_ros.tracking.optimizer import ResidualBlock, optimize_pose
from mmdslam_ros.tracking.pose_graph import PoseGraph, isotropic_info, optimize_pose_graph
from mmdslam_ros.tracking.robust import CHI2_95


def _block_mean(depth: np.ndarray, k: int, jump: float) -> np.ndarray:
    """Average k x k blocks of depth; blocks with a hole or a depth step become 0."""
    h, w = depth.shape
    hh, ww = h // k, w // k
    d = depth[:hh * k, :ww * k].reshape(hh, k, ww, k).astype(np.float32)
    valid = d > 0
    lo = np.where(valid, d, np.inf).min(axis=(1, 3))
    hi = np.where(valid, d, 0.0).max(axis=(1, 3))
    mean = d.sum(axis=(1, 3)) / np.maximum(valid.sum(axis=(1, 3)), 1)
    ok = valid.all(axis=(1, 3)) & (hi - lo <= jump * lo)
    return np.where(ok, mean, 0.0).astype(np.float32)


@dataclass
class Surface:
    """Vertices and normals [h, w, 3] of one depth image on a k-times coarser grid."""

    V: np.ndarray
    N: np.ndarray
    ok: np.ndarray          # [h, w] bool: vertex and normal valid
    fx: float
    fy: float
    cx: float
    cy: float

    @staticmethod
    def from_depth(depth: np.ndarray, camera: Camera, k: int = 2,
                   jump: float = 0.05) -> Surface:
        """Build the surface of `depth` (m, 0 invalid) from k x k block means."""
        d = _block_mean(depth, k, jump)
        h, w = d.shape
        fx, fy = camera.fx / k, camera.fy / k
        cx, cy = (camera.cx + 0.5) / k - 0.5, (camera.cy + 0.5) / k - 0.5
        u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        V = np.stack([(u - cx) / fx * d, (v - cy) / fy * d, d], axis=-1)
        ok = d > 0
        dx = np.zeros_like(V)
        dy = np.zeros_like(V)
        dx[:, 1:-1] = V[:, 2:] - V[:, :-2]
        dy[1:-1] = V[2:] - V[:-2]
        ok[:, 1:-1] &= ok[:, 2:] & ok[:, :-2]
        ok[1:-1] &= ok[2:] & ok[:-2]
        ok[[0, -1], :] = False
        ok[:, [0, -1]] = False
        # Central differences across a step are no surface.
        ok &= (np.abs(dx[..., 2]) < 2 * jump * d) & (np.abs(dy[..., 2]) < 2 * jump * d)
        N = np.cross(dx, dy)
        norm = np.linalg.norm(N, axis=-1, keepdims=True)
        ok &= norm[..., 0] > 0
        N = N / np.maximum(norm, 1e-12)
        N[(N * V).sum(-1) > 0] *= -1          # normals face the camera
        return Surface(V, N.astype(np.float32), ok, fx, fy, cx, cy)

    def points(self, step: int = 2) -> np.ndarray:
        """Return every `step`-th valid vertex [M, 3] (camera frame): ICP source points."""
        return self.V[::step, ::step][self.ok[::step, ::step]].astype(np.float64)


def _pairs(target: Surface, T_tc: np.ndarray, points: np.ndarray, max_dist: float):
    """Pair source points (their camera) with the target's vertex and normal they hit."""
    q = points @ T_tc[:3, :3].T + T_tc[:3, 3]
    z = np.where(q[:, 2] > 1e-3, q[:, 2], np.nan)
    with np.errstate(invalid='ignore'):
        u = np.rint(target.fx * q[:, 0] / z + target.cx)
        v = np.rint(target.fy * q[:, 1] / z + target.cy)
    h, w = target.ok.shape
    idx = np.flatnonzero(np.isfinite(u) & (u >= 0) & (u < w) & (v >= 0) & (v < h))
    ui, vi = u[idx].astype(np.int64), v[idx].astype(np.int64)
    keep = target.ok[vi, ui]
    idx, ui, vi = idx[keep], ui[keep], vi[keep]
    V, N = target.V[vi, ui].astype(np.float64), target.N[vi, ui].astype(np.float64)
    near = np.linalg.norm(q[idx] - V, axis=1) < max_dist
    return idx[near], V[near], N[near]


def _icp_block(target: Surface, points: np.ndarray, T_tc0: np.ndarray, sigma: float,
               max_dist: float) -> ResidualBlock | None:
    """Point-to-plane rows n . (T_tc p - v) of the pairs made at T_tc0 (pose 0 = T_ct)."""
    idx, V, N = _pairs(target, T_tc0, points, max_dist)
    if len(idx) < 100:
        return None
    p = points[idx]
    info = 1.0 / (sigma * np.maximum(V[:, 2], 0.3) ** 2) ** 2

    def evaluate(poses, landmarks):
        # poses[0] is T_ct (target camera seen from the source): T_tc = inv(poses[0]).
        T_tc = se3_inverse(poses[0])
        R, t = T_tc[:3, :3], T_tc[:3, 3]
        r = ((p @ R.T + t - V) * N).sum(1, keepdims=True)
        m = N @ R                             # normals in the source camera frame
        J = np.concatenate([-m, np.cross(m, p)], axis=1)[:, None, :]
        return r, J, None

    return ResidualBlock(evaluate, np.zeros(len(idx), np.int64), info, CHI2_95[1],
                         name='dense_icp')


def align(target: Surface, source: Surface, T_ts: np.ndarray, sigma: float = 0.003,
          rounds: int = 3, iterations: int = 10) -> tuple[np.ndarray, int] | None:
    """Align source's depth onto target's surface by point-to-plane ICP.

    Args:
        T_ts: [4, 4] initial source-camera-to-target-camera transform.

    Returns:
        (T_ts refined, pairs of the last round), or None if too few pairs were found.
    """
    points = source.points()
    T_ct = se3_inverse(T_ts)
    n = 0
    for r in range(rounds):
        block = _icp_block(target, points, se3_inverse(T_ct), sigma,
                           0.05 if r == 0 else 0.02)
        if block is None:
            return None
        res = optimize_pose(T_ct, [block], iterations, 2)
        if not np.isfinite(res.T_cw).all():
            return None
        T_ct = res.T_cw
        n = int(np.count_nonzero(res.inliers[0]))
    return se3_inverse(T_ct), n


def _gather(map_: Map, min_shared: int, min_gap: int) -> tuple:
    with map_.lock:
        ids = sorted(map_.keyframes)
        T = np.array([map_.keyframes[i].T_wc for i in ids])
        depths = [map_.keyframes[i].depth for i in ids]
        n_pts, n_lns = len(map_.points), len(map_.lines)
        covis = []
        if min_shared > 0 and len(ids) > 2:
            rows, cols = map_.strong_pairs(map_.shared_points(ids), min_shared, min_gap)
            covis = list(zip(rows.tolist(), cols.tolist()))
    return ids, T, depths, n_pts, n_lns, covis


def refine_keyframes(map_: Map, camera: Camera, cfg: DenseConfig, ba: BAConfig,
                     ba_lock=None) -> dict:
    """Add ICP edges between each keyframe and its next `cfg.dense_gaps` keyframes to a
    pose graph of the BA's relative poses, optimise it and move the map with it.

    ICP runs outside the map lock on the keyframes' depth (which never changes); an
    alignment more than `dense_max_step_m` / `dense_max_step_deg` away from the BA's
    relative pose is dropped (a slide along a wall, a wrong association).

    Returns:
        {ok, keyframes, edges, rejected, initial_cost, final_cost, time_ms, message}.
    """
    t0 = time.perf_counter()
    # Only revisits: pairs further apart than local BA's window, which ICP and the chain
    # cannot see; nearer pairs are what the ICP edges refine.
    ids, T, depths, n_pts, n_lns, covis = _gather(
        map_, cfg.dense_covis_min if cfg.dense_gaps >= 1 else 0, ba.local_window + 1)
    report = {'ok': False, 'keyframes': len(ids), 'edges': 0, 'rejected': 0,
              'initial_cost': 0.0, 'final_cost': 0.0, 'time_ms': 0.0, 'message': ''}
    if len(ids) < 3 or cfg.dense_gaps < 1:
        report['message'] = 'fewer than 3 keyframes' if len(ids) < 3 else 'dense_gaps is 0'
        return report
    # Surfaces of 2x2-pixel block means at 640 wide (320x240): finer normals are too noisy
    # for the pose fit to see a few millimetres through them; never finer than 2x2.
    k = max(2, int(round(2 * camera.width / 640.0)))
    surfaces = [Surface.from_depth(d, camera, k) for d in depths]
    n = len(ids)
    ei, ej, Z, info = [], [], [], []
    odo = isotropic_info(1, cfg.dense_odometry_sigma_m,
                         np.radians(cfg.dense_odometry_sigma_deg))[0]
    icp = isotropic_info(1, cfg.dense_sigma_m, np.radians(cfg.dense_sigma_deg))[0]
    for a in range(n - 1):
        ei.append(a)
        ej.append(a + 1)
        Z.append(se3_inverse(T[a]) @ T[a + 1])
        info.append(odo)
        for b in range(a + 1, min(n, a + 1 + cfg.dense_gaps)):
            T_ab = se3_inverse(T[a]) @ T[b]
            found = align(surfaces[a], surfaces[b], T_ab)
            if found is None or not _close(found[0], T_ab, cfg):
                report['rejected'] += 1
                continue
            ei.append(a)
            ej.append(b)
            Z.append(found[0])
            info.append(icp)
            report['edges'] += 1
    # The BA's relative poses of strongly covisible keyframes beyond the chain (ORB-SLAM's
    # essential graph): without them the graph holds a revisit only through the chain, and
    # the ICP edges' small disagreements add up along it between the laps BA had tied.
    for a, b in covis:
        ei.append(a)
        ej.append(b)
        Z.append(se3_inverse(T[a]) @ T[b])
        info.append(odo)
    report['covisibility_edges'] = len(covis)
    fixed = np.zeros(n, bool)
    fixed[0] = True
    graph = PoseGraph(T, ei, ej, np.array(Z), np.array(info), fixed)
    T_new, pg = optimize_pose_graph(graph, ba.pose_graph_backend, ba.pose_graph_iterations)
    report.update(initial_cost=pg['initial_cost'], final_cost=pg['final_cost'])
    lock = ba_lock if ba_lock is not None else contextlib.nullcontext()
    with lock, map_.lock:
        corr = {}
        for a, kf_id in enumerate(ids):
            # A BA that ran meanwhile moved this keyframe: keep its move, add ours.
            corr[kf_id] = T_new[a] @ se3_inverse(T[a])
            kf = map_.keyframes.get(kf_id)
            if kf is not None:      # else culled meanwhile: it follows its parent
                kf.T_wc = corr[kf_id] @ kf.T_wc
        move_landmarks(map_, corr, n_pts, n_lns)
        propagate_corrections(map_, corr, ids, n_pts, n_lns)
        map_.epoch += 1
    report['ok'] = True
    report['time_ms'] = 1e3 * (time.perf_counter() - t0)
    report['message'] = (f"{report['edges']} ICP edges over {n} keyframes "
                         f"({report['rejected']} rejected)")
    return report


def _close(T: np.ndarray, T_ref: np.ndarray, cfg: DenseConfig) -> bool:
    d = se3_inverse(T_ref) @ T
    return bool(np.linalg.norm(d[:3, 3]) <= cfg.dense_max_step_m
                and rotation_angle_deg(d[:3, :3])[0] <= cfg.dense_max_step_deg)

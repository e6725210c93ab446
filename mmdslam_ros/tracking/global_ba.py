"""Global bundle adjustment over the whole map (paper §III-A, eq. 7 solved by LM as eq. 8).

The same four error terms and Huber kernels as local BA, but over every keyframe and
every landmark, with only the first keyframe fixed (the gauge). The problem is gathered
under the map lock, solved outside it (tracking goes on), and written back under the
lock. Keyframes that tracking added meanwhile are moved with the correction of the
nearest older optimised keyframe, and landmarks created meanwhile with the correction of
the keyframe that created them, as ORB-SLAM propagates its global BA through the
spanning tree.
"""
from __future__ import annotations

import time
import warnings

import numpy as np

from mmdslam_ros.camera import Camera
from mmdslam_ros.geometry import se3_inverse, transform_points
from mmdslam_ros.tracking import ba_process
from mmdslam_ros.tracking.config import BAConfig
from mmdslam_ros.tracking.landmarks import Map, id_mask
from mmdslam_ros.tracking.local_mapping import (
    gather_observations,
    update_line_noise,
    use_child_process,
)


def _empty_report(n_kf: int, reason: str) -> dict:
    return {'ok': False, 'keyframes': n_kf, 'points': 0, 'lines': 0, 'iterations': 0,
            'initial_cost': 0.0, 'final_cost': 0.0, 'time_ms': 0.0, 'message': reason}


def global_bundle_adjust(map_: Map, camera: Camera, cfg: BAConfig,
                         iterations: int | None = None) -> dict:
    """Refine all keyframe poses, map points and map lines jointly (eq. 7, LM of eq. 8).

    Only one global BA may run at a time (BackEnd.global_lock); local BA and tracking
    go on beside it, and a local BA that overlaps its write drops its own result.

    Args:
        map_: the tracker's map.
        camera: intrinsics of every keyframe.
        cfg: the BA section (error-term weights, `global_ba_iterations`).
        iterations: LM iterations; None uses `cfg.global_ba_iterations`.

    Returns:
        A report: ok, keyframes, points, lines, iterations, initial_cost, final_cost,
        time_ms, message.
    """
    t0 = time.perf_counter()
    iterations = cfg.global_ba_iterations if iterations is None else iterations
    with map_.lock:
        kf_ids = sorted(map_.keyframes)
        if len(kf_ids) < 2:
            return _empty_report(len(kf_ids), 'fewer than two keyframes: nothing to optimise')
        kfs = [map_.keyframes[i] for i in kf_ids]
        pt_ids = map_.local_points(kf_ids)
        ln_ids = map_.local_lines(kf_ids)   # none when lines are off
        if len(pt_ids) == 0:
            return _empty_report(len(kf_ids), 'the map has no points')
        old_T_wc = {k.id: k.T_wc.copy() for k in kfs}
        n_pts_before, n_lns_before = len(map_.points), len(map_.lines)
        poses_cw = np.array([se3_inverse(k.T_wc) for k in kfs])
        points = map_.points.pos[pt_ids].copy()
        lines = np.hstack([map_.lines.P[ln_ids], map_.lines.Q[ln_ids]])
        obs, refs = gather_observations(map_, kfs, pt_ids, id_mask(pt_ids, len(map_.points)),
                                        ln_ids, poses_cw, lines)
    fixed = np.zeros(len(kfs), bool)
    fixed[0] = True  # the first keyframe is the world frame (gauge)
    new_poses, new_points, new_lines, p_in, l_in, res = ba_process.solve(
        use_child_process(cfg), poses_cw, fixed, points, lines, obs, camera, cfg,
        iterations=iterations)
    if not (np.isfinite(new_poses).all() and np.isfinite(new_points).all()
            and np.isfinite(new_lines).all()):
        warnings.warn('global BA diverged; the map is left as it was', RuntimeWarning,
                      stacklevel=2)
        return _empty_report(len(kfs), 'diverged')
    with map_.lock:
        map_.epoch += 1  # local BAs gathered before this write drop their results
        corr = {}
        for k, T_cw in zip(kfs, new_poses):
            k.T_wc = se3_inverse(T_cw)
            corr[k.id] = k.T_wc @ se3_inverse(old_T_wc[k.id])
        propagate_corrections(map_, corr, kf_ids, n_pts_before, n_lns_before)
        alive = map_.points.alive[pt_ids]
        map_.points._cols['pos'][pt_ids[alive]] = new_points[alive]
        if len(ln_ids):
            alive_l = map_.lines.alive[ln_ids]
            map_.lines._cols['P'][ln_ids[alive_l]] = new_lines[alive_l, :3]
            map_.lines._cols['Q'][ln_ids[alive_l]] = new_lines[alive_l, 3:]
            if cfg.line_reliability:
                update_line_noise(map_, ln_ids, obs, l_in, res)
        pt_kf, pt_feat, ln_kf, ln_feat = refs
        for pose_i in np.unique(pt_kf[~p_in]):
            kfs[pose_i].point_lm[pt_feat[~p_in & (pt_kf == pose_i)]] = -1
        for pose_i in np.unique(ln_kf[~l_in]):
            kfs[pose_i].line_lm[ln_feat[~l_in & (ln_kf == pose_i)]] = -1
    return {'ok': True, 'keyframes': len(kfs), 'points': len(pt_ids), 'lines': len(ln_ids),
            'iterations': res.n_iterations, 'initial_cost': float(res.cost_history[0]),
            'final_cost': float(res.cost_history[-1]),
            'time_ms': 1e3 * (time.perf_counter() - t0), 'message': ''}


def with_retired(map_: Map, corr: dict) -> dict:
    """Return `corr` plus, for each culled keyframe, its live parent's correction (the
    landmarks it created move with the keyframe that now holds its place)."""
    out = dict(corr)
    for kf_id, (parent, _, _) in map_.retired.items():
        if kf_id not in out and parent in corr:
            out[kf_id] = corr[parent]
    return out


def move_landmarks(map_: Map, corr: dict, n_pts: int, n_lns: int) -> None:
    """Move the first n_pts points and n_lns lines with their creating keyframe's
    correction C = T_wc_new @ inv(T_wc_old) in `corr` {keyframe id: C} (others stay)."""
    corr = with_retired(map_, corr)
    C = np.tile(np.eye(4), (max(corr) + 1, 1, 1))
    for i, c in corr.items():
        C[i] = c
    for table, n, cols in ((map_.points, n_pts, ('pos',)), (map_.lines, n_lns, ('P', 'Q'))):
        first = table.first_kf[:n]
        ok = np.flatnonzero(table.alive[:n] & (first <= max(corr)))
        Ck = C[first[ok]]
        for c in cols:
            X = table._cols[c][ok]
            table._cols[c][ok] = np.einsum('nij,nj->ni', Ck[:, :3, :3], X) + Ck[:, :3, 3]


def propagate_corrections(map_: Map, corr: dict, optimised: list[int], n_pts: int,
                          n_lns: int) -> None:
    """Move keyframes and landmarks added during an optimisation with their parent's fix.

    Args:
        corr: {optimised keyframe id: C = T_wc_new @ inv(T_wc_old)}, updated in place with
            the corrections of the keyframes added since.
        optimised: sorted ids of the optimised keyframes.
        n_pts, n_lns: table sizes when the problem was gathered (newer ids were added).
    """
    opt = np.asarray(optimised)
    for kf_id in sorted(map_.keyframes):
        if kf_id in corr:
            continue
        parent = opt[max(0, np.searchsorted(opt, kf_id) - 1)]
        corr[kf_id] = corr[int(parent)]
        kf = map_.keyframes[kf_id]
        kf.T_wc = corr[kf_id] @ kf.T_wc
    corr.update(with_retired(map_, corr))
    for table, n, cols in ((map_.points, n_pts, ('pos',)), (map_.lines, n_lns, ('P', 'Q'))):
        for lm in range(n, len(table)):
            C = corr.get(int(table.first_kf[lm]))
            if C is None:
                continue
            for c in cols:
                table._cols[c][lm] = transform_points(C, table._cols[c][lm][None])[0]

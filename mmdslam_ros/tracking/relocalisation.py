"""Relocalisation after tracking loss (paper §III-A; ORB-SLAM's Relocalization).

Without a pose prediction the frame's ORB descriptors are matched exhaustively against a
few candidate keyframes (the most recent ones plus a spread over the map; no bag of
words needed at this map size), and PnP with RANSAC on the matched map points gives a
pose. The tracker then refines it against the local map; the map itself is kept.
"""
from __future__ import annotations

import cv2
import numpy as np

from mmdslam_ros.camera import Camera
from mmdslam_ros.tracking.config import MatchingConfig, TrackingConfig
from mmdslam_ros.tracking.features import FrameFeatures
from mmdslam_ros.tracking.landmarks import Map
from mmdslam_ros.tracking.matching import match_brute_force


def candidate_keyframes(map_: Map, n: int) -> list[int]:
    """Return up to `n` keyframe ids: the newest half and an even spread over the rest."""
    ids = sorted(map_.keyframes)
    if len(ids) <= n:
        return ids[::-1]
    newest = ids[-(n // 2):][::-1]
    rest = ids[:-(n // 2)]
    spread = [rest[i] for i in np.linspace(0, len(rest) - 1, n - len(newest)).astype(int)]
    return newest + spread[::-1]


def relocalise(map_: Map, feats: FrameFeatures, camera: Camera, cfg: TrackingConfig,
               matching: MatchingConfig) -> tuple[int, np.ndarray] | None:
    """Find the pose of a frame against the map's keyframes.

    `cfg` gives the candidates and the inliers needed, `matching` the ORB distance.

    Returns:
        (keyframe id, T_cw [4, 4]) for the keyframe with the most PnP inliers, or None.
    """
    best = None
    with map_.lock:
        cands = candidate_keyframes(map_, cfg.reloc_keyframes)
        data = []
        for kf_id in cands:
            kf = map_.keyframes[kf_id]
            has = np.flatnonzero(kf.point_lm >= 0)
            lm = kf.point_lm[has]
            alive = map_.points.alive[lm]
            has, lm = has[alive], lm[alive]
            data.append((kf_id, kf.features.points.desc[has], map_.points.pos[lm].copy()))
    K = camera.K
    px = camera.width / 640.0
    for kf_id, desc, P_w in data:
        qa, tb = match_brute_force(feats.points.desc, desc, matching.match_max_hamming, 0.8)
        if len(qa) < cfg.reloc_min_inliers:
            continue
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            P_w[tb].astype(np.float64), feats.points.uv[qa].astype(np.float64), K, None,
            iterationsCount=200, reprojectionError=4.0 * px, confidence=0.99,
            flags=cv2.SOLVEPNP_EPNP)
        if not ok or inliers is None or len(inliers) < cfg.reloc_min_inliers:
            continue
        if best is None or len(inliers) > best[0]:
            T = np.eye(4)
            T[:3, :3] = cv2.Rodrigues(rvec)[0]
            T[:3, 3] = tvec.ravel()
            best = (len(inliers), kf_id, T)
    if best is None:
        return None
    return best[1], best[2]

"""Descriptor matching for tracking and relocalisation (paper §III-A).

ORB points are matched by projection: each map point is compared only with keypoints
near where the predicted pose projects it (a k-d tree gives the candidates, Hamming
distances are computed for all candidates at once; the C++ kernel of `native` does the
same from a grid of keypoint cells). LBD lines are matched against
predicted segments with angle and distance checks. Brute-force matching (cv2) serves
relocalisation, where no pose prediction exists.
"""
from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree

from mmdslam_ros.tracking import native


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return Hamming distances between binary descriptors a [..., 32] and b [..., 32]."""
    # Popcount over 64-bit words: 4 words per 256-bit descriptor instead of 32 bytes.
    x = np.bitwise_xor(np.ascontiguousarray(a).view(np.uint64),
                       np.ascontiguousarray(b).view(np.uint64))
    return np.bitwise_count(x).sum(-1, dtype=np.int64)


def resolve_conflicts(query: np.ndarray, train: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Keep, for every train index claimed several times, only the closest match.

    Returns:
        [K] bool mask over the matches that survive.
    """
    if len(train) == 0:
        return np.zeros(0, dtype=bool)
    order = np.lexsort((dist, train))
    first = np.r_[True, np.diff(train[order]) != 0]
    keep = np.zeros(len(train), dtype=bool)
    keep[order[first]] = True
    return keep


def match_by_projection(uv_pred: np.ndarray, desc_map: np.ndarray, uv_feat: np.ndarray,
                        desc_feat: np.ndarray, radius: np.ndarray | float,
                        max_dist: int = 60, ratio: float = 0.9, k: int = 10,
                        tree: cKDTree | None = None) -> tuple:
    """Match projected map points to keypoints within a search radius.

    Args:
        uv_pred: [L, 2] predicted pixel positions of the map points.
        desc_map: [L, 32] map point descriptors.
        uv_feat: [N, 2] keypoint positions.
        desc_feat: [N, 32] keypoint descriptors.
        radius: search radius in px, scalar or [L].
        max_dist: largest Hamming distance accepted.
        ratio: best must be below ratio x second-best (when both lie in the radius).
        k: candidates examined per map point.
        tree: a k-d tree over uv_feat, to reuse across calls.

    Returns:
        (map indices [K], feature indices [K], Hamming distances [K]).
    """
    L, N = len(uv_pred), len(uv_feat)
    empty = (np.zeros(0, np.int64),) * 3
    if L == 0 or N == 0:
        return empty
    radius = np.broadcast_to(np.asarray(radius, dtype=np.float64), (L,))
    if tree is None and native.is_available() and np.isfinite(uv_feat).all():
        qi, ti, dist = native.match_projection(uv_pred, desc_map, radius, uv_feat, desc_feat,
                                               k, max_dist, ratio)
        keep = resolve_conflicts(qi, ti, dist)
        return qi[keep], ti[keep], dist[keep]
    tree = tree if tree is not None else cKDTree(uv_feat)
    k = min(k, N)
    d_px, idx = tree.query(uv_pred, k=k, distance_upper_bound=float(radius.max()))
    d_px, idx = d_px.reshape(L, k), idx.reshape(L, k)
    inside = (idx < N) & (d_px <= radius[:, None])
    # Most of the k slots are empty at tracking radii: compare only real candidates.
    rows_in, cols_in = np.nonzero(inside)
    ham = np.full((L, k), 1 << 20, dtype=np.int64)
    ham[rows_in, cols_in] = hamming(desc_map[rows_in], desc_feat[idx[rows_in, cols_in]])
    order = np.argsort(ham, axis=1)
    rows = np.arange(L)
    best, second = ham[rows, order[:, 0]], (ham[rows, order[:, 1]] if k > 1
                                            else np.full(L, 1 << 20))
    good = (best <= max_dist) & ((second >= 1 << 20) | (best < ratio * second))
    qi = np.flatnonzero(good)
    # best <= max_dist < 1 << 20, so the best slot of every accepted match is inside.
    ti = idx[qi, order[qi, 0]]
    dist = best[qi]
    keep = resolve_conflicts(qi, ti, dist)
    return qi[keep], ti[keep], dist[keep]


def _segment_angle(seg: np.ndarray) -> np.ndarray:
    return np.arctan2(seg[:, 3] - seg[:, 1], seg[:, 2] - seg[:, 0])


def line_candidates(seg_pred: np.ndarray, seg_feat: np.ndarray, max_angle_deg: float = 10.0,
                    max_dist: float = 15.0) -> np.ndarray:
    """Return [L, M] bool: detected segments geometrically compatible with each prediction.

    A candidate is nearly parallel to the prediction (undirected angle), its midpoint is
    close to the predicted infinite line, and the two segments overlap along it.
    """
    L, M = len(seg_pred), len(seg_feat)
    if L == 0 or M == 0:
        return np.zeros((L, M), bool)
    da = _segment_angle(seg_pred)[:, None] - _segment_angle(seg_feat)[None, :]
    da = np.abs((da + np.pi / 2) % np.pi - np.pi / 2)
    p, q = seg_pred[:, :2], seg_pred[:, 2:]
    d = q - p
    length = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    n = np.stack([-d[:, 1], d[:, 0]], 1) / length[:, None]
    u = d / length[:, None]
    mid = 0.5 * (seg_feat[:, :2] + seg_feat[:, 2:])
    rel = mid[None, :, :] - p[:, None, :]
    perp = np.abs(np.einsum('lmk,lk->lm', rel, n))
    along = np.einsum('lmk,lk->lm', rel, u)
    half_f = 0.5 * np.linalg.norm(seg_feat[:, 2:] - seg_feat[:, :2], axis=1)
    overlap = (along > -half_f[None, :]) & (along < length[:, None] + half_f[None, :])
    return (da < np.deg2rad(max_angle_deg)) & (perp < max_dist) & overlap


def match_lines(seg_pred: np.ndarray, desc_map: np.ndarray, seg_feat: np.ndarray,
                desc_feat: np.ndarray, max_angle_deg: float = 10.0, max_dist: float = 15.0,
                max_hamming: int = 80, ratio: float = 0.9, geo: np.ndarray | None = None
                ) -> tuple:
    """Match predicted 2D segments of map lines to detected segments (LBD + geometry).

    A candidate must be nearly parallel to the prediction (undirected angle), its midpoint
    close to the predicted infinite line, and the two segments must overlap along it.

    Args:
        seg_pred: [L, 4] predicted segments of map lines.
        desc_map: [L, 32] LBD descriptors of the map lines.
        seg_feat: [M, 4] detected segments.
        desc_feat: [M, 32] their descriptors.
        geo: [L, M] bool from `line_candidates` with the same gates, when already known.

    Returns:
        (map indices [K], feature indices [K], Hamming distances [K]).
    """
    L, M = len(seg_pred), len(seg_feat)
    if L == 0 or M == 0:
        return (np.zeros(0, np.int64),) * 3
    if geo is None and native.is_available():
        qi, ti, dist = native.match_lines(seg_pred, desc_map, seg_feat, desc_feat,
                                          max_angle_deg, max_dist, max_hamming, ratio)
        keep = resolve_conflicts(qi, ti, dist)
        return qi[keep], ti[keep], dist[keep]
    if geo is None:
        geo = line_candidates(seg_pred, seg_feat, max_angle_deg, max_dist)
    # Only the geometric candidates (a few per map line) need a descriptor distance.
    rows_g, cols_g = np.nonzero(geo)
    ham = np.full((L, M), 1 << 20, dtype=np.int64)
    ham[rows_g, cols_g] = hamming(desc_map[rows_g], desc_feat[cols_g])
    order = np.argsort(ham, axis=1)
    rows = np.arange(L)
    best = ham[rows, order[:, 0]]
    second = ham[rows, order[:, 1]] if M > 1 else np.full(L, 1 << 20)
    good = (best <= max_hamming) & ((second >= 1 << 20) | (best < ratio * second))
    qi = np.flatnonzero(good)
    ti = order[qi, 0]
    dist = best[qi]
    keep = resolve_conflicts(qi, ti, dist)
    return qi[keep], ti[keep], dist[keep]


def match_brute_force(desc_a: np.ndarray, desc_b: np.ndarray, max_dist: int = 60,
                      ratio: float = 0.8) -> tuple:
    """Match descriptors a [A, 32] to b [B, 32] exhaustively (cv2) with a ratio test.

    Returns:
        (indices into a [K], indices into b [K]).
    """
    if len(desc_a) < 2 or len(desc_b) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    pairs = matcher.knnMatch(np.ascontiguousarray(desc_a), np.ascontiguousarray(desc_b), k=2)
    qa, tb, dist = [], [], []
    for pair in pairs:
        if len(pair) == 2 and pair[0].distance <= max_dist and \
                pair[0].distance < ratio * pair[1].distance:
            qa.append(pair[0].queryIdx)
            tb.append(pair[0].trainIdx)
            dist.append(pair[0].distance)
    qa, tb, dist = np.array(qa, np.int64), np.array(tb, np.int64), np.array(dist)
    keep = resolve_conflicts(qa, tb, dist) if len(qa) else np.zeros(0, bool)
    return qa[keep], tb[keep]

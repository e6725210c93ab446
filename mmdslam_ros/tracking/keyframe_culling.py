"""Culling redundant keyframes (ORB-SLAM's local keyframe culling).

The keyframe rule makes a keyframe whenever tracking weakens, so a camera that lingers
or moves slowly leaves many keyframes that see the same landmarks. They add nothing to
the map but take the places of the fixed-size local BA window (`local_window`), so the
window spans less baseline and its landmarks are constrained by near-identical rays.
After each local BA, a keyframe of the new keyframe's covisible window is culled when at
least `kf_cull_ratio` of its close map points (depth in (0, `kf_cull_max_depth`], the
points whose RGB-D rows carry metric depth) are each seen by `kf_cull_observers` other
keyframes at the same, a finer or the next coarser pyramid level (Mur-Artal et al.,
ORB-SLAM, 2015, §VI-E: 90 %, three keyframes), and so are its map lines: where texture
is poor the lines carry the pose, and a rule on points alone culled the keyframes that
held them (lowtex_lines, --deterministic: 0.188 -> 0.208 cm, its largest jump 0.55 ->
0.92 cm). The first keyframe (the gauge) and the newest keyframes are never culled. A
culled keyframe is retired (`Map.retire_keyframe`) to the covisible keyframe sharing most
of its points.
"""
from __future__ import annotations

import numpy as np

from mmdslam_ros.tracking.config import BAConfig
from mmdslam_ros.tracking.landmarks import Map, MapKeyframe, id_mask


def _observations(map_: Map, point_ids: np.ndarray, line_ids: np.ndarray) -> tuple:
    """Every live keyframe's observations of the given landmarks: points (id, keyframe id,
    octave) [N] and lines (id, keyframe id) [M]."""
    in_p = id_mask(point_ids, len(map_.points))
    in_l = id_mask(line_ids, len(map_.lines))
    cols = [[], [], [], [], []]
    for kf in map_.keyframes.values():
        sel = np.flatnonzero(in_p[kf.point_lm])
        cols[0].append(kf.point_lm[sel])
        cols[1].append(np.full(len(sel), kf.id))
        cols[2].append(kf.features.points.octave[sel])
        lid = kf.line_lm[in_l[kf.line_lm]]
        cols[3].append(lid)
        cols[4].append(np.full(len(lid), kf.id))
    return tuple(np.concatenate(c).astype(np.int64) for c in cols)


def _close_points(map_: Map, kf: MapKeyframe, cfg: BAConfig) -> np.ndarray:
    """Keypoint indices of `kf`'s alive map points with depth in (0, kf_cull_max_depth]."""
    depth = kf.features.points.depth
    sel = np.flatnonzero((kf.point_lm >= 0) & (depth > 0) & (depth <= cfg.kf_cull_max_depth))
    return sel[map_.points.alive[kf.point_lm[sel]]]


def _alive_lines(map_: Map, kf: MapKeyframe) -> np.ndarray:
    lid = kf.line_lm[kf.line_lm >= 0]
    return lid[map_.lines.alive[lid]]


def _count_per(ids: np.ndarray, targets: np.ndarray, n: int) -> np.ndarray:
    """How often each of `targets` (unique ids below n) occurs in `ids`."""
    pos = np.full(n + 1, -1, np.int64)
    pos[targets] = np.arange(len(targets))
    hit = pos[ids]
    return np.bincount(hit[hit >= 0], minlength=len(targets))


def redundancy(map_: Map, kf: MapKeyframe, own: tuple, obs: tuple, dead_kfs: np.ndarray,
               cfg: BAConfig) -> tuple[int, int, int, int]:
    """Return (close points of `kf`, those seen by enough other keyframes at its scale,
    lines of `kf`, those seen by enough other keyframes).

    Args:
        own: (`_close_points`, `_alive_lines`) of `kf`.
        obs: `_observations` of (at least) those landmarks; dead_kfs: lookup by keyframe
            id, True for keyframes culled since it was gathered.
    """
    ids, kfs, octs, l_ids, l_kfs = obs
    sel, lid = own
    pid = kf.point_lm[sel]
    others = (kfs != kf.id) & ~dead_kfs[kfs]
    # The other observation's level at most one above this keyframe's own.
    level = np.full(len(map_.points) + 1, np.iinfo(np.int64).min, np.int64)
    level[pid] = kf.features.points.octave[sel]
    fine = others & (octs <= level[ids] + 1)
    counts = _count_per(ids[fine], pid, len(map_.points))
    others_l = (l_kfs != kf.id) & ~dead_kfs[l_kfs]
    counts_l = _count_per(l_ids[others_l], lid, len(map_.lines))
    return (len(pid), int(np.count_nonzero(counts >= cfg.kf_cull_observers)),
            len(lid), int(np.count_nonzero(counts_l >= cfg.kf_cull_observers)))


def is_redundant(counts: tuple[int, int, int, int], ratio: float) -> bool:
    """Whether a keyframe with `redundancy` counts is culled: its close points and its
    lines each at least `ratio` redundant (a keyframe without close points never is)."""
    n_pts, red_pts, n_lns, red_lns = counts
    return n_pts > 0 and red_pts > ratio * n_pts and (n_lns == 0 or red_lns > ratio * n_lns)


def cull_keyframes(map_: Map, kf: MapKeyframe, cfg: BAConfig) -> list[int]:
    """Retire the redundant keyframes of `kf`'s covisible window; return their ids.

    Call it holding the map lock, after the local BA of `kf`. Keyframes with an id of
    `kf`'s or newer (not yet mapped) and keyframe 0 are kept.
    """
    if cfg.kf_cull_ratio <= 0 or kf.id not in map_.keyframes:
        return []
    candidates = [i for i in map_.covisible(kf.id, cfg.local_window)[1:] if 0 < i < kf.id]
    if not candidates:
        return []
    kfs = [map_.keyframes[c] for c in candidates]
    own = [(_close_points(map_, k, cfg), _alive_lines(map_, k)) for k in kfs]
    obs = _observations(map_, np.concatenate([k.point_lm[s] for k, (s, _) in zip(kfs, own)]),
                        np.concatenate([lid for _, lid in own]))
    dead = np.zeros(max(map_.keyframes) + 2, bool)
    culled = []
    for c, k, mine in zip(candidates, kfs, own):
        if not is_redundant(redundancy(map_, k, mine, obs, dead, cfg), cfg.kf_cull_ratio):
            continue
        parents = map_.covisible(c, 2)[1:]
        if not parents:
            continue
        map_.retire_keyframe(c, parents[0])
        dead[c] = True
        culled.append(c)
    return culled

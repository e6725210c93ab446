"""The tracker's sparse map: keyframes, map points and map lines (paper §III-A).

Landmarks live in column tables (`MapPoints`, `MapLines`) indexed by landmark id, so the
per-frame path projects and matches them with numpy instead of Python objects; a row
holds what ORB-SLAM keeps per MapPoint (position, descriptor, viewing normal, found and
visible counts, observation count) or per MapLine (two endpoints instead of one
position). Observations are the keyframes' landmark-id arrays. One re-entrant lock
guards the whole map: the tracker reads it, local mapping writes it from its thread.

A keyframe that local mapping culls as redundant (`keyframe_culling`) leaves `keyframes`
for `retired`, which keeps its pose relative to a live parent: frames tracked against it,
and the Gaussians the mapper seeded from it, follow every later correction of the parent.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse

from mmdslam_ros.camera import Camera
from mmdslam_ros.geometry import se3_inverse
from mmdslam_ros.tracking.features import FrameFeatures


def id_mask(ids: np.ndarray, n: int) -> np.ndarray:
    """Return a lookup mask [n + 1] that is True at `ids` (in 0..n-1); index -1 is False.

    Indexing it with a keyframe's landmark column (-1 = no landmark) replaces np.isin,
    which sorts every time.
    """
    mask = np.zeros(n + 1, bool)
    mask[ids] = True
    return mask


class _Table:
    """Growable column table; subclasses name the columns and their trailing shapes."""

    COLUMNS: dict = {}

    def __init__(self, capacity: int = 1024):
        self._n = 0
        self._cols = {name: np.zeros((capacity,) + shape, dtype)
                      for name, (shape, dtype) in self.COLUMNS.items()}

    def __len__(self) -> int:
        return self._n

    def __getattr__(self, name):
        cols = self.__dict__.get('_cols')
        if cols is not None and name in cols:
            return cols[name][:self._n]
        raise AttributeError(name)

    def add(self, **values) -> np.ndarray:
        """Append rows given as column arrays of equal length; return their new ids [K]."""
        k = len(next(iter(values.values())))
        need = self._n + k
        cap = len(next(iter(self._cols.values())))
        if need > cap:
            new_cap = max(need, 2 * cap)
            for name, col in self._cols.items():
                grown = np.zeros((new_cap,) + col.shape[1:], col.dtype)
                grown[:self._n] = col[:self._n]
                self._cols[name] = grown
        for name, (shape, dtype) in self.COLUMNS.items():
            if name in values:
                self._cols[name][self._n:need] = values[name]
            elif name == 'alive':
                self._cols[name][self._n:need] = True
        ids = np.arange(self._n, need)
        self._n = need
        return ids


class MapPoints(_Table):
    """Map points: one row per point id."""

    COLUMNS = {
        'pos': ((3,), np.float64),       # world position
        'desc': ((32,), np.uint8),       # ORB descriptor of the creating observation
        'normal': ((3,), np.float64),    # mean viewing direction (unit)
        'color': ((3,), np.uint8),       # RGB at the creating observation
        'found': ((), np.int64),         # frames in which it was matched
        'visible': ((), np.int64),       # frames in whose view it projected
        'n_obs': ((), np.int64),         # keyframes observing it
        'first_kf': ((), np.int64),      # keyframe that created it
        'alive': ((), bool),             # False once culled
    }


class MapLines(_Table):
    """Map lines: one row per 3D segment id."""

    COLUMNS = {
        'P': ((3,), np.float64),         # world endpoint P
        'Q': ((3,), np.float64),         # world endpoint Q
        'length0': ((), np.float64),     # |PQ| when created (m)
        'desc': ((32,), np.uint8),       # LBD descriptor of the creating observation
        # Variance beyond the configured model of its 2D / 3D terms, in units of it,
        # estimated from its BA residuals (line_reliability); 0 until measured.
        'excess_2d': ((), np.float64),
        'excess_3d': ((), np.float64),
        'found': ((), np.int64),
        'visible': ((), np.int64),
        'n_obs': ((), np.int64),
        'first_kf': ((), np.int64),
        'alive': ((), bool),
    }


@dataclass
class MapKeyframe:
    """A keyframe of the tracker's map: its features and which landmark each one sees.

    Internal to tracking; what leaves it is the neutral record `mmdslam_ros.keyframe.
    Keyframe` (pixels, pose and observed landmarks), made from this one by the tracker.
    """

    id: int
    stamp: float
    T_wc: np.ndarray                  # [4, 4] camera-to-world (updated by BA)
    features: FrameFeatures
    point_lm: np.ndarray              # [N] map point id per keypoint, -1 if none
    line_lm: np.ndarray               # [M] map line id per segment, -1 if none
    color: np.ndarray                 # [H, W, 3] uint8
    depth: np.ndarray                 # [H, W] float32 metres
    camera: Camera
    n_tracked: int = 0                # landmarks tracked when it was made (keyframe cue)
    n_tracked_lines: int = 0
    processed: bool = field(default=False)  # local mapping has seen it


class Map:
    """Keyframes plus landmark tables, guarded by one re-entrant lock."""

    def __init__(self):
        self.lock = threading.RLock()
        self.epoch = 0  # bumped when loop closing or global BA move the whole map
        self.keyframes: dict[int, MapKeyframe] = {}
        # Culled keyframes: id -> (live parent id, T_parent_kf [4, 4], stamp).
        self.retired: dict[int, tuple[int, np.ndarray, float]] = {}
        self.points = MapPoints()
        self.lines = MapLines()
        self._next_kf = 0

    def new_keyframe_id(self) -> int:
        """Reserve the next keyframe id."""
        with self.lock:
            kf_id = self._next_kf
            self._next_kf += 1
            return kf_id

    def add_keyframe(self, kf: MapKeyframe) -> None:
        """Insert a keyframe and count its observations."""
        with self.lock:
            self.keyframes[kf.id] = kf
            self._count_observations(kf, +1)

    def retire_keyframe(self, kf_id: int, parent_id: int) -> None:
        """Cull keyframe `kf_id`: drop its observations and keep its pose relative to the
        live keyframe `parent_id` (keyframes retired under it move to `parent_id`)."""
        with self.lock:
            kf = self.keyframes.pop(kf_id)
            parent = self.keyframes[parent_id]
            self._count_observations(kf, -1)
            rel = se3_inverse(parent.T_wc) @ kf.T_wc
            for child, (p, rel_c, stamp) in self.retired.items():
                if p == kf_id:
                    self.retired[child] = (parent_id, rel @ rel_c, stamp)
            self.retired[kf_id] = (parent_id, rel, kf.stamp)
            # Landmarks no keyframe observes any more are gone with it.
            for table, lm in ((self.points, kf.point_lm), (self.lines, kf.line_lm)):
                lm = lm[lm >= 0]
                table._cols['alive'][lm[table.n_obs[lm] <= 0]] = False

    def live_id(self, kf_id: int) -> int:
        """Return `kf_id`, or the live keyframe a retired one is attached to."""
        with self.lock:
            return kf_id if kf_id in self.keyframes else self.retired[kf_id][0]

    def pose_wc(self, kf_id: int) -> np.ndarray:
        """Return the current T_wc of keyframe `kf_id`, live or retired."""
        with self.lock:
            kf = self.keyframes.get(kf_id)
            if kf is not None:
                return kf.T_wc
            parent, rel, _ = self.retired[kf_id]
            return self.keyframes[parent].T_wc @ rel

    def all_poses(self) -> dict[int, tuple[float, np.ndarray]]:
        """Return {keyframe id: (stamp, T_wc)} of every keyframe ever made, retired ones
        included (at their parent's current pose)."""
        with self.lock:
            out = {i: (k.stamp, k.T_wc.copy()) for i, k in self.keyframes.items()}
            for i, (_, _, stamp) in self.retired.items():
                out[i] = (stamp, self.pose_wc(i).copy())
            return dict(sorted(out.items()))

    def _count_observations(self, kf: MapKeyframe, sign: int) -> None:
        pts = kf.point_lm[kf.point_lm >= 0]
        np.add.at(self.points._cols['n_obs'], pts, sign)
        lns = kf.line_lm[kf.line_lm >= 0]
        np.add.at(self.lines._cols['n_obs'], lns, sign)

    def shared_points(self, ids: list[int]):
        """Return the shared map point counts of keyframes `ids` as a sparse [K, K] matrix
        (csr; row / column n is ids[n]); the caller holds the lock."""
        rows, cols = [], []
        for n, i in enumerate(ids):
            lm = self.keyframes[i].point_lm
            lm = np.unique(lm[lm >= 0])
            rows.append(np.full(len(lm), n))
            cols.append(lm)
        rows = np.concatenate(rows) if rows else np.zeros(0, np.int64)
        cols = np.concatenate(cols) if cols else np.zeros(0, np.int64)
        M = scipy.sparse.csr_matrix((np.ones(len(rows)), (rows, cols)),
                                    shape=(len(ids), len(self.points)))
        return (M @ M.T).tocsr()

    @staticmethod
    def strong_pairs(shared, min_shared: int, min_gap: int) -> tuple:
        """Return (rows, cols) of the pairs of `shared_points` at least `min_gap` apart
        that share at least `min_shared` points."""
        upper = scipy.sparse.triu(shared, k=min_gap).tocoo()
        keep = upper.data >= min_shared
        return upper.row[keep], upper.col[keep]

    def covisible(self, kf_id: int, n: int) -> list[int]:
        """Return up to `n` keyframe ids sharing most map points with `kf_id` (itself first;
        for a culled keyframe, its live parent's)."""
        with self.lock:
            kf_id = self.live_id(kf_id)
            ref = self.keyframes[kf_id].point_lm
            in_ref = id_mask(ref[ref >= 0], len(self.points))
            scores = []
            for other_id, other in self.keyframes.items():
                if other_id == kf_id:
                    continue
                # Index -1 (no landmark) reads the last entry, which is never set.
                shared = np.count_nonzero(in_ref[other.point_lm])
                if shared > 0:
                    scores.append((shared, other_id))
            scores.sort(reverse=True)
            return [kf_id] + [i for _, i in scores[:max(0, n - 1)]]

    def local_points(self, kf_ids: list[int]) -> np.ndarray:
        """Return the alive map point ids seen by the keyframes `kf_ids` [K]."""
        with self.lock:
            ids = [self.keyframes[i].point_lm for i in kf_ids if i in self.keyframes]
            if not ids:
                return np.zeros(0, np.int64)
            ids = np.unique(np.concatenate(ids))
            ids = ids[ids >= 0]
            return ids[self.points.alive[ids]]

    def local_lines(self, kf_ids: list[int]) -> np.ndarray:
        """Return the alive map line ids seen by the keyframes `kf_ids` [K]."""
        with self.lock:
            ids = [self.keyframes[i].line_lm for i in kf_ids if i in self.keyframes]
            if not ids:
                return np.zeros(0, np.int64)
            ids = np.unique(np.concatenate(ids))
            ids = ids[ids >= 0]
            return ids[self.lines.alive[ids]]

    def cull_points(self, ids: np.ndarray) -> None:
        """Mark map points dead and remove them from every keyframe's observations."""
        if len(ids) == 0:
            return
        with self.lock:
            self.points._cols['alive'][ids] = False
            dead = id_mask(ids, len(self.points))
            for kf in self.keyframes.values():
                kf.point_lm[dead[kf.point_lm]] = -1

    def cull_lines(self, ids: np.ndarray) -> None:
        """Mark map lines dead and remove them from every keyframe's observations."""
        if len(ids) == 0:
            return
        with self.lock:
            self.lines._cols['alive'][ids] = False
            dead = id_mask(ids, len(self.lines))
            for kf in self.keyframes.values():
                kf.line_lm[dead[kf.line_lm]] = -1

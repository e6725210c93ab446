"""Point and line features of one RGB-D frame (paper §III-A, eqs. 1-6 inputs).

Points: ORB on an 8-level pyramid (scale 1.2), spread over a grid of cells, with the
per-level noise variance sigma^2 = scale^(2 level) that weights eq. 1 and eq. 2.
Lines: EDLines (`cv2.ximgproc` EdgeDrawing) on the full-resolution image, LBD
descriptors (`line_descriptor`; OpenCV's `cv2.line_descriptor` with `line_descriptor:
opencv`), and 3D endpoints fitted robustly to the back-projected depth along the segment
(the beta(p), beta(q) of eqs. 4-6).
"""
from __future__ import annotations

import functools
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from mmdslam_ros.camera import Camera
from mmdslam_ros.tracking import line_descriptor, native
from mmdslam_ros.tracking.config import FeatureConfig


@dataclass
class PointFeatures:
    """ORB keypoints of a frame."""

    uv: np.ndarray        # [N, 2] float64 pixel positions (level-0 coordinates)
    octave: np.ndarray    # [N] int pyramid level
    angle: np.ndarray     # [N] float orientation (degrees)
    sigma2: np.ndarray    # [N] float noise variance scale^(2 level)
    desc: np.ndarray      # [N, 32] uint8 ORB descriptors
    depth: np.ndarray     # [N] float metres, 0 where invalid

    def __len__(self) -> int:
        return len(self.uv)


@dataclass
class LineFeatures:
    """Line segments of a frame with LBD descriptors and depth-fitted 3D endpoints."""

    seg: np.ndarray       # [M, 4] float64 endpoints (px, py, qx, qy)
    desc: np.ndarray      # [M, 32] uint8 LBD descriptors
    P_c: np.ndarray       # [M, 3] camera-frame 3D endpoint of p (beta(p))
    Q_c: np.ndarray       # [M, 3] camera-frame 3D endpoint of q (beta(q))
    # [M] bool: the depth jumps across the segment (an occluding contour), so its 3D
    # endpoints are not a measurement and it keeps only its image term (eq. 3).
    occluding: np.ndarray | None = None

    def __post_init__(self):
        if self.occluding is None:
            self.occluding = np.zeros(len(self.seg), bool)

    def __len__(self) -> int:
        return len(self.seg)

    def subset(self, idx: np.ndarray) -> LineFeatures:
        """Return the segments `idx` (indices or a mask) as new line features."""
        return LineFeatures(self.seg[idx], self.desc[idx], self.P_c[idx], self.Q_c[idx],
                            self.occluding[idx])

    @staticmethod
    def empty() -> LineFeatures:
        """Return a frame's line features when lines are off or none were found."""
        return LineFeatures(np.zeros((0, 4)), np.zeros((0, 32), np.uint8),
                            np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, bool))


class FrameFeatures:
    """Everything the tracker extracts from one frame.

    The lines may still be in the making on the extractor's worker thread (`extract`):
    `lines` waits for them the first time it is read.
    """

    def __init__(self, points: PointFeatures, lines: LineFeatures | Future):
        """Pair a frame's points with its lines (or the future of them)."""
        self.points = points
        self._lines = lines

    @property
    def lines(self) -> LineFeatures:
        """Return the frame's line features (waiting for them if still being extracted)."""
        if isinstance(self._lines, Future):
            self._lines = self._lines.result()
        return self._lines


def clean_depth(depth: np.ndarray, depth_min: float, depth_max: float) -> np.ndarray:
    """Return depth [H, W] float32 with NaN, inf, negative and out-of-range values set to 0."""
    d = np.asarray(depth, dtype=np.float32)
    bad = ~np.isfinite(d) | (d < depth_min) | (d > depth_max)
    if bad.any():
        d = d.copy()
        d[bad] = 0.0
    return d


def sample_depth(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Read depth [H, W] at the nearest pixel of each uv [N, 2]; 0 outside the image."""
    h, w = depth.shape
    u = np.rint(uv[:, 0]).astype(np.int64)
    v = np.rint(uv[:, 1]).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.zeros(len(uv), dtype=np.float64)
    out[inside] = depth[v[inside], u[inside]]
    return out


def robust_depth(depth: np.ndarray, uv: np.ndarray, radius: int = 2,
                 max_jump: float = 0.04) -> np.ndarray:
    """Read each keypoint's depth from its neighbourhood, refusing it across a depth edge.

    A keypoint is a corner of the colour image, which on real sensors rarely sits on the
    same pixel as its depth: colour and depth come from two cameras (misregistration of
    a few to tens of pixels), and silhouettes carry flying pixels. Near a depth
    discontinuity the nearest depth pixel may belong to either surface, and a wrong one
    puts a metric error of the jump size into eq. 2. So the depth of a keypoint is the
    median of the valid pixels in its (2 radius + 1)^2 window, and 0 (no depth: eq. 1,
    the 2D row) when that window spans a jump larger than `max_jump` x depth or holds
    fewer than half valid pixels.

    Args:
        depth: [H, W] float32 metres, 0 = invalid.
        uv: [N, 2] keypoint positions.
        radius: half-size of the window in pixels (0 reads the nearest pixel only).
        max_jump: largest accepted (max - min) / median depth inside the window.

    Returns:
        [N] float64 depth in metres, 0 where missing or ambiguous.
    """
    if radius <= 0 or len(uv) == 0:
        return sample_depth(depth, uv)
    if depth.dtype == np.float32 and native.is_available():
        return native.robust_depth(depth, uv, radius, max_jump)
    h, w = depth.shape
    offs = np.arange(-radius, radius + 1)
    u = np.rint(uv[:, 0]).astype(np.int64)
    v = np.rint(uv[:, 1]).astype(np.int64)
    uu = u[:, None, None] + offs[None, None, :]
    vv = v[:, None, None] + offs[None, :, None]
    inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    patch = depth[np.clip(vv, 0, h - 1), np.clip(uu, 0, w - 1)].astype(np.float64)
    # Invalid pixels sort last as +inf: the first n_valid entries of each row are the
    # valid depths in order, which gives min, median and max without NaN reductions.
    patch = np.where(inside & (patch > 0), patch, np.inf).reshape(len(uv), -1)
    patch.sort(axis=1)
    n_valid = np.count_nonzero(np.isfinite(patch), axis=1)
    rows = np.arange(len(uv))
    last = np.maximum(n_valid - 1, 0)
    with np.errstate(invalid='ignore'):  # inf - inf in windows without any depth
        med = 0.5 * (patch[rows, last // 2] + patch[rows, (last + 1) // 2])
        spread = patch[rows, last] - patch[:, 0]
        ok = (2 * n_valid >= patch.shape[1]) & (spread <= max_jump * med)
    return np.where(ok, med, 0.0)


def spread_over_grid(uv: np.ndarray, response: np.ndarray, cell: float, n_keep: int,
                     ) -> np.ndarray:
    """Pick up to `n_keep` keypoints, taking the best of every cell before any second-best.

    Args:
        uv: [N, 2] keypoint positions.
        response: [N] corner scores (higher is better).
        cell: cell size in pixels.
        n_keep: number of keypoints to keep.

    Returns:
        [K] indices into the keypoints, K = min(N, n_keep).
    """
    if len(uv) <= n_keep:
        return np.arange(len(uv))
    cells = np.floor(uv / cell).astype(np.int64)
    cell_id = cells[:, 0] * 100003 + cells[:, 1]
    # Rank every keypoint inside its cell by response: round-robin over cells.
    order = np.lexsort((-response, cell_id))
    sorted_cells = cell_id[order]
    starts = np.r_[0, np.flatnonzero(np.diff(sorted_cells)) + 1]
    run_start = np.repeat(starts, np.diff(np.r_[starts, len(order)]))
    rank = np.empty(len(uv), dtype=np.int64)
    rank[order] = np.arange(len(order)) - run_start
    pick = np.lexsort((-response, rank))[:n_keep]
    return np.sort(pick)


class FeatureExtractor:
    """Extract ORB points and EDLines+LBD lines from RGB-D frames of one camera."""

    def __init__(self, camera: Camera, config: FeatureConfig = FeatureConfig()):
        """Create the detectors for `camera` images with the tunables of `config`."""
        self.camera = camera
        self.cfg = config
        self.px_scale = camera.width / 640.0
        self._orb = cv2.ORB_create(nfeatures=int(2 * config.n_features),
                                   scaleFactor=config.scale_factor, nlevels=config.n_levels,
                                   edgeThreshold=19, patchSize=31,
                                   fastThreshold=config.fast_threshold)
        self.sigma2_levels = config.scale_factor ** (2.0 * np.arange(config.n_levels))
        if config.use_lines:
            self._ed = cv2.ximgproc.createEdgeDrawing()
            params = cv2.ximgproc.EdgeDrawing.Params()
            params.MinLineLength = int(max(10, config.min_line_length * self.px_scale))
            params.NFAValidation = True
            self._ed.setParams(params)
            if config.line_descriptor == 'opencv':
                self._lbd = cv2.line_descriptor.BinaryDescriptor.createBinaryDescriptor()
            elif config.line_descriptor != 'lbd':
                raise ValueError(f"line_descriptor must be 'lbd' or 'opencv', got "
                                 f"{config.line_descriptor!r}")
        self._worker: ThreadPoolExecutor | None = None  # lines beside ORB (`extract`)

    def extract(self, gray: np.ndarray, depth: np.ndarray) -> FrameFeatures:
        """Extract the features of one frame.

        Args:
            gray: [H, W] uint8 image.
            depth: [H, W] float32 metres, 0 = invalid (already cleaned).
        """
        if not self.cfg.use_lines:
            return FrameFeatures(self.extract_points(gray, depth), LineFeatures.empty())
        # EDLines and LBD run in OpenCV without the GIL, and a tracker needs the lines only
        # after a first pose fit to the points: on a second core the lines are extracted
        # (and described) while ORB runs and the points are matched here. The features do
        # not depend on which thread finishes first.
        if self._worker is None:
            self._worker = ThreadPoolExecutor(1, thread_name_prefix='lines')
        lines = self._worker.submit(self.extract_lines, gray, depth)
        try:
            points = self.extract_points(gray, depth)
        except BaseException:
            lines.cancel()
            raise
        return FrameFeatures(points, lines)

    def extract_points(self, gray: np.ndarray, depth: np.ndarray) -> PointFeatures:
        """Detect grid-spread ORB keypoints with descriptors, levels and depths."""
        kps, desc = self._orb.detectAndCompute(gray, None)
        return self._select_points(kps, desc, depth)

    def _select_points(self, kps, desc, depth: np.ndarray) -> PointFeatures:
        """Keep grid-spread keypoints of one detection and read their depths."""
        if desc is None or len(kps) == 0:
            return PointFeatures(np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0),
                                 np.zeros(0), np.zeros((0, 32), np.uint8), np.zeros(0))
        uv = cv2.KeyPoint_convert(kps).astype(np.float64)
        response = np.array([k.response for k in kps])
        octave = np.array([k.octave for k in kps], dtype=np.int64)
        angle = np.array([k.angle for k in kps])
        # Describing all candidates is cheaper than a second compute() pass over the kept
        # ones, which rebuilds the pyramid.
        keep = spread_over_grid(uv, response, self.cfg.grid_cell * self.px_scale,
                                self.cfg.n_features)
        uv, octave, angle, desc = uv[keep], octave[keep], angle[keep], desc[keep]
        radius = int(round(self.cfg.depth_edge_radius * self.px_scale))
        return PointFeatures(uv, octave, angle, self.sigma2_levels[octave], desc,
                             robust_depth(depth, uv, radius, self.cfg.depth_edge_jump))

    def detect_segments(self, gray: np.ndarray) -> np.ndarray:
        """Run EDLines and return the longest segments [M, 4] above the minimum length."""
        self._ed.detectEdges(gray)
        lines = self._ed.detectLines()
        if lines is None or len(lines) == 0:
            return np.zeros((0, 4))
        seg = lines.reshape(-1, 4).astype(np.float64)
        length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
        keep = np.flatnonzero(length >= self.cfg.min_line_length * self.px_scale)
        keep = keep[np.argsort(-length[keep], kind='stable')[:self.cfg.max_lines]]
        return seg[keep]

    def describe_segments(self, gray: np.ndarray, seg: np.ndarray) -> tuple:
        """Compute LBD descriptors of segments [M, 4]; return (kept indices [K], desc [K, 32])."""
        if len(seg) == 0:
            return np.zeros(0, np.int64), np.zeros((0, 32), np.uint8)
        if self.cfg.line_descriptor == 'lbd':
            return np.arange(len(seg)), line_descriptor.describe(gray, seg)
        keylines = [_keyline(i, s) for i, s in enumerate(seg)]
        out_lines, desc = self._lbd.compute(gray, keylines)
        if desc is None or len(out_lines) == 0:
            return np.zeros(0, np.int64), np.zeros((0, 32), np.uint8)
        # LBD may drop lines it cannot describe; class_id tells which survived.
        ids = np.array([k.class_id for k in out_lines], dtype=np.int64)
        return ids, desc

    def extract_lines(self, gray: np.ndarray, depth: np.ndarray) -> LineFeatures:
        """Detect, lift and describe segments; drop those without a 3D fit or an LBD."""
        seg = self.detect_segments(gray)
        if len(seg) == 0:
            return LineFeatures.empty()
        P, Q, ok = fit_segment_endpoints(seg, depth, self.camera, self.cfg.line_samples,
                                         self.cfg.line_min_valid, self.cfg.line_fit_tol)
        seg, P, Q = seg[ok], P[ok], Q[ok]
        if len(seg) == 0:
            return LineFeatures.empty()
        ids, desc = self.describe_segments(gray, seg)
        seg, P, Q = seg[ids], P[ids], Q[ids]
        occluding = (occluding_segments(seg, depth, self.cfg.line_samples,
                                        self.cfg.depth_edge_radius * self.px_scale,
                                        self.cfg.depth_edge_jump)
                     if self.cfg.line_edge_gate else np.zeros(len(seg), bool))
        return LineFeatures(seg, desc, P, Q, occluding)


def _keyline(i: int, s: np.ndarray):
    kl = cv2.line_descriptor.KeyLine()
    x1, y1, x2, y2 = (float(v) for v in s)
    kl.startPointX, kl.startPointY, kl.endPointX, kl.endPointY = x1, y1, x2, y2
    kl.sPointInOctaveX, kl.sPointInOctaveY = x1, y1
    kl.ePointInOctaveX, kl.ePointInOctaveY = x2, y2
    length = float(np.hypot(x2 - x1, y2 - y1))
    kl.lineLength, kl.size, kl.numOfPixels = length, length, int(length)
    kl.angle = float(np.arctan2(y2 - y1, x2 - x1))
    kl.pt = ((x1 + x2) / 2.0, (y1 + y2) / 2.0)
    kl.octave, kl.class_id, kl.response = 0, i, length
    return kl


def fit_segment_endpoints(seg: np.ndarray, depth: np.ndarray, camera: Camera,
                          n_samples: int = 24, min_valid: float = 0.5, tol: float = 0.02,
                          n_hypotheses: int = 16, seed: int = 0) -> tuple:
    """Fit 3D endpoints to segments from the depth sampled along them (RANSAC + PCA).

    Depth is read a little on both sides of a segment too, since an edge pixel often sits on
    a depth discontinuity; RANSAC keeps the 3D line most samples agree on. The endpoints are
    the points of the fitted 3D line closest to the viewing rays of the 2D endpoints.

    Args:
        seg: [M, 4] 2D segments (px, py, qx, qy).
        depth: [H, W] float32 metres, 0 = invalid.
        camera: intrinsics of the image.
        n_samples: samples along each segment (per side offset).
        min_valid: fraction of the positions along the segment that must support the fit.
        tol: inlier distance in metres at 1 m depth (scaled linearly with depth).
        n_hypotheses: RANSAC hypotheses per segment.
        seed: random seed for the hypotheses (deterministic output).

    Returns:
        (P [M, 3], Q [M, 3], ok [M] bool) camera-frame endpoints and which fits succeeded.
    """
    M = len(seg)
    if M == 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, bool)
    p, q = seg[:, :2], seg[:, 2:]
    offsets = np.array([0.0, -2.0, 2.0])
    # uv [M, S*3, 2]: on the segment and 2 px to either side.
    uv = _segment_samples(seg, np.linspace(0.0, 1.0, n_samples), offsets).reshape(M, -1, 2)
    S = uv.shape[1]
    z = sample_depth(depth, uv.reshape(-1, 2)).reshape(M, S)
    X = camera.backproject(uv.reshape(-1, 2), z.reshape(-1)).reshape(M, S, 3)
    valid = z > 0
    i, j = _hypotheses(M, S, n_hypotheses, seed)
    if native.is_available():
        inliers = native.line_ransac(X, valid, z, i, j, tol)
    else:
        inliers = _ransac_inliers(X, valid, z, i, j, tol)  # [M, S]
    # Support must span the segment: at an occluding edge only one side of it has the
    # line's depth, so count positions along the segment where any offset agrees.
    support = inliers.reshape(M, len(offsets), n_samples).any(1).mean(1)
    ok = support >= min_valid
    # Least-squares 3D line through each segment's inliers: weighted mean + principal axis.
    w = inliers.astype(np.float64)
    n_in = np.maximum(w.sum(1), 1.0)
    # Batched products (BLAS) rather than einsum: the same sums, a fifth of the time.
    c = (w[:, None, :] @ X)[:, 0] / n_in[:, None]
    Xc = (X - c[:, None, :]) * w[..., None]
    cov = Xc.transpose(0, 2, 1) @ Xc
    direction = np.linalg.eigh(cov)[1][:, :, -1]
    P = _closest_on_lines(c, direction, camera.backproject(p, np.ones(M)))
    Q = _closest_on_lines(c, direction, camera.backproject(q, np.ones(M)))
    # Endpoints behind the camera or collapsed mean the ray and line were near-parallel.
    ok &= (P[:, 2] > 0) & (Q[:, 2] > 0) & (np.linalg.norm(P - Q, axis=1) > 1e-3)
    return P, Q, ok


def _segment_samples(seg: np.ndarray, t: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Pixels [M, O, S, 2] at fractions t [S] along each segment [M, 4], shifted by each of
    `offsets` [O] px along its normal."""
    p, d = seg[:, :2], seg[:, 2:] - seg[:, :2]
    length = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    normal = np.stack([-d[:, 1], d[:, 0]], 1) / length[:, None]
    base = p[:, None, :] + t[None, :, None] * d[:, None, :]
    return base[:, None, :, :] + offsets[None, :, None, None] * normal[:, None, None, :]


def occluding_segments(seg: np.ndarray, depth: np.ndarray, n_samples: int, offset: float,
                       max_jump: float) -> np.ndarray:
    """Return [M] bool: segments across which the depth jumps (occluding contours).

    The depth `offset` px to either side of the segment, median over `n_samples` points
    along it, differs by more than `max_jump` of the nearer side's. At such an edge an
    RGB-D sensor reads mixed, shadowed or misregistered depth (and the 3D fit may take
    either side), as for keypoints on depth edges (`robust_depth`). A side without valid
    depth (a shadow) counts as a jump.
    """
    M = len(seg)
    if M == 0:
        return np.zeros(0, bool)
    uv = _segment_samples(seg, np.linspace(0.1, 0.9, n_samples), np.array([-offset, offset]))
    z = sample_depth(depth, uv.reshape(-1, 2)).reshape(M * 2, n_samples)
    a, b = _median_valid(z).reshape(M, 2).T
    near = np.fmin(a, b)
    return ~(np.abs(a - b) <= max_jump * near)


def _median_valid(z: np.ndarray) -> np.ndarray:
    """Row medians [M] of the positive entries of z [M, S]; NaN for a row with none.

    (np.nanmedian warns on such rows, and silencing it with warnings.catch_warnings is
    not thread-safe: this runs on the extractor's worker thread.)
    """
    valid = z > 0
    n = valid.sum(axis=1)
    ordered = np.sort(np.where(valid, z, np.inf), axis=1)
    lo = np.take_along_axis(ordered, np.maximum(n - 1, 0)[:, None] // 2, axis=1)[:, 0]
    hi = np.take_along_axis(ordered, (n // 2)[:, None], axis=1)[:, 0] if z.shape[1] else lo
    return np.where(n > 0, 0.5 * (lo + hi), np.nan)


@functools.lru_cache(maxsize=256)
def _hypotheses(M: int, S: int, n_hypotheses: int, seed: int) -> tuple:
    """Return the RANSAC sample pairs (i, j), each [M, H], drawn from `seed` (read-only).

    They depend only on the sizes and the seed, so a frame with as many segments as an
    earlier one reuses them instead of seeding a new generator (half a millisecond).
    """
    rng = np.random.default_rng(seed)
    i = rng.integers(0, S, size=(M, n_hypotheses))
    j = rng.integers(0, S, size=(M, n_hypotheses))
    i.flags.writeable = j.flags.writeable = False
    return i, j


def _ransac_inliers(X: np.ndarray, valid: np.ndarray, z: np.ndarray, i: np.ndarray,
                    j: np.ndarray, tol: float) -> np.ndarray:
    """Return the inliers [M, S] of each segment's best line through two of its samples.

    Args:
        X: [M, S, 3] back-projected samples; valid: [M, S] which have depth; z: [M, S].
        i, j: [M, H] the two samples of each hypothesis.
        tol: inlier distance at 1 m depth.
    """
    M = len(X)
    rows = np.arange(M)[:, None]
    A, B = X[rows, i], X[rows, j]                         # [M, H, 3]
    hyp_ok = valid[rows, i] & valid[rows, j] & (np.linalg.norm(B - A, axis=-1) > 1e-3)
    u = (B - A) / np.maximum(np.linalg.norm(B - A, axis=-1, keepdims=True), 1e-9)
    # Squared distance of every sample to every hypothesis line, from batched products
    # (|X - A|^2 - ((X - A).u)^2) rather than an [M, H, S, 3] difference array.
    Xt = X.transpose(0, 2, 1)                              # [M, 3, S]
    along = u @ Xt - np.einsum('mhk,mhk->mh', A, u)[..., None]   # [M, H, S]
    sq = (np.einsum('msk,msk->ms', X, X)[:, None, :] - 2.0 * (A @ Xt)
          + np.einsum('mhk,mhk->mh', A, A)[..., None])
    dist2 = sq - along * along
    thr = tol * np.maximum(z, 1e-3)[:, None, :]
    inl = (dist2 < thr * thr) & valid[:, None, :] & hyp_ok[..., None]
    best = np.argmax(inl.sum(-1), axis=1)
    return inl[np.arange(M), best]


def _closest_on_lines(c: np.ndarray, u: np.ndarray, ray: np.ndarray) -> np.ndarray:
    """Return the points c + s u [M, 3] of 3D lines closest to rays from the origin [M, 3]."""
    r = ray / np.linalg.norm(ray, axis=1, keepdims=True)
    b = np.einsum('mk,mk->m', u, r)
    denom = 1.0 - b * b
    s = (b * np.einsum('mk,mk->m', c, r) - np.einsum('mk,mk->m', c, u)) / np.maximum(denom, 1e-9)
    # A ray nearly parallel to the line has no stable closest point: keep the centroid.
    s = np.where(denom < 1e-9, 0.0, s)
    return c + s[:, None] * u

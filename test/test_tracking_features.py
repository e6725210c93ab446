"""Point and line features of the tracker (paper §III-A): ORB pyramid, EDLines, LBD, 3D fit."""
import cv2
import numpy as np
import pytest

from mmdslam_ros.camera import Camera
from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
from mmdslam_ros.geometry import se3_inverse, transform_points
from mmdslam_ros.tracking.config import FeatureConfig
from mmdslam_ros.tracking.features import (
    FeatureExtractor,
    clean_depth,
    fit_segment_endpoints,
    spread_over_grid,
)
from mmdslam_ros.tracking.matching import hamming, match_brute_force, match_lines

W, H = 320, 240


@pytest.fixture(scope='module')
def seq():
    return SyntheticSequence(noisy(SyntheticConfig('atlanta_room', W, H, n_frames=8)))


@pytest.fixture(scope='module')
def frames(seq):
    return [seq[i] for i in (0, 3)]


@pytest.fixture(scope='module')
def extractor(seq):
    return FeatureExtractor(seq.camera, FeatureConfig())


def _extract(extractor, frame):
    gray = cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY)
    return extractor.extract(gray, clean_depth(frame.depth, 0.1, 8.0))


def _point_line_distance(pts, a, b):
    """Distance of points [N, 3] to the infinite 3D lines through a [M, 3], b [M, 3] -> [N, M]."""
    u = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
    rel = pts[:, None, :] - a[None]
    along = np.einsum('nmk,mk->nm', rel, u)
    return np.linalg.norm(rel - along[..., None] * u[None], axis=-1)


def _point_segment_distance_2d(pts, a, b):
    """Distance of 2D points [N, 2] to segments a-b [M, 2] -> [N, M]."""
    d = b - a
    t = np.einsum('nmk,mk->nm', pts[:, None] - a[None], d) / np.maximum((d * d).sum(1), 1e-9)
    t = np.clip(t, 0, 1)
    closest = a[None] + t[..., None] * d[None]
    return np.linalg.norm(pts[:, None] - closest, axis=-1)


def test_orb_count_levels_and_sigma2(extractor, frames):
    pts = _extract(extractor, frames[0]).points
    cfg = extractor.cfg
    assert 0.5 * cfg.n_features <= len(pts) <= cfg.n_features
    assert pts.octave.min() >= 0 and pts.octave.max() < cfg.n_levels
    assert len(np.unique(pts.octave)) >= 5  # features come from many pyramid levels
    np.testing.assert_allclose(pts.sigma2, cfg.scale_factor ** (2 * pts.octave))
    assert pts.desc.shape == (len(pts), 32) and pts.desc.dtype == np.uint8
    # depth is the median of the keypoint's window (0 across a depth edge): where kept,
    # it agrees with the frame's depth at the keypoint to within the window's spread
    u, v = np.rint(pts.uv).astype(int).T
    at_pixel = clean_depth(frames[0].depth, 0.1, 8.0)[v, u]
    kept = pts.depth > 0
    assert kept.mean() > 0.7
    both = kept & (at_pixel > 0)
    np.testing.assert_allclose(pts.depth[both], at_pixel[both],
                               rtol=extractor.cfg.depth_edge_jump)


def test_grid_spread_takes_every_cell_before_second_best():
    rng = np.random.default_rng(0)
    # 200 strong corners packed into one cell, 20 weak ones spread over 20 other cells
    packed = rng.uniform(0, 9, (200, 2))
    spread = np.column_stack([np.arange(20) * 10 + 15.0, np.full(20, 55.0)])
    uv = np.vstack([packed, spread])
    response = np.r_[rng.uniform(50, 100, 200), rng.uniform(1, 2, 20)]
    keep = spread_over_grid(uv, response, cell=10.0, n_keep=40)
    assert len(keep) == 40
    assert set(range(200, 220)) <= set(keep.tolist())  # every weak lonely corner kept
    packed_kept = keep[keep < 200]
    # inside the crowded cell, the strongest corners win
    assert response[packed_kept].min() >= np.sort(response[:200])[-len(packed_kept)]


def test_orb_features_cover_more_cells_than_strongest_first(seq, frames):
    # a budget below what the detector finds, so that choosing matters
    extractor = FeatureExtractor(seq.camera, FeatureConfig(n_features=250))
    gray = cv2.cvtColor(frames[0].color, cv2.COLOR_RGB2GRAY)
    pts = _extract(extractor, frames[0]).points
    kps = extractor._orb.detect(gray, None)
    assert len(kps) > len(pts) == 250
    strongest = sorted(kps, key=lambda k: -k.response)[:len(pts)]

    def occupied(uv):
        return len({tuple(c) for c in np.floor(uv / np.array([W / 16, H / 12])).astype(int)})
    ours = occupied(pts.uv)
    plain = occupied(np.array([k.pt for k in strongest]))
    assert ours > plain
    # plain walls have no corners at all, so not every cell can be filled
    assert ours >= 0.25 * 16 * 12


def _visible_true_edges(seq, frame, min_px=50.0):
    """Project the true 3D edges into `frame`; keep long ones whose midpoint is not occluded."""
    gt = seq.line_segments_world(include_painted=True)
    T_cw = se3_inverse(frame.gt_pose)
    a, b = transform_points(T_cw, gt[:, 0]), transform_points(T_cw, gt[:, 1])
    keep = (a[:, 2] > 0.3) & (b[:, 2] > 0.3)
    a, b, gt = a[keep], b[keep], gt[keep]
    pa, pb = seq.camera.project(a), seq.camera.project(b)
    mid = seq.camera.project(0.5 * (a + b))
    inside = ((mid >= 2) & (mid < [W - 2, H - 2])).all(1)
    u, v = np.clip(np.rint(mid).astype(int), 0, [W - 1, H - 1]).T
    z_mid = 0.5 * (a[:, 2] + b[:, 2])
    # the rendered depth at the midpoint must be the edge itself (or just beside it)
    seen = inside & (np.abs(frame.depth[v, u] - z_mid) < 0.1 * z_mid)
    # clip to the image by sampling: the visible length must be long enough
    t = np.linspace(0, 1, 50)
    pts = pa[:, None] + t[None, :, None] * (pb - pa)[:, None]
    in_img = ((pts >= 0) & (pts < [W, H])).all(-1)
    vis_len = in_img.mean(1) * np.linalg.norm(pb - pa, axis=1)
    keep = seen & (vis_len > min_px)
    return pa[keep], pb[keep], gt[keep]


def _segments_on_edges(seg, pa, pb, tol=2.0):
    """Index of the true edge each segment lies on (all of 5 samples within tol), -1 if none."""
    t = np.linspace(0.1, 0.9, 5)
    out = np.full(len(seg), -1)
    for i, s in enumerate(seg):
        pts = s[:2] + t[:, None] * (s[2:] - s[:2])
        d = _point_segment_distance_2d(pts, pa, pb).max(0)
        if d.min() < tol:
            out[i] = int(np.argmin(d))
    return out


def test_edlines_finds_the_true_edges(seq, extractor, frames):
    frame = frames[0]
    gray = cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY)
    seg = extractor.detect_segments(gray)
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    assert 15 <= len(seg) <= extractor.cfg.max_lines
    assert length.min() >= extractor.cfg.min_line_length * W / 640
    pa, pb, _ = _visible_true_edges(seq, frame)
    assert len(pa) >= 5
    # recall: most long, visible true edges are covered by a detected segment (a painted
    # outline drawn as a band may be found on the band's other side, a few px away)
    on = _segments_on_edges(seg, pa, pb)
    assert len(set(on[on >= 0].tolist())) >= 0.5 * len(pa)


def test_line_endpoints_from_depth_lie_on_true_3d_edges(seq, extractor, frames):
    frame = frames[0]
    lines = _extract(extractor, frame).lines
    assert len(lines) >= 10
    pa, pb, gt = _visible_true_edges(seq, frame)
    on = _segments_on_edges(lines.seg, pa, pb)
    sel = np.flatnonzero(on >= 0)
    assert len(sel) >= 5
    P_w = transform_points(frame.gt_pose, lines.P_c[sel])
    Q_w = transform_points(frame.gt_pose, lines.Q_c[sel])
    a, b = gt[on[sel], 0], gt[on[sel], 1]
    err = np.maximum(np.diag(_point_line_distance(P_w, a, b)),
                     np.diag(_point_line_distance(Q_w, a, b)))
    # depth noise is 1.5 mm x z^2 (~1 cm at 2.6 m); at an occluding edge the fit may take the
    # surface behind, a few cm away, so ask it of most lines, not all
    assert np.mean(err < 0.03) >= 0.7
    # each 3D segment re-projects onto its own 2D segment
    uv_p = seq.camera.project(lines.P_c)
    assert np.median(np.linalg.norm(uv_p - lines.seg[:, :2], axis=1)) < 1.5


def test_line_fit_is_robust_to_a_depth_hole(extractor, frames):
    frame = frames[0]
    depth = clean_depth(frame.depth, 0.1, 8.0)
    seg = extractor.detect_segments(cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY))
    cam = extractor.camera
    seg = seg[np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1]) >= 40]
    P0, Q0, ok0 = fit_segment_endpoints(seg, depth, cam)
    assert ok0.sum() >= 10
    holed = depth.copy()
    for s in seg[ok0]:
        # punch out a hole 7 px wide over the middle fifth of every segment
        for t in np.linspace(0.4, 0.6, 10):
            u, v = np.rint(s[:2] + t * (s[2:] - s[:2])).astype(int)
            holed[max(v - 3, 0):v + 4, max(u - 3, 0):u + 4] = 0.0
    P1, Q1, ok1 = fit_segment_endpoints(seg, holed, cam)
    both = ok0 & ok1
    assert both.sum() >= 0.9 * ok0.sum()
    moved = np.maximum(np.linalg.norm(P1 - P0, axis=1), np.linalg.norm(Q1 - Q0, axis=1))[both]
    assert np.median(moved) < 0.01


def test_short_and_depthless_lines_are_dropped():
    cam = Camera(256.0, 256.0, 159.5, 119.5, W, H)
    img = np.full((H, W), 60, np.uint8)
    cv2.line(img, (40, 60), (280, 60), 220, 3)      # 240 px: kept
    cv2.line(img, (40, 180), (52, 180), 220, 3)     # 12 px: too short
    ex = FeatureExtractor(cam, FeatureConfig(min_line_length=40.0))
    seg = ex.detect_segments(img)
    assert len(seg) >= 1
    assert np.all(np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1]) >= 20.0)
    assert np.all(np.abs(seg[:, [1, 3]] - 60) < 4)
    # no depth at all: every line dropped
    assert len(ex.extract_lines(img, np.zeros((H, W), np.float32))) == 0
    # depth only under the first 20 % of the line: not enough support for a 3D fit
    depth = np.zeros((H, W), np.float32)
    depth[:, :88] = 2.0
    assert len(ex.extract_lines(img, depth)) == 0
    depth[:] = 2.0
    lines = ex.extract_lines(img, depth)
    assert len(lines) >= 1
    np.testing.assert_allclose(lines.P_c[:, 2], 2.0, atol=0.01)


def test_lbd_matching_between_nearby_frames_is_mostly_correct(seq, extractor, frames):
    f0, f1 = frames
    l0, l1 = _extract(extractor, f0).lines, _extract(extractor, f1).lines
    # plain descriptor matching (no geometry): check against the true re-projection
    qa, tb = match_brute_force(l0.desc, l1.desc, max_dist=80, ratio=0.9)
    assert len(qa) >= 10
    T_10 = se3_inverse(f1.gt_pose) @ f0.gt_pose
    pred_p = seq.camera.project(transform_points(T_10, l0.P_c[qa]))
    pred_q = seq.camera.project(transform_points(T_10, l0.Q_c[qa]))
    seg = l1.seg[tb]
    d = np.hypot(*(pred_q - pred_p).T)
    n = np.column_stack([-(pred_q - pred_p)[:, 1], (pred_q - pred_p)[:, 0]]) / d[:, None]
    mid = 0.5 * (seg[:, :2] + seg[:, 2:])
    perp = np.abs(np.einsum('nk,nk->n', mid - pred_p, n))
    assert np.mean(perp < 3.0) >= 0.8
    # projection-guided matching with the true pose: nearly all correct, and more of them
    qi, ti, _ = match_lines(np.hstack([pred_p, pred_q]), l0.desc[qa], l1.seg, l1.desc)
    assert len(qi) >= 0.8 * len(qa)
    assert np.mean(ti == tb[qi]) >= 0.9


def test_lines_extracted_on_the_worker_thread_equal_a_sequential_extraction(extractor,
                                                                            frames):
    gray = cv2.cvtColor(frames[1].color, cv2.COLOR_RGB2GRAY)
    depth = clean_depth(frames[1].depth, 0.1, 8.0)
    feats = extractor.extract(gray, depth)
    # Wait for the worker before extracting again on this thread: an extractor's EDLines
    # and LBD objects are not to be used from two threads at once (the tracker only ever
    # calls `extract`, whose one worker runs the frames' lines in turn).
    threaded = feats.lines
    points, lines = extractor.extract_points(gray, depth), extractor.extract_lines(gray, depth)
    assert len(threaded) == len(lines) >= 10
    for a, b in ((feats.points.uv, points.uv), (feats.points.desc, points.desc),
                 (feats.points.depth, points.depth), (threaded.seg, lines.seg),
                 (threaded.desc, lines.desc), (threaded.P_c, lines.P_c)):
        np.testing.assert_array_equal(a, b)


def test_hamming_matches_bit_count():
    rng = np.random.default_rng(1)
    a = rng.integers(0, 256, (6, 1, 32), dtype=np.uint8)
    b = rng.integers(0, 256, (6, 4, 32), dtype=np.uint8)
    np.testing.assert_array_equal(hamming(a, b), np.unpackbits(a ^ b, axis=-1).sum(-1))


def test_segments_across_a_depth_jump_are_occluding_and_lose_their_3d_term():
    """At an occluding contour an RGB-D sensor's depth is mixed, shadowed or shifted:
    such a segment keeps its image term only, as a keypoint on a depth edge does."""
    from mmdslam_ros.tracking.ba_problem import line_blocks
    from mmdslam_ros.tracking.config import BAConfig
    from mmdslam_ros.tracking.features import occluding_segments
    depth = np.full((H, W), 2.0, np.float32)
    depth[:, 160:] = 3.0                          # a box edge in front of a wall
    depth[:120, :40] = 2.0 + 0.01 * np.arange(40)  # a slanted floor: no jump
    seg = np.array([[160.0, 20.0, 160.0, 220.0],   # on the jump
                    [80.0, 30.0, 80.0, 200.0],     # on the flat near side
                    [5.0, 60.0, 35.0, 60.0],       # across the slope
                    [200.0, 100.0, 300.0, 100.0]])  # on the far side
    occ = occluding_segments(seg, depth, 16, 4.0, 0.04)
    np.testing.assert_array_equal(occ, [True, False, False, False])
    # A shadow (no depth) on one side counts as a jump.
    shadow = depth.copy()
    shadow[:, 70:80] = 0.0
    assert occluding_segments(seg[1:2], shadow, 16, 4.0, 0.04)[0]
    # The 3D line term of an occluding observation carries no information.
    B = np.array([[0.0, 0.0, 2.0], [0.0, 0.5, 2.0]])
    blocks = line_blocks(Camera(256.0, 256.0, 159.5, 119.5, W, H), BAConfig(), 0,
                         seg[:2], B[[0, 0]], B[[1, 1]], L_P=B[[0, 0]], L_Q=B[[1, 1]],
                         occluding=occ[:2])
    info_3d = blocks[1].info
    assert info_3d[0] == 0.0 and info_3d[1] > 0.0
    assert blocks[0].info[0] == blocks[0].info[1] > 0.0   # the image term is kept


def test_the_edge_gate_can_be_switched_off(extractor, frames):
    gray = cv2.cvtColor(frames[0].color, cv2.COLOR_RGB2GRAY)
    depth = clean_depth(frames[0].depth, 0.1, 8.0)
    on = extractor.extract_lines(gray, depth)
    assert on.occluding.any() and not on.occluding.all()
    off = FeatureExtractor(extractor.camera, FeatureConfig(line_edge_gate=False))
    assert not off.extract_lines(gray, depth).occluding.any()

"""Guards of the tracker's error terms as it uses them (paper §III-A, eqs. 2, 3 and 6).

`test_tracking_factors` checks each factor on its own; these tests check what the
tracker's pose fit makes of them, on small exact problems where each term has a job that
no other term can do:

- eq. 2: the RGB-D row must carry the depth error alone, weighted by the depth noise; then
  a keypoint whose depth is off by a few per cent is an outlier, not a mild inlier;
- eq. 3: the endpoint-to-line image error pins the pose to sub-pixel image lines when the
  back-projected (depth) endpoints are noisy;
- the motion prior: a fit on a few dozen weak points stays near the constant-velocity
  prediction; a fit on hundreds of well-spread points barely feels it;
- eq. 6: each observed endpoint is paired with the map endpoint it belongs to (P <-> p),
  whatever order the line detector reported them in.
"""
import numpy as np
import pytest

from mmdslam_ros.camera import Camera
from mmdslam_ros.geometry import se3_exp, se3_inverse, transform_points
from mmdslam_ros.tracking.ba_problem import PoseObservations, orient_observations, refine_pose
from mmdslam_ros.tracking.config import BAConfig
from mmdslam_ros.tracking.features import LineFeatures, PointFeatures

CAM = Camera(256.0, 256.0, 159.5, 119.5, 320, 240)
CFG = BAConfig()
# world-to-camera truth, and the prediction the fit starts from (4 cm, ~1.7 deg off)
T_TRUE = se3_exp(np.array([0.05, -0.02, 0.1, 0.02, -0.03, 0.01]))
T_START = se3_exp(np.array([0.03, -0.02, 0.02, 0.02, 0.015, -0.01])) @ T_TRUE


def pose_error(T_cw):
    """Return (translation error m, rotation error deg) of a world-to-camera pose."""
    D = se3_inverse(T_TRUE) @ T_cw
    angle = np.degrees(np.arccos(np.clip(0.5 * (np.trace(D[:3, :3]) - 1), -1, 1)))
    return float(np.linalg.norm(se3_inverse(T_cw)[:3, 3] - se3_inverse(T_TRUE)[:3, 3])), angle


def camera_points(rng, n, z_lo=1.5, z_hi=4.0):
    """Return points [n, 3] in the true camera frame, inside the image."""
    z = rng.uniform(z_lo, z_hi, n)
    uv = np.column_stack([rng.uniform(10, 310, n), rng.uniform(10, 230, n)])
    return CAM.backproject(uv, z)


def point_features(uv, depth):
    n = len(uv)
    return PointFeatures(uv=uv, octave=np.zeros(n, np.int64), angle=np.zeros(n),
                         sigma2=np.ones(n), desc=np.zeros((n, 32), np.uint8), depth=depth)


def no_points():
    return PoseObservations.from_points(np.zeros((0, 3)), point_features(
        np.zeros((0, 2)), np.zeros(0)), np.zeros(0, np.int64))


def line_problem(rng, n, depth_noise=0.0, reverse_every=0):
    """Return (map P [n, 3], map Q [n, 3], LineFeatures) of n lines seen by the true pose.

    Image segments are exact; the back-projected endpoints get `depth_noise` (m) per axis;
    every `reverse_every`-th observation lists its endpoints in the opposite order.
    """
    Pc = camera_points(rng, n, 1.5, 3.5)
    d = rng.normal(0, 1, (n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    Qc = Pc + rng.uniform(0.3, 0.6, (n, 1)) * d
    keep = (Qc[:, 2] > 1.0)
    uq = CAM.project(Qc[keep])
    keep[keep] = ((uq >= 0) & (uq < [320, 240])).all(1)
    Pc, Qc = Pc[keep], Qc[keep]
    T_wc = se3_inverse(T_TRUE)
    L_P, L_Q = transform_points(T_wc, Pc), transform_points(T_wc, Qc)
    seg = np.hstack([CAM.project(Pc), CAM.project(Qc)])
    Bp = Pc + rng.normal(0, depth_noise, Pc.shape)
    Bq = Qc + rng.normal(0, depth_noise, Qc.shape)
    if reverse_every:
        flip = np.arange(len(seg)) % reverse_every == 0
        seg[flip] = seg[flip][:, [2, 3, 0, 1]]
        Bp[flip], Bq[flip] = Bq[flip], Bp[flip].copy()
    feats = LineFeatures(seg, np.zeros((len(seg), 32), np.uint8), Bp, Bq)
    return L_P, L_Q, feats


# ------------------------------------------------------------------ eq. 2: the RGB-D row

def rgbd_problem(seed, n=200, bad_fraction=0.2, bad_scale=1.06):
    """Points with exact-ish pixels and Kinect-like depth; a fraction has a depth offset."""
    rng = np.random.default_rng(seed)
    Pc = camera_points(rng, n)
    uv = CAM.project(Pc) + rng.normal(0, 0.5, (n, 2))
    z = Pc[:, 2]
    depth = z + rng.normal(0, 1, n) * CFG.depth_sigma * z ** 2
    bad = np.zeros(n, bool)
    bad[rng.choice(n, int(bad_fraction * n), replace=False)] = True
    depth[bad] = z[bad] * bad_scale  # 9 cm at 1.5 m .. 24 cm at 4 m: a depth-edge outlier
    P_w = transform_points(se3_inverse(T_TRUE), Pc)
    obs = PoseObservations.from_points(P_w, point_features(uv, depth), np.arange(n))
    return obs, bad


@pytest.mark.parametrize('seed', [0, 1])
def test_depth_outliers_are_rejected_by_the_rgbd_row(seed):
    obs, bad = rgbd_problem(seed)
    T, p_in, _ = refine_pose(T_START, obs, CAM, CFG)
    # A 6% depth error is 10-40 sigma of the depth model but only ~1 px on the virtual
    # right coordinate: the depth row must be whitened by the depth noise to see it.
    assert np.count_nonzero(p_in[bad]) <= 0.1 * np.count_nonzero(bad)
    assert np.mean(p_in[~bad]) > 0.9
    t_err, r_err = pose_error(T)
    assert t_err < 0.005 and r_err < 0.2


# ---------------------------------------------------------------------- the motion prior

def _prediction(rng):
    """A constant-velocity prediction: ~1 cm and ~0.2 deg off the true pose."""
    return se3_exp(rng.normal(0, 0.01, 6) * [1, 1, 1, 0.3, 0.3, 0.3]) @ T_TRUE


def test_motion_prior_holds_a_weak_fit_near_the_prediction():
    free, held = [], []
    for seed in range(10):
        rng = np.random.default_rng(200 + seed)
        # 25 points in a small far patch: translation is barely constrained.
        uv = np.column_stack([rng.uniform(140, 180, 25), rng.uniform(100, 140, 25)])
        Pc = CAM.backproject(uv, rng.uniform(3.5, 4.0, 25))
        depth = Pc[:, 2] + rng.normal(0, 1, 25) * CFG.depth_sigma * Pc[:, 2] ** 2
        obs = PoseObservations.from_points(
            transform_points(se3_inverse(T_TRUE), Pc),
            point_features(CAM.project(Pc) + rng.normal(0, 1.0, (25, 2)), depth),
            np.arange(25))
        pred = _prediction(rng)
        free.append(pose_error(refine_pose(pred, obs, CAM, CFG)[0])[0])
        held.append(pose_error(refine_pose(pred, obs.with_prior(pred, 0.01, 1.0), CAM,
                                           CFG)[0])[0])
    assert np.mean(held) < 0.3 * np.mean(free)
    assert obs.with_prior(pred, 0.0, 1.0).prior is None        # 0 switches it off


def test_motion_prior_barely_moves_a_well_supported_fit():
    for seed in range(4):
        obs, _ = rgbd_problem(seed, n=300, bad_fraction=0.0)
        pred = _prediction(np.random.default_rng(300 + seed))
        T0 = refine_pose(pred, obs, CAM, CFG)[0]
        T1 = refine_pose(pred, obs.with_prior(pred, 0.01, 1.0), CAM, CFG)[0]
        assert np.linalg.norm(se3_inverse(T0)[:3, 3] - se3_inverse(T1)[:3, 3]) < 1e-3
        assert pose_error(T1)[0] < 0.003


# ------------------------------------------------------------- eq. 3: the line image term

@pytest.mark.parametrize('seed', [0, 1])
def test_image_line_term_pins_the_pose_when_line_depth_is_noisy(seed):
    rng = np.random.default_rng(10 + seed)
    L_P, L_Q, feats = line_problem(rng, 40, depth_noise=0.02)
    obs = no_points().with_lines(L_P, L_Q, feats, np.arange(len(L_P)), T_START)
    T, _, l_in = refine_pose(T_START, obs, CAM, CFG)
    assert np.mean(l_in) > 0.8
    t_err, r_err = pose_error(T)
    # Exact image lines fix the pose to well under the 2 cm noise of the back-projection;
    # the 3D term alone (eqs. 4-6) leaves several millimetres.
    assert t_err < 0.0015 and r_err < 0.05


# -------------------------------------------------------- eq. 6: endpoint pairing P <-> p

def test_observed_endpoints_are_paired_with_their_map_endpoints():
    rng = np.random.default_rng(20)
    L_P, L_Q, feats = line_problem(rng, 30, reverse_every=2)
    seg, Bp, Bq = orient_observations(L_P, L_Q, feats.seg, feats.P_c, feats.Q_c, T_START)
    Pc, Qc = transform_points(T_TRUE, L_P), transform_points(T_TRUE, L_Q)
    np.testing.assert_allclose(Bp, Pc, atol=1e-9)
    np.testing.assert_allclose(Bq, Qc, atol=1e-9)
    np.testing.assert_allclose(seg[:, :2], CAM.project(Pc), atol=1e-6)
    assert np.count_nonzero(np.any(seg != feats.seg, axis=1)) == len(seg[::2])


@pytest.mark.parametrize('seed', [0, 1])
def test_line_pose_fit_is_exact_whatever_the_endpoint_order(seed):
    rng = np.random.default_rng(30 + seed)
    L_P, L_Q, feats = line_problem(rng, 30, reverse_every=2)
    obs = no_points().with_lines(L_P, L_Q, feats, np.arange(len(L_P)), T_START)
    T, _, l_in = refine_pose(T_START, obs, CAM, CFG)
    assert np.all(l_in)  # a reversed line would cost ω·|PQ| per endpoint: an outlier
    t_err, r_err = pose_error(T)
    assert t_err < 1e-4 and r_err < 0.01

"""Mapping losses (eqs. 16-19) and Atlanta-world direction estimation."""
import numpy as np
import pytest
import torch

from mmdslam_ros.camera import Camera
from mmdslam_ros.evaluation.image_metrics import ssim
from mmdslam_ros.mapping.atlanta import (
    depth_normals,
    estimate_from_lines,
    estimate_from_normals,
)
from mmdslam_ros.mapping.gaussians import LINE, POINT, SURFACE
from mmdslam_ros.mapping.losses import (
    direction_loss,
    dssim,
    l1_color,
    l1_depth,
    photometric,
    reference_directions,
    shape_loss,
    shape_terms,
    total_loss,
)


def test_l1_colour_and_depth_on_valid_pixels_only():
    gt = torch.zeros(4, 5, 3)
    pred = torch.full((4, 5, 3), 0.25)
    assert float(l1_color(pred, gt)) == pytest.approx(0.25)
    d_gt = torch.ones(4, 5)
    d_gt[:, :2] = 0                      # invalid depth must not count
    d_pred = torch.full((4, 5), 1.5)
    d_pred[:, :2] = 100.0
    assert float(l1_depth(d_pred, d_gt)) == pytest.approx(0.5)
    assert float(l1_depth(d_pred, torch.zeros(4, 5))) == 0.0


def test_dssim_is_one_minus_the_evaluated_ssim():
    rng = np.random.default_rng(0)
    gt = rng.random((60, 80, 3)).astype(np.float32)
    pred = np.clip(gt + 0.1 * rng.standard_normal(gt.shape), 0, 1).astype(np.float32)
    d = float(dssim(torch.from_numpy(pred), torch.from_numpy(gt)))
    # Same window and constants; only the 5-pixel border differs (zero padding here,
    # windows inside the image there).
    assert d == pytest.approx(1.0 - ssim(pred, gt), abs=0.01)
    assert float(dssim(torch.from_numpy(gt), torch.from_numpy(gt))) == pytest.approx(0, abs=1e-6)


def test_cpp_ssim_kernel_matches_the_torch_path(monkeypatch):
    """The fused C++ kernel (the CPU float32 path) against torch autograd (the path on
    other devices and where the kernel cannot be built): loss and gradient."""
    from mmdslam_ros.mapping import losses

    assert losses._ssim_library() is not None, losses._SSIM_STATUS['why']
    torch.manual_seed(2)
    for h, w in ((37, 53), (120, 160)):
        gt = torch.rand(h, w, 3)
        pred = (gt + 0.15 * torch.randn_like(gt)).clamp(0, 1).requires_grad_()
        loss_cpp = dssim(pred, gt)
        loss_cpp.backward()
        grad_cpp = pred.grad.clone()
        pred.grad = None
        with monkeypatch.context() as m:
            m.setattr(losses, '_ssim_library', lambda: None)
            loss_torch = dssim(pred, gt)
            loss_torch.backward()
        assert float(loss_cpp) == pytest.approx(float(loss_torch), rel=1e-5)
        scale = float(pred.grad.abs().max())
        np.testing.assert_allclose(grad_cpp, pred.grad, atol=1e-5 * scale)


def test_photometric_blends_l1_and_dssim():
    torch.manual_seed(1)
    gt = torch.rand(30, 40, 3)
    pred = (gt + 0.2 * torch.randn_like(gt)).clamp(0, 1)
    l1, d = float(l1_color(pred, gt)), float(dssim(pred, gt))
    assert float(photometric(pred, gt, 0.0)) == pytest.approx(l1)
    assert float(photometric(pred, gt, 0.2)) == pytest.approx(0.8 * l1 + 0.2 * d, rel=1e-6)


def test_line_shape_term_prefers_long_round_needles():
    needle = torch.tensor([[1.0, 0.01, 0.01]])
    flat_needle = torch.tensor([[1.0, 0.1, 0.01]])
    short = torch.tensor([[0.05, 0.01, 0.01]])
    fl = [float(shape_terms(s)[0]) for s in (needle, flat_needle, short)]
    assert fl[0] == pytest.approx(0.01)          # 1/e with f = 1
    assert fl[0] < fl[2] < fl[1]
    # the gradient of F_L lengthens the long axis and rounds the cross-section
    s = torch.tensor([[1.0, 0.02, 0.01]], requires_grad=True)
    shape_terms(s)[0].sum().backward()
    assert s.grad[0, 0] < 0 and s.grad[0, 1] > 0


def test_surface_shape_term_prefers_flat_isotropic_discs():
    disc = torch.tensor([[0.3, 0.3, 0.003]])
    ball = torch.tensor([[0.3, 0.3, 0.3]])
    needle = torch.tensor([[0.3, 0.003, 0.003]])
    oval = torch.tensor([[0.6, 0.3, 0.003]])
    fs = [float(shape_terms(s)[1]) for s in (disc, ball, needle, oval)]
    assert fs[0] == pytest.approx(0.01)
    assert fs[0] < fs[1] and fs[0] < fs[2] and fs[0] < fs[3]


def test_shape_loss_averages_over_lines_and_surfaces_only():
    s = torch.tensor([[1.0, 0.01, 0.01], [0.3, 0.3, 0.003], [0.1, 0.1, 0.1]])
    t = torch.tensor([LINE, SURFACE, POINT])
    assert float(shape_loss(s, t)) == pytest.approx((0.01 + 0.01) / 2)
    assert float(shape_loss(s, torch.tensor([POINT] * 3))) == 0.0


def test_direction_loss_zero_when_aligned_one_when_orthogonal():
    u = torch.tensor([[1.0, 0, 0], [0, 1.0, 0]])
    assert float(direction_loss(u, torch.tensor([[-1.0, 0, 0], [0, 1.0, 0]]))) == 0.0
    assert float(direction_loss(u, torch.tensor([[0.0, 0, 1], [1.0, 0, 0]]))) == 1.0


def test_reference_directions_nearest_segment_else_atlanta_snap():
    segs = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0]], [[0.0, 1, 0], [0.0, 1, 1]]])
    atl = torch.tensor([[0.0, 0, 1], [1.0, 0, 0], [0, 1.0, 0]])
    pts = torch.tensor([[0.5, 0.01, 0], [0.0, 1.02, 0.5], [5.0, 5, 5], [5.0, 5, 5]])
    axes = torch.tensor([[0.9, 0.43, 0], [1.0, 0, 0], [0.05, 0.99, 0.0], [0.7, 0.7, 0]])
    axes = axes / axes.norm(dim=1, keepdim=True)
    t, ok = reference_directions(pts, axes, segs, atl, radius=0.05, snap_deg=20)
    assert ok.tolist() == [True, True, True, False]
    assert torch.allclose(t[0], torch.tensor([1.0, 0, 0]))
    assert torch.allclose(t[1], torch.tensor([0.0, 0, 1]))   # segment wins over Atlanta
    assert torch.allclose(t[2], torch.tensor([0.0, 1, 0]))   # snapped


def test_total_loss_is_eq19():
    one = torch.tensor(1.0)
    assert float(total_loss(one, one * 2, one * 3, one * 4, 0.1, 0.2, 0.2)) == \
        pytest.approx(1 + 0.2 + 0.6 + 0.8)


def _rot(axis_angle):
    from mmdslam_ros.geometry import so3_exp
    return so3_exp(np.asarray(axis_angle, float))


def _angle(a, b):
    return np.degrees(np.arccos(min(1.0, abs(float(a @ b)))))


def test_atlanta_from_noisy_lines_at_non_orthogonal_headings():
    rng = np.random.default_rng(1)
    R = _rot([0.2, -0.1, 0.3])           # world not aligned with the room
    up = R @ [0, 0, 1.0]
    headings = np.radians([10.0, 55.0, 130.0])
    truth = [R @ [np.cos(h), np.sin(h), 0] for h in headings]
    dirs = [up] * 60 + [truth[0]] * 50 + [truth[1]] * 40 + [truth[2]] * 30
    segs = []
    for d in dirs:
        noisy = d + rng.normal(0, 0.02, 3)    # about 1 degree
        p = rng.uniform(-2, 2, 3)
        segs.append([p, p + noisy * rng.uniform(0.2, 1.0)])
    for _ in range(20):                       # clutter
        p = rng.uniform(-2, 2, 3)
        segs.append([p, p + rng.normal(0, 1, 3) * 0.2])
    frame = estimate_from_lines(np.array(segs))
    assert _angle(frame.vertical, up) < 2.0
    assert len(frame.horizontals) == 3
    for t in truth:
        assert min(_angle(t, h) for h in frame.horizontals) < 2.0
    dirs_all = frame.directions()
    assert len(dirs_all) == 7                # vertical + 3 headings + 3 wall normals


def test_atlanta_from_depth_normals_of_a_corner():
    cam = Camera(60.0, 60.0, 31.5, 23.5, 64, 48)
    # camera looking at a wall corner (two walls at 70 degrees) above a floor, y-down camera
    T = np.eye(4)
    T[:3, :3] = _rot([-0.3, 0.0, 0.0])
    depth = np.zeros((48, 64), np.float32)
    pix = cam.backproject_depth(np.ones((48, 64), np.float32)).reshape(-1, 3)
    rays = pix @ T[:3, :3].T
    planes = [(np.array([0, -1.0, 0]), -0.6),                     # floor y = 0.6 (y down)
              (np.array([0, 0, 1.0]), 3.0),
              (np.array([np.sin(np.radians(70)), 0, np.cos(np.radians(70))]), 1.6)]
    best = np.full(len(rays), np.inf)
    for n, dist in planes:
        t = dist / (rays @ n)
        t[t <= 0] = np.inf
        best = np.minimum(best, t)
    depth[:] = np.where(np.isfinite(best), best, 0).reshape(48, 64)
    normals = depth_normals(depth, cam, T, stride=2)
    frame = estimate_from_normals(normals, up_hint=np.array([0, -1.0, 0]))
    assert _angle(frame.vertical, np.array([0, 1.0, 0])) < 3.0
    cands = frame.directions()
    for n, _ in planes[1:]:
        assert min(_angle(n, c) for c in cands) < 3.0


def test_a_segment_across_the_axis_is_not_its_reference():
    # A stripe Gaussian (along x) ends 2 cm from a vertical edge: near, but not parallel.
    segs = torch.tensor([[[0.0, 0, 0], [0.0, 0, 1]]])
    atl = torch.tensor([[0.0, 0, 1], [1.0, 0, 0]])
    pts = torch.tensor([[0.02, 0, 0.5], [0.0, 0.02, 0.3]])
    axes = torch.tensor([[1.0, 0, 0], [0.1, 0, 0.995]])
    axes = axes / axes.norm(dim=1, keepdim=True)
    t, ok = reference_directions(pts, axes, segs, atl, radius=0.05, snap_deg=10,
                                 segment_deg=30)
    assert ok.tolist() == [True, True]
    assert torch.allclose(t[0], torch.tensor([1.0, 0, 0]))   # its own Atlanta direction
    assert torch.allclose(t[1], torch.tensor([0.0, 0, 1]))   # parallel: the segment
    t, ok = reference_directions(pts, axes, segs, None, radius=0.05, snap_deg=10,
                                 segment_deg=30)
    assert ok.tolist() == [False, True]

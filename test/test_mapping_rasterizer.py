"""Tests of the Gaussian rasteriser backends against a brute-force per-pixel reference."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mmdslam_ros.camera import Camera
from mmdslam_ros.mapping import raster_cpp
from mmdslam_ros.mapping.raster_torch import project_gaussians
from mmdslam_ros.mapping.rasterizer import available_backends, render
from mmdslam_ros.mapping.sh import SH_C0, num_sh_bases, rgb_to_sh_dc


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Run these tiny renders on one torch thread (intra-op threads only slow them down)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


CAM = Camera(fx=20.0, fy=21.0, cx=11.5, cy=7.5, width=24, height=16)


def random_scene(n, seed, dtype=torch.float64, spread=1.0):
    """Gaussians in front of an identity camera, sizes a few pixels wide."""
    g = torch.Generator().manual_seed(seed)
    z = 1.5 + 2.0 * torch.rand(n, generator=g, dtype=dtype)
    xy = (torch.rand(n, 2, generator=g, dtype=dtype) - 0.5) * spread * z[:, None]
    xy[:, 1] *= 0.7
    means = torch.cat([xy, z[:, None]], dim=1)
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = 0.03 + 0.12 * torch.rand(n, 3, generator=g, dtype=dtype)
    opacities = 0.2 + 0.75 * torch.rand(n, generator=g, dtype=dtype)
    colors = torch.rand(n, 3, generator=g, dtype=dtype)
    return means, quats, scales, opacities, colors


def random_pose(seed):
    """A small rotation and translation, camera-to-world, float64 numpy."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=3) * 0.05
    th = np.linalg.norm(w)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx
    T[:3, 3] = rng.normal(size=3) * 0.05
    return T


def brute_force(means, quats, scales, opacities, colors, cam, T_wc, bg=(0.0, 0.0, 0.0),
                near=0.01, far=100.0, tile=16):
    """Loop over pixels: every Gaussian whose tile rectangle covers the pixel, depth-sorted."""
    means, quats, scales = (t.detach().numpy().astype(np.float64) for t in (means, quats, scales))
    opac, cols = opacities.detach().numpy(), colors.detach().numpy()
    T_cw = np.linalg.inv(T_wc)
    tiles_x = -(-cam.width // tile)
    tiles_y = -(-cam.height // tile)
    gs = []
    for i in range(len(means)):
        p = T_cw[:3, :3] @ means[i] + T_cw[:3, 3]
        if not near < p[2] < far:
            continue
        q = quats[i] / np.linalg.norm(quats[i])
        w, x, y, z = q
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        S = np.diag(scales[i])
        cov = R @ S @ S.T @ R.T
        limx, limy = 1.3 * cam.width / (2 * cam.fx), 1.3 * cam.height / (2 * cam.fy)
        tx = np.clip(p[0] / p[2], -limx, limx) * p[2]
        ty = np.clip(p[1] / p[2], -limy, limy) * p[2]
        J = np.array([[cam.fx / p[2], 0, -cam.fx * tx / p[2] ** 2],
                      [0, cam.fy / p[2], -cam.fy * ty / p[2] ** 2]])
        c2 = J @ T_cw[:3, :3] @ cov @ T_cw[:3, :3].T @ J.T + 0.3 * np.eye(2)
        det = np.linalg.det(c2)
        if det <= 0:
            continue
        conic = np.linalg.inv(c2)
        mid = 0.5 * (c2[0, 0] + c2[1, 1])
        r = math.ceil(3 * math.sqrt(mid + math.sqrt(max(0.1, mid * mid - det))))
        uv = np.array([cam.fx * p[0] / p[2] + cam.cx, cam.fy * p[1] / p[2] + cam.cy])
        x0 = min(tiles_x, max(0, math.floor((uv[0] - r) / tile)))
        y0 = min(tiles_y, max(0, math.floor((uv[1] - r) / tile)))
        x1 = min(tiles_x, max(0, math.floor((uv[0] + r + tile - 1) / tile)))
        y1 = min(tiles_y, max(0, math.floor((uv[1] + r + tile - 1) / tile)))
        if x1 <= x0 or y1 <= y0:
            continue
        gs.append((p[2], i, uv, conic, (x0, y0, x1, y1)))
    gs.sort(key=lambda g: (g[0], g[1]))
    color = np.zeros((cam.height, cam.width, 3))
    depth = np.zeros((cam.height, cam.width))
    alpha = np.zeros((cam.height, cam.width))
    for v in range(cam.height):
        for u in range(cam.width):
            T = 1.0
            c = np.zeros(3)
            dsum = 0.0
            for z, i, uv, con, (x0, y0, x1, y1) in gs:
                if not (x0 <= u // tile < x1 and y0 <= v // tile < y1):
                    continue
                d = uv - np.array([u, v], dtype=np.float64)
                power = -0.5 * d @ con @ d
                if power > 0:
                    continue
                a = min(0.99, opac[i] * math.exp(power))
                if a < 1 / 255:
                    continue
                if T * (1 - a) < 1e-4:
                    break
                c += cols[i] * a * T
                dsum += z * a * T
                T *= 1 - a
            color[v, u] = c + T * np.asarray(bg)
            depth[v, u] = dsum
            alpha[v, u] = 1 - T
    return color, depth, alpha


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_torch_matches_brute_force(seed):
    scene = random_scene(30, seed)
    T_wc = random_pose(seed)
    bg = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    out = render(*scene, CAM, T_wc, background=bg, backend='torch')
    color, depth, alpha = brute_force(*scene, CAM, T_wc, bg=bg.numpy())
    assert alpha.max() > 0.5  # the scene really covers the image
    np.testing.assert_allclose(out.color.detach().numpy(), color, atol=1e-10)
    np.testing.assert_allclose(out.depth.detach().numpy(), depth, atol=1e-10)
    np.testing.assert_allclose(out.alpha.detach().numpy(), alpha, atol=1e-10)


def test_opaque_stack_stops_early_like_3dgs():
    """Many near-opaque Gaussians: transmittance cut-off at 1e-4 must match the loop."""
    means, quats, scales, _, colors = random_scene(40, 7, spread=0.2)
    opacities = torch.full((40,), 0.98, dtype=torch.float64)
    scales = scales * 3
    out = render(means, quats, scales, opacities, colors, CAM, np.eye(4), backend='torch')
    color, depth, alpha = brute_force(means, quats, scales, opacities, colors, CAM, np.eye(4))
    np.testing.assert_allclose(out.color.detach().numpy(), color, atol=1e-10)
    np.testing.assert_allclose(out.depth.detach().numpy(), depth, atol=1e-10)
    np.testing.assert_allclose(out.alpha.detach().numpy(), alpha, atol=1e-10)


def test_single_gaussian_projects_by_pinhole():
    cam = Camera(fx=50.0, fy=55.0, cx=15.5, cy=11.5, width=32, height=24)
    p = torch.tensor([[0.1, -0.05, 2.0]], dtype=torch.float64)
    s = 0.02
    out = render(p, torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64),
                 torch.full((1, 3), s, dtype=torch.float64),
                 torch.tensor([0.9], dtype=torch.float64),
                 torch.tensor([[1.0, 0.5, 0.25]], dtype=torch.float64), cam, np.eye(4),
                 backend='torch')
    u = cam.fx * 0.1 / 2.0 + cam.cx
    v = cam.fy * -0.05 / 2.0 + cam.cy
    np.testing.assert_allclose(out.means2d.detach().numpy()[0], [u, v], atol=1e-12)
    # 3-sigma of the larger projected axis (+0.3 px^2 low pass), rounded up.
    sigma = math.sqrt((cam.fy * s / 2.0) ** 2 + 0.3)
    assert abs(int(out.radii[0]) - math.ceil(3 * sigma)) <= 1
    peak = np.unravel_index(out.alpha.detach().numpy().argmax(), out.alpha.shape)
    assert abs(peak[0] - v) <= 0.5 and abs(peak[1] - u) <= 0.5
    assert out.alpha.max().item() == pytest.approx(0.9, abs=0.05)
    assert out.depth.max().item() / out.alpha.max().item() == pytest.approx(2.0, rel=1e-9)


def _footprint_variance(alpha: np.ndarray, centre) -> float:
    """Mean squared distance from `centre` (u, v) of the alpha image's mass, per axis."""
    v, u = np.mgrid[0:alpha.shape[0], 0:alpha.shape[1]]
    r2 = (u - centre[0]) ** 2 + (v - centre[1]) ** 2
    return float((alpha * r2).sum() / alpha.sum() / 2.0)


@pytest.mark.parametrize('backend', ['torch', pytest.param('cpp', marks=pytest.mark.skipif(
    not raster_cpp.is_available(), reason='cpp backend unavailable'))])
def test_the_2d_dilation_adds_its_variance_to_every_footprint(backend):
    # Exactly: the projected covariance, conic^-1, is J W Sigma W^T J^T + d I.
    scene = random_scene(30, 4)
    T = torch.from_numpy(random_pose(4))
    project = raster_cpp.project_gaussians_cpp if backend == 'cpp' else project_gaussians

    def cov2d(d):
        c = project(*scene, CAM, T, low_pass=d).conics
        a, b, cc = c.unbind(-1)
        det = a * cc - b * b
        return torch.stack([cc / det, -b / det, a / det], -1)  # (Sxx, Sxy, Syy)

    base = cov2d(0.0)
    for d in (0.1, 0.3):
        torch.testing.assert_close(cov2d(d), base + torch.tensor([d, 0.0, d],
                                                                 dtype=torch.float64))
    # In the image: an isotropic Gaussian of 1.5 px standard deviation, faint enough that no
    # alpha clamps, spreads its alpha as 1.5^2 + d (less the 3-sigma cut and 1/255 floor).
    cam = Camera(fx=100.0, fy=100.0, cx=31.5, cy=31.5, width=64, height=64)
    one = [torch.tensor([[0.0, 0.0, 2.0]], dtype=torch.float64),
           torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64),
           torch.full((1, 3), 1.5 * 2.0 / 100.0, dtype=torch.float64),
           torch.tensor([0.5], dtype=torch.float64),
           torch.ones(1, 3, dtype=torch.float64)]
    var = [_footprint_variance(render(*one, cam, np.eye(4), backend=backend,
                                      low_pass=d).alpha.numpy(), (31.5, 31.5))
           for d in (0.0, 0.1, 0.3, 1.0)]
    assert var == sorted(var) and len(set(var)) == 4
    assert var[0] == pytest.approx(1.5 ** 2, rel=0.06)
    assert var[3] - var[0] == pytest.approx(1.0, abs=0.1)


def test_a_bad_dilation_is_refused_by_name():
    scene = random_scene(3, 0)
    for bad in (-0.1, float('nan')):
        with pytest.raises(ValueError, match='low_pass'):
            render(*scene, CAM, np.eye(4), backend='torch', low_pass=bad)


def test_front_gaussian_hides_back_one():
    def two(order):
        means = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 3.0]], dtype=torch.float64)[order]
        colors = torch.tensor([[1.0, 0, 0], [0, 0, 1.0]], dtype=torch.float64)[order]
        scales = torch.tensor([[0.2] * 3, [0.6] * 3], dtype=torch.float64)[order]
        quats = torch.tensor([[1.0, 0, 0, 0]] * 2, dtype=torch.float64)
        return render(means, quats, scales, torch.tensor([0.99, 0.99], dtype=torch.float64),
                      colors, CAM, np.eye(4), backend='torch')
    for order in ([0, 1], [1, 0]):  # the input order must not matter, depth does
        c = two(order).color.detach().numpy()[8, 12]
        assert c[0] > 0.95 and c[2] < 0.05


def test_sh_degree0_equals_plain_colour():
    means, quats, scales, opacities, colors = random_scene(20, 3)
    sh = rgb_to_sh_dc(colors)[:, None, :]
    a = render(means, quats, scales, opacities, colors, CAM, np.eye(4), backend='torch')
    b = render(means, quats, scales, opacities, sh, CAM, np.eye(4), sh_degree=0,
               backend='torch')
    np.testing.assert_allclose(b.color.detach().numpy(), a.color.detach().numpy(), atol=1e-12)
    assert SH_C0 * sh[0, 0, 0].item() + 0.5 == pytest.approx(colors[0, 0].item())


def test_sh_degree3_view_dependent_and_gradcheck():
    means, quats, scales, opacities, _ = random_scene(6, 4)
    g = torch.Generator().manual_seed(4)
    sh = (0.3 * torch.randn(6, num_sh_bases(3), 3, generator=g, dtype=torch.float64))
    sh[:, 0] += 1.0  # keep the colour positive, away from the clamp at 0
    sh.requires_grad_(True)
    out = render(means, quats, scales, opacities, sh, CAM, np.eye(4), sh_degree=3,
                 backend='torch')
    other = render(means, quats, scales, opacities, sh, CAM, random_pose(9), sh_degree=3,
                   backend='torch')
    assert not torch.allclose(out.color, other.color)

    w = torch.rand(CAM.height, CAM.width, 3, generator=g, dtype=torch.float64)

    def f(sh_):  # one weighted scalar keeps gradcheck to one backward pass
        return (render(means, quats, scales, opacities, sh_, CAM, np.eye(4), sh_degree=3,
                       backend='torch').color * w).sum()
    assert torch.autograd.gradcheck(f, (sh,), eps=1e-6, atol=1e-6, fast_mode=True)


def _finite_difference_check(backend, seed):
    means, quats, scales, opacities, colors = random_scene(8, seed)
    params = [t.clone().requires_grad_(True) for t in (means, quats, scales, opacities, colors)]
    T_wc = random_pose(seed)
    g = torch.Generator().manual_seed(seed + 100)
    wc = torch.rand(CAM.height, CAM.width, 3, generator=g, dtype=torch.float64)
    wd = torch.rand(CAM.height, CAM.width, generator=g, dtype=torch.float64)
    wa = torch.rand(CAM.height, CAM.width, generator=g, dtype=torch.float64)

    def loss(*p):
        out = render(*p, CAM, T_wc, background=torch.tensor([0.3, 0.1, 0.5]), backend=backend)
        return (out.color * wc).sum() + (out.depth * wd).sum() + (out.alpha * wa).sum()

    loss(*params).backward()
    eps = 1e-6
    for name, p in zip(('means', 'quats', 'scales', 'opacities', 'colors'), params):
        flat = p.detach().reshape(-1)
        num = torch.zeros_like(flat)
        for k in range(flat.numel()):
            hi = [q.detach() for q in params]
            lo = [q.detach() for q in params]
            idx = [t is p for t in params].index(True)
            hi[idx] = flat.clone()
            hi[idx][k] += eps
            hi[idx] = hi[idx].reshape(p.shape)
            lo[idx] = flat.clone()
            lo[idx][k] -= eps
            lo[idx] = lo[idx].reshape(p.shape)
            num[k] = (loss(*hi) - loss(*lo)) / (2 * eps)
        np.testing.assert_allclose(p.grad.reshape(-1).numpy(), num.numpy(), rtol=1e-4,
                                   atol=1e-6, err_msg=name)


def test_torch_gradients_match_finite_differences():
    _finite_difference_check('torch', 11)


def test_culled_gaussians_have_zero_radius_and_gradient():
    means, quats, scales, opacities, colors = random_scene(10, 5)
    means = means.clone()
    means[:3, 2] = -means[:3, 2]  # behind the camera
    means[3, 0] = 50.0            # far outside the image
    params = [t.clone().requires_grad_(True) for t in (means, quats, scales, opacities, colors)]
    out = render(*params, CAM, np.eye(4), backend='torch')
    assert (out.radii[:4] == 0).all() and not out.visible[:4].any()
    assert out.visible[4:].any()
    (out.color.sum() + out.depth.sum()).backward()
    for p in params:
        assert torch.isfinite(p.grad).all()
        assert (p.grad[:4] == 0).all()
    assert (params[0].grad[4:] != 0).any()


def test_means2d_grad_is_populated():
    params = [t.clone().requires_grad_(True) for t in random_scene(15, 6, dtype=torch.float32)]
    out = render(*params, CAM, np.eye(4))
    out.color.mean().backward()
    assert out.means2d.grad is not None and out.means2d.grad.shape == (15, 2)
    assert (out.means2d.grad[out.visible].abs().sum(-1) > 0).any()
    assert (out.means2d.grad[~out.visible] == 0).all()


def test_empty_view_renders_background_and_backpropagates():
    params = [t.clone().requires_grad_(True) for t in random_scene(5, 8)]
    T = np.eye(4)
    T[2, 3] = 10.0  # camera behind all Gaussians, looking away
    bg = torch.tensor([0.2, 0.4, 0.6], dtype=torch.float64)
    out = render(*params, CAM, T, background=bg, backend='torch')
    assert torch.allclose(out.color, bg.expand_as(out.color)) and (out.alpha == 0).all()
    out.color.sum().backward()
    assert all((p.grad == 0).all() for p in params)


def test_bad_inputs_raise_clear_errors():
    means, quats, scales, opacities, colors = random_scene(5, 9)
    with pytest.raises(ValueError, match='opacities'):
        render(means, quats, scales, opacities[:3], colors, CAM, np.eye(4))
    with pytest.raises(ValueError, match='T_wc'):
        render(means, quats, scales, opacities, colors, CAM, np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match='backend'):
        render(means, quats, scales, opacities, colors, CAM, np.eye(4), backend='vulkan')
    with pytest.raises(ValueError, match='SH'):
        render(means, quats, scales, opacities, colors, CAM, np.eye(4), sh_degree=2)


def test_available_backends_lists_torch():
    names = available_backends()
    assert 'torch' in names
    assert ('cpp' in names) == raster_cpp.is_available()


needs_cpp = pytest.mark.skipif(not raster_cpp.is_available(),
                               reason=f'cpp backend unavailable: {raster_cpp.why()}')


def _values_and_grads(backend, scene, T_wc, cam, sh_degree=None, seed=0, low_pass=0.3):
    params = [t.clone().requires_grad_(True) for t in scene]
    bg = torch.tensor([0.3, 0.1, 0.5], dtype=scene[0].dtype)
    out = render(*params, cam, T_wc, sh_degree=sh_degree, background=bg, backend=backend,
                 low_pass=low_pass)
    g = torch.Generator().manual_seed(seed)
    wc = torch.rand(out.color.shape, generator=g, dtype=scene[0].dtype)
    wd = torch.rand(out.depth.shape, generator=g, dtype=scene[0].dtype)
    wa = torch.rand(out.alpha.shape, generator=g, dtype=scene[0].dtype)
    ((out.color * wc).sum() + (out.depth * wd).sum() + (out.alpha * wa).sum()).backward()
    return out, [p.grad for p in params]


@needs_cpp
@pytest.mark.parametrize('dtype,tol', [(torch.float64, 1e-9), (torch.float32, 2e-4)])
@pytest.mark.parametrize('seed,low_pass', [(0, 0.3), (1, 0.3), (2, 0.1)])
def test_cpp_matches_torch_values_and_gradients(dtype, tol, seed, low_pass):
    cam = Camera(fx=40.0, fy=40.0, cx=23.5, cy=17.5, width=48, height=36)  # 3x3 tiles, ragged
    scene = random_scene(40, seed, dtype=dtype)
    T_wc = random_pose(seed)
    ref, ref_g = _values_and_grads('torch', scene, T_wc, cam, seed=seed, low_pass=low_pass)
    out, out_g = _values_and_grads('cpp', scene, T_wc, cam, seed=seed, low_pass=low_pass)
    for name in ('color', 'depth', 'alpha'):
        a, b = getattr(out, name).detach(), getattr(ref, name).detach()
        torch.testing.assert_close(a, b, rtol=tol, atol=tol, msg=name)
    assert torch.equal(out.radii, ref.radii)
    torch.testing.assert_close(out.means2d.grad, ref.means2d.grad, rtol=tol, atol=tol)
    for name, a, b in zip(('means', 'quats', 'scales', 'opacities', 'colors'), out_g, ref_g):
        scale = b.abs().max().item()
        torch.testing.assert_close(a, b, rtol=tol, atol=tol * max(1.0, scale), msg=name)


@needs_cpp
def test_cpp_matches_torch_with_sh_and_opaque_stack():
    means, quats, scales, _, _ = random_scene(40, 12, spread=0.3)
    g = torch.Generator().manual_seed(12)
    sh = 0.3 * torch.randn(40, num_sh_bases(2), 3, generator=g, dtype=torch.float64)
    opac = 0.9 + 0.09 * torch.rand(40, generator=g, dtype=torch.float64)
    scene = (means, quats, scales * 2, opac, sh)
    ref, ref_g = _values_and_grads('torch', scene, np.eye(4), CAM, sh_degree=2)
    out, out_g = _values_and_grads('cpp', scene, np.eye(4), CAM, sh_degree=2)
    assert (1 - ref.alpha).min() < 1e-3  # the 1e-4 transmittance stop really triggers
    torch.testing.assert_close(out.color, ref.color, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(out.depth, ref.depth, rtol=1e-9, atol=1e-9)
    for a, b in zip(out_g, ref_g):
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9)


@needs_cpp
def test_cpp_gradients_match_finite_differences():
    _finite_difference_check('cpp', 11)


gsplat_ready = pytest.mark.skipif(
    'gsplat' not in available_backends(), reason='gsplat backend needs CUDA and gsplat')


@gsplat_ready
def test_gsplat_matches_torch():
    cam = Camera(fx=40.0, fy=40.0, cx=23.5, cy=17.5, width=48, height=36)
    scene = [t.float().cuda() for t in random_scene(40, 3)]
    T_wc = random_pose(3)
    ref = render(*scene, cam, T_wc, backend='torch')
    out = render(*scene, cam, T_wc, backend='gsplat')
    for name in ('color', 'depth', 'alpha'):
        torch.testing.assert_close(getattr(out, name), getattr(ref, name), rtol=1e-3,
                                   atol=1e-3, msg=name)


def test_non_finite_parameters_are_named():
    means, quats, scales, opacities, colors = random_scene(5, 10)
    scales = scales.clone()
    scales[2, 1] = float('nan')
    with pytest.raises(ValueError, match=r'scales has NaN or inf in 1 of 5 Gaussians'):
        render(means, quats, scales, opacities, colors, CAM, np.eye(4))


def test_cpp_build_failure_falls_back_to_torch(monkeypatch, tmp_path):
    monkeypatch.setenv('MMDSLAM_CACHE_DIR', str(tmp_path))
    monkeypatch.setenv('CXX', str(tmp_path / 'no-such-compiler'))
    raster_cpp._library.cache_clear()
    try:
        with pytest.warns(RuntimeWarning, match='cpp rasteriser unavailable'):
            assert not raster_cpp.is_available()
        assert 'failed' in raster_cpp.why()
        scene = random_scene(10, 11)
        out = render(*scene, CAM, np.eye(4), backend='auto')
        ref = render(*scene, CAM, np.eye(4), backend='torch')
        assert torch.equal(out.color, ref.color)
        with pytest.raises(RuntimeError, match='cpp rasteriser backend is not available'):
            render(*scene, CAM, np.eye(4), backend='cpp')
    finally:
        raster_cpp._library.cache_clear()


@needs_cpp
def test_cpp_tile_lists_equal_torch_tile_lists():
    from mmdslam_ros.mapping.raster_torch import intersect_tiles
    cam = Camera(fx=40.0, fy=40.0, cx=23.5, cy=17.5, width=48, height=36)
    scene = random_scene(60, 14, spread=1.4)  # some Gaussians fall outside the image
    proj = project_gaussians(*scene, cam, torch.from_numpy(random_pose(14)))
    a = intersect_tiles(proj, cam)
    b = raster_cpp.intersect_tiles_cpp(proj, cam, 16)
    assert a.gauss_ids.numel() > 60 and a.grid == b.grid
    assert torch.equal(a.ranges, b.ranges) and torch.equal(a.gauss_ids, b.gauss_ids)


@needs_cpp
def test_cpp_projection_matches_torch_including_guard_band_and_culling():
    cam = Camera(fx=40.0, fy=42.0, cx=23.5, cy=17.5, width=48, height=36)
    means, quats, scales, opacities, colors = random_scene(60, 15, spread=2.4)
    means = means.clone()
    means[:5, 2] *= -1  # behind the camera
    T_wc = torch.from_numpy(random_pose(15))
    lim = 1.3 * 0.5 * cam.width / cam.fx
    pc = (means - T_wc[:3, 3]) @ T_wc[:3, :3]  # camera frame
    m = (pc[:, 2] > 0.01) & (pc[:, 2] < 100)  # in range, including off-image Gaussians
    assert ((pc[:, 0] / pc[:, 2]).abs()[m] > lim).any()  # the guard band clamps x
    outs, grads = [], []
    g = torch.Generator().manual_seed(15)
    w = [torch.randn(60, 2, generator=g, dtype=torch.float64),
         torch.randn(60, 3, generator=g, dtype=torch.float64),
         torch.randn(60, generator=g, dtype=torch.float64)]
    for project in (project_gaussians, raster_cpp.project_gaussians_cpp):
        params = [t.clone().requires_grad_(True) for t in (means, quats, scales)]
        p = project(*params, opacities, colors, cam, T_wc)
        loss = ((p.means2d * w[0])[m].sum() + (p.conics * w[1])[m].sum()
                + (p.depths * w[2])[m].sum())
        loss.backward()
        outs.append(p)
        grads.append([q.grad for q in params])
    a, b = outs
    assert torch.equal(a.radii, b.radii) and torch.equal(a.tile_rect, b.tile_rect)
    vis = a.radii > 0
    assert 10 < vis.sum() < 55
    for name in ('means2d', 'conics', 'depths'):
        torch.testing.assert_close(getattr(b, name)[m], getattr(a, name)[m], rtol=1e-10,
                                   atol=1e-10, msg=name)
    for name, ga, gb in zip(('means', 'quats', 'scales'), *grads):
        torch.testing.assert_close(gb, ga, rtol=1e-9, atol=1e-9, msg=name)


@needs_cpp
def test_cpp_threads_agree(monkeypatch):
    from mmdslam_ros.evaluation.bench_raster import BASE_CAMERA, room_scene
    cam = BASE_CAMERA.resized(96, 72)
    scene = room_scene(3000, seed=1)
    results = []
    for threads in (1, 3):
        # The kernels read MMDSLAM_RASTER_THREADS on every call, ahead of torch's count.
        monkeypatch.setenv('MMDSLAM_RASTER_THREADS', str(threads))
        assert raster_cpp._threads() == threads
        params = {k: t.clone().requires_grad_(True) for k, t in scene.items()}
        out = render(**params, camera=cam, T_wc=np.eye(4), backend='cpp')
        (out.color.mean() + out.depth.mean()).backward()
        results.append((out, {k: p.grad for k, p in params.items()}))
    (a, ga), (b, gb) = results
    assert a.alpha.mean() > 0.3
    assert torch.equal(a.color, b.color) and torch.equal(a.depth, b.depth)
    for k in ga:  # only the order of the per-tile gradient sums differs
        torch.testing.assert_close(gb[k], ga[k], rtol=1e-4, atol=1e-7, msg=k)


@pytest.mark.parametrize('backend', ['torch', 'cpp'])
def test_pose_tensor_gradient_matches_finite_differences(backend):
    if backend not in available_backends():
        pytest.skip('cpp backend unavailable')
    scene = random_scene(8, 16)
    T0 = torch.from_numpy(random_pose(16))

    def loss(T):
        out = render(*scene, CAM, T, backend=backend)
        return out.color.sum() + 0.1 * out.depth.sum()

    T = T0.clone().requires_grad_(True)
    loss(T).backward()
    eps = 1e-6
    for k in range(3):  # translation; rotation entries are not free parameters of a pose
        hi, lo = T0.clone(), T0.clone()
        hi[k, 3] += eps
        lo[k, 3] -= eps
        num = (loss(hi) - loss(lo)) / (2 * eps)
        assert T.grad[k, 3].item() == pytest.approx(num.item(), rel=1e-4, abs=1e-6)

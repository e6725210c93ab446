"""PSNR, SSIM, LPIPS availability and the report writers (mmdslam_ros.evaluation)."""
import json

import cv2
import numpy as np
import pytest

from mmdslam_ros.evaluation.image_metrics import (
    gaussian_window_1d,
    lpips_alex,
    lpips_available,
    psnr,
    ssim,
)
from mmdslam_ros.evaluation.report import (
    format_table,
    image_strip,
    plot_trajectory,
    top_view_axes,
    write_results_json,
)


def textured(h=48, w=64, seed=0):
    """Return a smooth random float RGB image [h, w, 3] in 0..1."""
    rng = np.random.default_rng(seed)
    small = rng.random((h // 8, w // 8, 3)).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 1).astype(np.float64)


def test_psnr_of_a_known_mse():
    ref = np.full((10, 20, 3), 100, np.uint8)
    img = ref.copy()
    img[..., 0] += 10  # squared error 100 on a third of the values -> MSE 100 / 3
    assert psnr(img, ref) == pytest.approx(10 * np.log10(255 ** 2 / (100 / 3)), abs=1e-9)
    f_ref = ref / 255.0
    f_img = img / 255.0
    assert psnr(f_img, f_ref) == pytest.approx(psnr(img, ref), abs=1e-9)
    assert psnr(ref, ref) == float('inf')
    assert psnr(f_img, f_ref, max_val=2.0) == pytest.approx(psnr(f_img, f_ref)
                                                          + 20 * np.log10(2.0), abs=1e-9)


def test_masked_psnr_ignores_masked_pixels():
    rng = np.random.default_rng(1)
    ref = rng.random((30, 40, 3))
    img = ref + rng.normal(0, 0.05, ref.shape)
    mask = np.ones((30, 40), bool)
    mask[:, :10] = False  # e.g. no valid depth in the left columns
    garbage = img.copy()
    garbage[:, :10] = 1.0 - ref[:, :10]
    mse_valid = np.mean((img[:, 10:] - ref[:, 10:]) ** 2)
    assert psnr(garbage, ref, mask=mask) == pytest.approx(-10 * np.log10(mse_valid), abs=1e-9)
    assert psnr(garbage, ref) < psnr(garbage, ref, mask=mask) - 3
    with pytest.raises(ValueError, match='no pixels'):
        psnr(img, ref, mask=np.zeros((30, 40), bool))
    with pytest.raises(ValueError, match='mask shape'):
        psnr(img, ref, mask=np.ones((40, 30), bool))


def test_metrics_reject_bad_input():
    a = np.zeros((20, 20, 3))
    with pytest.raises(ValueError, match='does not match'):
        psnr(a, np.zeros((20, 21, 3)))
    with pytest.raises(ValueError, match='value ranges'):
        ssim(a.astype(np.uint8), a)
    nan = a.copy()
    nan[3, 3, 1] = np.nan
    with pytest.raises(ValueError, match='NaN'):
        psnr(nan, a)
    with pytest.raises(ValueError, match='smaller than'):
        ssim(np.zeros((8, 30)), np.zeros((8, 30)))
    u16 = np.full((4, 4), 1000, np.uint16)
    with pytest.raises(ValueError, match='pass max_val'):
        psnr(u16, u16 + 10)
    assert psnr(u16, u16 + 10, max_val=65535) == pytest.approx(20 * np.log10(6553.5))


def test_ssim_identity_noise_and_symmetry():
    ref = textured(seed=2)
    assert ssim(ref, ref) == pytest.approx(1.0, abs=1e-12)
    rng = np.random.default_rng(3)
    values = [ssim(np.clip(ref + rng.normal(0, s, ref.shape), 0, 1), ref)
              for s in (0.01, 0.05, 0.2)]
    assert 1.0 > values[0] > values[1] > values[2] > 0.0
    noisy = np.clip(ref + rng.normal(0, 0.05, ref.shape), 0, 1)
    assert ssim(noisy, ref) == pytest.approx(ssim(ref, noisy), abs=1e-12)
    # uint8 inputs use L = 255 and give the same index as their float twins.
    u8, n8 = (ref * 255).round().astype(np.uint8), (noisy * 255).round().astype(np.uint8)
    assert ssim(n8, u8) == pytest.approx(ssim(n8 / 255.0, u8 / 255.0), abs=1e-9)


def test_ssim_of_constant_images_by_hand():
    # Constant images: every window has mu = the constant and zero (co)variance, so
    # SSIM = (2 a b + C1) / (a^2 + b^2 + C1) exactly.
    a, b = 0.4, 0.6
    c1 = (0.01 * 1.0) ** 2
    expected = (2 * a * b + c1) / (a * a + b * b + c1)
    assert ssim(np.full((16, 16), a), np.full((16, 16), b)) == pytest.approx(expected,
                                                                            abs=1e-12)


def test_ssim_of_one_window_by_hand():
    # An 11x11 image holds exactly one window: compute its Gaussian-weighted statistics
    # directly with the 2-D window from the written-out Gaussian formula.
    rng = np.random.default_rng(4)
    x = rng.random((11, 11))
    y = np.clip(x + rng.normal(0, 0.1, x.shape), 0, 1)
    u = np.arange(11) - 5.0
    g = np.exp(-(u[:, None] ** 2 + u[None, :] ** 2) / (2 * 1.5 ** 2))
    g /= g.sum()
    np.testing.assert_allclose(np.outer(gaussian_window_1d(), gaussian_window_1d()), g,
                               atol=1e-15)
    mx, my = (g * x).sum(), (g * y).sum()
    vx, vy = (g * (x - mx) ** 2).sum(), (g * (y - my) ** 2).sum()
    cxy = (g * (x - mx) * (y - my)).sum()
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    expected = ((2 * mx * my + c1) * (2 * cxy + c2)
                / ((mx ** 2 + my ** 2 + c1) * (vx + vy + c2)))
    assert ssim(x, y) == pytest.approx(expected, abs=1e-12)
    # Per-channel average: a 2-channel image of (x, x) and (y, x) scores (s + 1) / 2.
    both_img = np.stack([y, x], axis=-1)
    both_ref = np.stack([x, x], axis=-1)
    assert ssim(both_img, both_ref) == pytest.approx((expected + 1) / 2, abs=1e-12)


def test_lpips_is_reported_not_faked():
    ok, reason = lpips_available()
    assert isinstance(ok, bool) and reason
    if not ok:
        assert 'LPIPS' in reason
        with pytest.raises(RuntimeError, match='LPIPS'):
            lpips_alex(np.zeros((16, 16, 3), np.uint8), np.zeros((16, 16, 3), np.uint8))
    else:
        img = (textured(64, 64) * 255).astype(np.uint8)
        assert lpips_alex(img, img) == pytest.approx(0.0, abs=1e-6)


def test_plot_trajectory_writes_a_png(tmp_path):
    t = np.linspace(0, 2 * np.pi, 100)
    gt = np.stack([np.cos(t) * 2, 0.1 * np.sin(5 * t), np.sin(t)], axis=1)  # x-z loop
    est = gt + 0.01
    path = tmp_path / 'plots' / 'traj.png'
    axes = plot_trajectory(gt, est, path, title='loop')
    assert axes == (0, 2) == top_view_axes(gt)
    im = cv2.imread(str(path))
    assert im is not None and im.shape == (600, 640, 3)


def test_image_strip_writes_a_grid(tmp_path):
    pairs = [((textured(48, 64, s) * 255).astype(np.uint8),
              (textured(48, 64, s + 10) * 255).astype(np.uint8)) for s in range(3)]
    half = cv2.resize(pairs[2][0], (32, 24))  # a render at reduced resolution
    pairs[2] = (half, pairs[2][1])
    original = pairs[0][0].copy()
    path = tmp_path / 'strip.png'
    shape = image_strip(pairs, path, labels=['a', 'b', 'PSNR 20.1'])
    im = cv2.imread(str(path))
    assert im is not None and im.shape[:2] == shape == (3 * 48, 2 * 64)
    np.testing.assert_array_equal(pairs[0][0], original)  # captions drew on copies
    # Away from the captions, the pixels are the inputs (RGB written as BGR correctly).
    np.testing.assert_array_equal(im[40:48, 40:64, ::-1], pairs[0][0][40:48, 40:64])
    with pytest.raises(ValueError, match='labels'):
        image_strip(pairs, path, labels=['only one'])


def test_results_json_handles_numpy_and_non_finite_values(tmp_path):
    path = tmp_path / 'r' / 'results.json'
    write_results_json(path, {'rmse': np.float32(0.5), 'n': np.int64(3), 'ok': np.bool_(True),
                              'R': np.eye(2), 'psnr': float('inf'), 'path': tmp_path,
                              'nested': [{'x': np.float64(1.25)}]})
    data = json.loads(path.read_text())
    assert data == {'rmse': 0.5, 'n': 3, 'ok': True, 'R': [[1.0, 0.0], [0.0, 1.0]],
                    'psnr': 'inf', 'path': str(tmp_path), 'nested': [{'x': 1.25}]}
    with pytest.raises(TypeError, match='set'):
        write_results_json(path, {'bad': {1, 2}})


def test_format_table_aligns_columns():
    rows = [{'seq': 'fr1/desk', 'ate_cm': 1.53421, 'fps': 30},
            {'seq': 'room0', 'ate_cm': 12.0}]
    text = format_table(rows, ['seq', ('ate_cm', 'ATE [cm]'), 'fps'])
    lines = text.splitlines()
    assert lines[0].split() == ['seq', 'ATE', '[cm]', 'fps']
    assert set(lines[1]) <= {'-', ' '}
    assert lines[2].split() == ['fr1/desk', '1.534', '30']
    assert lines[3].split() == ['room0', '12', '-']
    # Numbers are right-aligned: the ATE values end in the same column.
    assert lines[2].index('1.534') + 5 == lines[3].index('12') + 2

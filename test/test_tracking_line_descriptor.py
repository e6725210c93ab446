"""The package's line band descriptor (tracking/line_descriptor.py) and its C++ kernel."""
import cv2
import numpy as np
import pytest

from mmdslam_ros.camera import Camera
from mmdslam_ros.tracking import line_descriptor as ld
from mmdslam_ros.tracking import native
from mmdslam_ros.tracking.config import FeatureConfig
from mmdslam_ros.tracking.features import FeatureExtractor


def _scene(seed=0, H=240, W=320):
    """A grey image of random filled rectangles on smooth noise, and its EDLines segments."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(60, 190, (H, W)), (0, 0), 6)
    for _ in range(25):
        x, y = rng.integers(0, W - 40), rng.integers(0, H - 40)
        w, h = rng.integers(15, 80), rng.integers(15, 80)
        img[y:y + h, x:x + w] = rng.uniform(0, 255)
    img = cv2.GaussianBlur(img, (0, 0), 0.8).clip(0, 255).astype(np.uint8)
    ed = cv2.ximgproc.createEdgeDrawing()
    params = cv2.ximgproc.EdgeDrawing.Params()
    params.MinLineLength = 20
    ed.setParams(params)
    ed.detectEdges(img)
    seg = ed.detectLines().reshape(-1, 4).astype(np.float64)
    return img, seg


def _hamming(a, b):
    return np.unpackbits(a ^ b, axis=1).sum(1)


@pytest.mark.skipif(not native.is_available(), reason='C++ kernels unavailable')
@pytest.mark.parametrize('max_samples', [32, 10 ** 6])
def test_the_kernel_matches_its_numpy_reference(max_samples):
    img, seg = _scene()
    # Segments partly and wholly outside the image, one shorter than a pixel.
    seg = np.vstack([seg, [[-30.0, 10.0, 50.0, 12.0], [400.0, 5.0, 420.0, 30.0],
                           [10.0, 10.0, 10.4, 10.2]]])
    grad = ld.gradients(img)
    stats = native.lbd_band_statistics(grad, seg, max_samples)
    ref = ld.band_statistics_reference(grad, seg, max_samples)
    assert stats.shape == (len(seg), 72) and np.isfinite(stats).all()
    np.testing.assert_allclose(stats, ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(ld.binarize(stats), ld.binarize(ref))
    assert not stats[-1].any() and not stats[-2].any()   # too short / nothing inside
    assert stats[-3].any()


def test_a_segment_and_its_reverse_describe_alike():
    img, seg = _scene(1)
    d = ld.describe(img, seg)
    d_rev = ld.describe(img, seg[:, [2, 3, 0, 1]])
    assert np.median(_hamming(d, d_rev)) == 0
    assert np.mean(_hamming(d, d_rev) <= 8) > 0.95


def test_descriptors_survive_a_shift_a_rotation_and_a_brightness_change():
    img, seg = _scene(2)
    d = ld.describe(img, seg)
    H, W = img.shape
    # Shifted by whole pixels: the same samples, the same bits.
    shifted = np.zeros_like(img)
    shifted[7:, 11:] = img[:-7, :-11]
    inner = (seg.min(1) > 40) & (seg[:, [0, 2]].max(1) < W - 50) & (seg[:, [1, 3]].max(1) < H - 45)
    d_shift = ld.describe(shifted, seg[inner] + [11, 7, 11, 7])
    np.testing.assert_array_equal(d_shift, d[inner])
    # A quarter turn: (x, y) -> (y, W - 1 - x) for np.rot90.
    rot = np.ascontiguousarray(np.rot90(img))
    seg_rot = np.stack([seg[:, 1], W - 1 - seg[:, 0], seg[:, 3], W - 1 - seg[:, 2]], 1)
    assert np.median(_hamming(ld.describe(rot, seg_rot), d)) <= 4
    # Contrast and brightness: the normalised statistics do not move much.
    dim = (0.6 * img.astype(np.float64) + 30).astype(np.uint8)
    assert np.median(_hamming(ld.describe(dim, seg), d)) <= 8


def test_descriptors_tell_segments_apart():
    img, seg = _scene(3)
    rng = np.random.default_rng(3)
    noisy = (img + rng.normal(0, 4, img.shape)).clip(0, 255).astype(np.uint8)
    d, d_noisy = ld.describe(img, seg), ld.describe(noisy, seg)
    dist = np.unpackbits(d[:, None] ^ d_noisy[None], axis=2).sum(2)   # [M, M]
    same, other = np.diag(dist), dist[~np.eye(len(seg), dtype=bool)]
    assert len(seg) > 40
    # OpenCV's LBD on this scene: 92 % nearest, median 27 bits, 5th percentile 66.
    assert np.mean(dist.argmin(1) == np.arange(len(seg))) > 0.9
    assert np.median(same) < 27 and np.percentile(other, 5) > 45


def test_no_segments_no_descriptors_and_the_extractor_takes_either_descriptor():
    img, _ = _scene(4)
    assert ld.describe(img, np.zeros((0, 4))).shape == (0, 32)
    camera = Camera(fx=250.0, fy=250.0, cx=160.0, cy=120.0, width=320, height=240)
    depth = np.full(img.shape, 2.0, np.float32)
    for name in ('lbd', 'opencv'):
        lines = FeatureExtractor(camera, FeatureConfig(line_descriptor=name)).extract_lines(
            img, depth)
        assert len(lines) > 10 and lines.desc.shape == (len(lines), 32)
    with pytest.raises(ValueError, match="line_descriptor must be 'lbd' or 'opencv'"):
        FeatureExtractor(camera, FeatureConfig(line_descriptor='sift'))


def test_the_timing_command_prints_both_descriptors(tmp_path, monkeypatch, capsys):
    paths = []
    for seed in (5, 6):
        img, _ = _scene(seed)
        paths.append(tmp_path / f'{seed}.png')
        cv2.imwrite(str(paths[-1]), img)
    monkeypatch.setattr('sys.argv', ['line_descriptor', *map(str, paths)])
    ld._main()
    out = capsys.readouterr().out
    assert out.startswith('2 images, ') and 'this LBD' in out and 'OpenCV' in out
    monkeypatch.setattr('sys.argv', ['line_descriptor', str(tmp_path / 'missing.png')])
    with pytest.raises(SystemExit, match='cannot read'):
        ld._main()

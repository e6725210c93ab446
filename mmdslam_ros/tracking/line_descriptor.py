"""Binary Line Band Descriptors of image segments (LBD, Zhang & Koch 2013; paper §III-A).

A segment's support region is 9 bands of 7 rows parallel to it. Each row is sampled once a
pixel along the segment (at most MAX_SAMPLES times), and each sample's image gradient is
split into its positive and negative parts across and along the segment. Every row gets a
global Gaussian weight (σ = 31 rows) of its distance to the segment. A band is described by
the mean and the standard deviation, over its rows and its two neighbours' rows, of those
four sums, each row with a local Gaussian weight (σ = 7 rows) of its distance to the band's
centre. The segment is oriented by the gradient across it, which makes the descriptor
independent of the order of its endpoints and of image rotation. The 72 numbers are
normalised (means and deviations apart), clipped at 0.4 and normalised again, as SIFT does.
The 256 bits compare band descriptors pairwise, component by component: the 32 pairs of
nearest bands.

The band statistics run in C++ (`csrc/line_descriptor.cpp`) without the GIL;
`band_statistics_reference` is their numpy reference. OpenCV's `cv2.line_descriptor` needs
about 12 ms for 80 segments of a 640×480 image, this one about 2 ms
(`python -m mmdslam_ros.tracking.line_descriptor IMAGES` prints both); design notes in
docs/design.md (Tracking).
"""
from __future__ import annotations

import itertools

import cv2
import numpy as np

from mmdslam_ros.tracking import native

BANDS, WIDTH = 9, 7
ROWS, HALF = BANDS * WIDTH, (BANDS * WIDTH) // 2
CLIP = 0.4
# Samples a row takes along a segment: one a pixel up to this many, then spread evenly. A
# row's sums estimate the mean gradient profile across the segment, which is the same all
# along it; more samples of a long segment cost time and add little.
MAX_SAMPLES = 32


def _pairs() -> np.ndarray:
    """The 32 band pairs of the bits: nearest first, then nearest the centre, then lowest."""
    pairs = sorted(itertools.combinations(range(BANDS), 2),
                   key=lambda p: (p[1] - p[0], abs(p[0] + p[1] - (BANDS - 1)), p[0]))
    return np.array(pairs[:32], dtype=np.int64)


PAIRS = _pairs()


def gradients(gray: np.ndarray) -> np.ndarray:
    """Return the gradients [H, W, 2] int16 (x, y) of a uint8 image, smoothed first.

    The 5×5 Gaussian (σ 1.1) is the smoothing of an image pyramid's first level; without
    it sensor noise flips many more bits between two views of a segment (docs/design.md).
    """
    smooth = cv2.GaussianBlur(gray, (5, 5), 0)
    return cv2.merge([cv2.Sobel(smooth, cv2.CV_16S, 1, 0, ksize=3),
                      cv2.Sobel(smooth, cv2.CV_16S, 0, 1, ksize=3)])


def _row_sums(grad, p, u, n_t, step, offsets) -> np.ndarray:
    """The [len(offsets), 4] sums (a+, a-, b+, b-) of rows `offsets` of one segment."""
    H, W = grad.shape[:2]
    n = np.array([-u[1], u[0]])
    t = np.arange(n_t, dtype=np.float64)[None, :]
    o = np.asarray(offsets, dtype=np.float64)[:, None]
    x = (p[0] + o * n[0]) + t * (step * u[0])
    y = (p[1] + o * n[1]) + t * (step * u[1])
    xi, yi = np.floor(x + 0.5).astype(np.int64), np.floor(y + 0.5).astype(np.int64)
    inside = (xi >= 0) & (yi >= 0) & (xi < W) & (yi < H)
    g = grad[yi.clip(0, H - 1), xi.clip(0, W - 1)].astype(np.float64)
    g0, g1 = np.where(inside, g[..., 0], 0.0), np.where(inside, g[..., 1], 0.0)
    a, b = g0 * n[0] + g1 * n[1], g0 * u[0] + g1 * u[1]
    return np.stack([np.maximum(a, 0).sum(1), np.maximum(-a, 0).sum(1),
                     np.maximum(b, 0).sum(1), np.maximum(-b, 0).sum(1)], axis=1)


def _band_weights() -> list:
    """Per band: (first row, last row + 1, global × local weight of each of those rows)."""
    rows = np.arange(ROWS, dtype=np.float64)
    wg = np.exp(-(rows - HALF) ** 2 / (2.0 * (0.5 * (ROWS - 1)) ** 2))
    out = []
    for j in range(BANDS):
        lo, hi = max(0, (j - 1) * WIDTH), min(ROWS, (j + 2) * WIDTH)
        centre = j * WIDTH + 0.5 * (WIDTH - 1)
        out.append((lo, hi, wg[lo:hi] * np.exp(-(rows[lo:hi] - centre) ** 2 / (2.0 * WIDTH ** 2))))
    return out


def band_statistics_reference(grad: np.ndarray, seg: np.ndarray,
                              max_samples: int = MAX_SAMPLES) -> np.ndarray:
    """Numpy reference of the C++ kernel: [M, 72] band means and deviations of segments."""
    out = np.zeros((len(seg), BANDS * 8))
    bands = _band_weights()
    for m, s in enumerate(np.asarray(seg, dtype=np.float64)):
        p, u = s[:2].copy(), s[2:] - s[:2]
        length = float(np.hypot(*u))
        if not length >= 1.0:
            continue
        u = u / length
        n_t = max(2, min(int(np.floor(length)) + 1, max_samples))
        step = length / (n_t - 1)
        centre = _row_sums(grad, p, u, n_t, step, [0.0])[0]
        if centre[0] < centre[1]:
            p, u = s[2:].copy(), -u
        acc = _row_sums(grad, p, u, n_t, step, np.arange(ROWS) - HALF)
        for j, (lo, hi, w) in enumerate(bands):
            v = w[:, None] * acc[lo:hi]
            mu = v.mean(0)
            out[m, 8 * j:8 * j + 4] = mu
            out[m, 8 * j + 4:8 * j + 8] = np.sqrt(np.maximum((v * v).mean(0) - mu * mu, 0.0))
    return out


def band_statistics(grad: np.ndarray, seg: np.ndarray,
                    max_samples: int = MAX_SAMPLES) -> np.ndarray:
    """[M, 72] band statistics of segments [M, 4] on gradients [H, W, 2] (C++ or numpy)."""
    if native.is_available():
        return native.lbd_band_statistics(grad, seg, max_samples)
    return band_statistics_reference(grad, seg, max_samples)


def binarize(stats: np.ndarray) -> np.ndarray:
    """Return [M, 32] uint8 descriptors from [M, 72] band statistics."""
    M = len(stats)
    d = np.asarray(stats, dtype=np.float64).reshape(M, BANDS, 2, 4)
    # Means and deviations are normalised apart (their scales differ), then clipped.
    norm = np.sqrt((d ** 2).sum(axis=(1, 3), keepdims=True))
    d = np.minimum(d / np.maximum(norm, 1e-12), CLIP)
    d = d / np.maximum(np.sqrt((d ** 2).sum(axis=(1, 2, 3), keepdims=True)), 1e-12)
    d = d.reshape(M, BANDS, 8)
    bits = d[:, PAIRS[:, 0], :] > d[:, PAIRS[:, 1], :]          # [M, 32, 8]
    return np.packbits(bits.reshape(M, 256), axis=1)


def describe(gray: np.ndarray, seg: np.ndarray, max_samples: int = MAX_SAMPLES) -> np.ndarray:
    """Return [M, 32] uint8 LBD descriptors of segments [M, 4] of a uint8 image."""
    seg = np.asarray(seg, dtype=np.float64).reshape(-1, 4)
    if len(seg) == 0:
        return np.zeros((0, 32), np.uint8)
    return binarize(band_statistics(gradients(gray), seg, max_samples))


def _main() -> None:
    """Time this descriptor against OpenCV's on the segments the tracker keeps of images."""
    import argparse
    import time
    from pathlib import Path

    from mmdslam_ros.camera import Camera
    from mmdslam_ros.tracking.config import FeatureConfig
    from mmdslam_ros.tracking.features import FeatureExtractor
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('images', nargs='+', type=Path, help='colour or grey images')
    args = parser.parse_args()
    extractors: dict = {}
    ours, theirs, count = [], [], []
    for path in args.images:
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise SystemExit(f'cannot read {path}')
        H, W = gray.shape
        if (H, W) not in extractors:     # the intrinsics do not matter to the 2D segments
            camera = Camera(fx=W, fy=W, cx=W / 2, cy=H / 2, width=W, height=H)
            extractors[H, W] = [FeatureExtractor(camera, FeatureConfig(line_descriptor=name))
                                for name in ('lbd', 'opencv')]
        lbd, opencv = extractors[H, W]
        seg = lbd.detect_segments(gray)
        t0 = time.perf_counter()
        lbd.describe_segments(gray, seg)
        t1 = time.perf_counter()
        opencv.describe_segments(gray, seg)
        ours.append(t1 - t0)
        theirs.append(time.perf_counter() - t1)
        count.append(len(seg))
    print(f'{len(args.images)} images, {np.mean(count):.0f} segments each: this LBD '
          f'{1e3 * np.median(ours):.2f} ms an image, OpenCV {1e3 * np.median(theirs):.2f} ms')


if __name__ == '__main__':
    _main()

"""Rendering quality metrics: PSNR, SSIM and LPIPS availability (DESIGN §6; paper Table II).

PSNR may be masked to the pixels with valid ground-truth depth, as the evaluation protocol
asks; say so where the number is reported. SSIM is the plain single-scale index of Wang et
al. 2004 (not MS-SSIM). LPIPS (AlexNet) needs pretrained weights that cannot be downloaded
on these machines, so it is only offered when they are already on disk, and never faked.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

SSIM_WINDOW = 11  # Gaussian window side (pixels), Wang et al. 2004
SSIM_SIGMA = 1.5  # Gaussian window standard deviation (pixels)
SSIM_K1 = 0.01
SSIM_K2 = 0.03
ALEXNET_WEIGHTS = 'alexnet-owt-7be5be79.pth'  # torchvision's ImageNet AlexNet checkpoint


def default_max_val(img: np.ndarray) -> float:
    """Return the peak value implied by an image's dtype: 255 for uint8, 1.0 for floats."""
    dtype = np.asarray(img).dtype
    if dtype == np.uint8:
        return 255.0
    if dtype.kind == 'f':
        return 1.0
    raise ValueError(f'no default peak value for {dtype} images: pass max_val')


def psnr(img: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None,
         max_val: float | None = None) -> float:
    """Compute the peak signal-to-noise ratio of `img` against `ref` (dB).

    Args:
        img: [H, W] or [H, W, C] image (uint8 in 0..255, or float in 0..1).
        ref: reference image of the same shape and dtype kind.
        mask: optional [H, W] bool, True where a pixel counts — usually the pixels with
            valid ground-truth depth (depth > 0); every channel of those pixels is used.
        max_val: peak value; by default 255 for uint8 inputs, 1.0 otherwise.

    Returns:
        PSNR in dB; +inf when the images are identical on the counted pixels.

    Raises:
        ValueError: mismatched shapes or dtypes, non-finite values, or an empty mask.
    """
    img, ref = _check_pair(img, ref, 'psnr')
    peak = default_max_val(img) if max_val is None else float(max_val)
    diff = img.astype(np.float64) - ref.astype(np.float64)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != img.shape[:2]:
            raise ValueError(f'psnr: mask shape {mask.shape} does not match image '
                             f'{img.shape[:2]}')
        mask = mask.astype(bool)
        if not mask.any():
            raise ValueError('psnr: mask selects no pixels (no valid depth?)')
        diff = diff[mask]
    mse = float(np.mean(diff ** 2))
    if mse == 0.0:
        return float('inf')
    return float(10.0 * np.log10(peak ** 2 / mse))


def ssim(img: np.ndarray, ref: np.ndarray, max_val: float | None = None) -> float:
    """Compute the single-scale SSIM of `img` against `ref` (Wang et al. 2004, not MS-SSIM).

    An 11x11 Gaussian window (sigma 1.5), K1 = 0.01, K2 = 0.03; statistics are taken only
    where the whole window fits in the image ('valid', as the authors' MATLAB code, with
    no down-sampling), per channel, and the SSIM maps are averaged over channels and
    pixels. Matches scikit-image's `structural_similarity(gaussian_weights=True,
    sigma=1.5, use_sample_covariance=False, data_range=max_val)` by construction
    (not run here: scikit-image is not installed).

    Args:
        img: [H, W] or [H, W, C] image with H, W >= 11 (uint8 or float in 0..1).
        ref: reference image of the same shape and dtype kind.
        max_val: dynamic range L; by default 255 for uint8 inputs, 1.0 otherwise.

    Returns:
        Mean SSIM in [-1, 1]; 1 for identical images.
    """
    import cv2

    img, ref = _check_pair(img, ref, 'ssim')
    if min(img.shape[:2]) < SSIM_WINDOW:
        raise ValueError(f'ssim: image {img.shape[:2]} is smaller than the '
                         f'{SSIM_WINDOW}x{SSIM_WINDOW} window')
    L = default_max_val(img) if max_val is None else float(max_val)  # noqa: N806
    c1, c2 = (SSIM_K1 * L) ** 2, (SSIM_K2 * L) ** 2
    x = img.astype(np.float64).reshape(img.shape[0], img.shape[1], -1)
    y = ref.astype(np.float64).reshape(x.shape)
    w = gaussian_window_1d()
    r = SSIM_WINDOW // 2

    def filt(a):
        out = cv2.sepFilter2D(a, cv2.CV_64F, w, w, borderType=cv2.BORDER_REFLECT)
        return out.reshape(a.shape)[r:-r, r:-r]  # keep only windows inside the image

    mu_x, mu_y = filt(x), filt(y)
    var_x = filt(x * x) - mu_x ** 2
    var_y = filt(y * y) - mu_y ** 2
    cov = filt(x * y) - mu_x * mu_y
    ssim_map = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)
                / ((mu_x ** 2 + mu_y ** 2 + c1) * (var_x + var_y + c2)))
    return float(ssim_map.mean())


def gaussian_window_1d(size: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA) -> np.ndarray:
    """Return the normalised 1-D Gaussian [size] whose outer product is the SSIM window."""
    u = np.arange(size, dtype=np.float64) - (size - 1) / 2.0
    g = np.exp(-u ** 2 / (2.0 * sigma ** 2))
    return g / g.sum()


def lpips_available() -> tuple[bool, str]:
    """Report whether LPIPS (AlexNet) can run here without downloading anything.

    Returns:
        (available, reason): reason says what is missing when it is not available.
    """
    spec = importlib.util.find_spec('lpips')
    if spec is None:
        return False, ('LPIPS skipped: the `lpips` package is not installed (its AlexNet '
                       'weights cannot be downloaded on this machine)')
    lin = Path(spec.origin).parent / 'weights' / 'v0.1' / 'alex.pth'
    if not lin.is_file():
        return False, f'LPIPS skipped: linear-layer weights {lin} are missing'
    if importlib.util.find_spec('torchvision') is None:
        return False, 'LPIPS skipped: torchvision (AlexNet backbone) is not installed'
    import torch

    backbone = Path(torch.hub.get_dir()) / 'checkpoints' / ALEXNET_WEIGHTS
    if not backbone.is_file():
        return False, (f'LPIPS skipped: AlexNet ImageNet weights {backbone} are not on disk '
                       'and cannot be downloaded here')
    return True, f'LPIPS (AlexNet) with local weights {backbone}'


def lpips_alex(img: np.ndarray, ref: np.ndarray) -> float:
    """Compute LPIPS (AlexNet, inputs scaled to [-1, 1]) of `img` against `ref`.

    Args:
        img: [H, W, 3] RGB image (uint8 or float in 0..1).
        ref: reference image of the same shape.

    Raises:
        RuntimeError: LPIPS is not available here (see `lpips_available`).
    """
    ok, reason = lpips_available()
    if not ok:
        raise RuntimeError(reason)
    import lpips
    import torch

    img, ref = _check_pair(img, ref, 'lpips')
    peak = default_max_val(img)

    def to_tensor(a):
        t = torch.from_numpy(a.astype(np.float32) / peak).permute(2, 0, 1)[None]
        return t * 2.0 - 1.0

    global _LPIPS_MODEL
    if _LPIPS_MODEL is None:
        _LPIPS_MODEL = lpips.LPIPS(net='alex', verbose=False).eval()
    with torch.no_grad():
        return float(_LPIPS_MODEL(to_tensor(img), to_tensor(ref)).item())


_LPIPS_MODEL = None


def _check_pair(img, ref, name: str) -> tuple[np.ndarray, np.ndarray]:
    img, ref = np.asarray(img), np.asarray(ref)
    if img.shape != ref.shape:
        raise ValueError(f'{name}: image shape {img.shape} does not match reference '
                         f'{ref.shape}')
    if img.ndim not in (2, 3):
        raise ValueError(f'{name}: expected an [H, W] or [H, W, C] image, got {img.shape}')
    if (img.dtype == np.uint8) != (ref.dtype == np.uint8):
        raise ValueError(f'{name}: image dtype {img.dtype} and reference dtype {ref.dtype} '
                         'imply different value ranges (uint8 0..255 vs float 0..1)')
    for label, a in (('image', img), ('reference', ref)):
        if a.dtype.kind == 'f' and not np.all(np.isfinite(a)):
            raise ValueError(f'{name}: {label} contains NaN or infinite values')
    return img, ref

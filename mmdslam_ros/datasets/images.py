"""Image files, raw image buffers and camera files, converted once to RGBDFrame units (DESIGN §1).

Colour becomes H x W x 3 uint8 RGB, depth H x W float32 metres with 0 = invalid. The buffer
codecs (`decode_image`, `encode_image`) serve both the bag reader (rosbags messages) and the
ROS nodes (rclpy messages): they take the fields of a sensor_msgs/Image, not the message.
"""
from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import yaml

from mmdslam_ros.camera import Camera
from mmdslam_ros.datasets.errors import DatasetError
from mmdslam_ros.undistortion import check_coefficients

# encoding -> (dtype, channels)
ENCODINGS = {
    'rgb8': (np.uint8, 3),
    'bgr8': (np.uint8, 3),
    'mono8': (np.uint8, 1),
    '16UC1': (np.uint16, 1),
    'mono16': (np.uint16, 1),
    '32FC1': (np.float32, 1),
}
MM_PER_M = 1000.0


def _read_file(path: str | Path, kind: str) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, f'missing {kind} file')
    # imdecode of the bytes (not imread) so that a non-ASCII path or a truncated file gives
    # None rather than a C++ warning on stderr.
    try:
        raw = np.fromfile(str(path), dtype=np.uint8)
    except OSError as exc:
        raise DatasetError(path, f'cannot read {kind} file: {exc}') from None
    return raw


def read_color(path: str | Path) -> np.ndarray:
    """Read a PNG or JPEG colour image as RGB.

    Returns:
        [H, W, 3] uint8 RGB.

    Raises:
        DatasetError: the file is missing or not a readable image.
    """
    raw = _read_file(path, 'colour image')
    image = cv2.imdecode(raw, cv2.IMREAD_COLOR) if raw.size else None
    if image is None:
        raise DatasetError(path, 'not a readable PNG/JPEG colour image (corrupt or empty)')
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_depth_png(path: str | Path, scale: float) -> np.ndarray:
    """Read a 16-bit single-channel depth PNG and convert it to metres.

    Args:
        path: the PNG file.
        scale: stored value per metre (TUM 5000, Replica 6553.5, ScanNet 1000).

    Returns:
        [H, W] float32 metres, 0 where the sensor gave no depth.

    Raises:
        DatasetError: missing, corrupt, or not 16-bit single channel.
    """
    raw = _read_file(path, 'depth image')
    depth = cv2.imdecode(raw, cv2.IMREAD_UNCHANGED) if raw.size else None
    if depth is None:
        raise DatasetError(path, 'not a readable depth PNG (corrupt or empty)')
    if depth.dtype != np.uint16 or depth.ndim != 2:
        channels = 1 if depth.ndim == 2 else depth.shape[2]
        raise DatasetError(path, f'depth PNG must be 16-bit single channel, got {depth.dtype} '
                           f'with {channels} channel(s) (an 8-bit export loses the depth)')
    return depth.astype(np.float32) / np.float32(scale)


_PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'
_PNG_IEND = b'IEND\xaeB`\x82'


def image_file_problem(path: str | Path, kind: str, size: tuple[int, int] | None = None,
                       depth: bool = False) -> str | None:
    """Say what is wrong with an image file from its header and tail, without decoding it.

    A cheap check of every frame at open time (a few dozen bytes per file) finds the usual
    casualties of a long recording or copy: missing, empty and truncated files, and depth
    images of the wrong size or bit depth. Damage inside the compressed data shows only
    when the frame is decoded.

    Args:
        path: the image file.
        kind: what it is ('colour image', 'depth image'), for the message.
        size: expected (width, height), or None to accept any (PNG only).
        depth: the file must be a 16-bit single-channel PNG.

    Returns:
        The problem in words, or None when the file looks whole.
    """
    path = Path(path)
    try:
        with open(path, 'rb') as f:
            head = f.read(33)
            f.seek(0, 2)
            n_bytes = f.tell()
            f.seek(max(0, n_bytes - 16))
            tail = f.read()
    except FileNotFoundError:
        return f'missing {kind} file'
    except OSError as exc:
        return f'cannot read {kind} file: {exc}'
    if n_bytes == 0:
        return f'empty {kind} file (0 bytes)'
    if head.startswith(_PNG_SIGNATURE):
        if len(head) < 33 or head[12:16] != b'IHDR':
            return f'{kind}: PNG header is cut short'
        width, height = int.from_bytes(head[16:20], 'big'), int.from_bytes(head[20:24], 'big')
        bits, colour_type = head[24], head[25]
        if not tail.endswith(_PNG_IEND):
            return f'truncated {kind}: the PNG has no end chunk ({n_bytes} bytes)'
        if depth and (bits != 16 or colour_type != 0):
            return (f'depth PNG must be 16-bit single channel, got {bits}-bit colour type '
                    f'{colour_type}')
        if size is not None and (width, height) != tuple(size):
            return f'{kind} is {width}x{height}, the camera is {size[0]}x{size[1]}'
        return None
    if head.startswith(b'\xff\xd8'):
        if depth:
            return 'depth image is a JPEG, not a 16-bit PNG'
        if b'\xff\xd9' not in tail:
            return f'truncated {kind}: the JPEG has no end marker ({n_bytes} bytes)'
        return None
    return None    # another format OpenCV may read (TIFF, BMP...): decoding will tell


def _camera_file_data(path: Path):
    try:
        return yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError, UnicodeDecodeError) as exc:
        raise DatasetError(path, f'cannot read camera file: {exc}') from None


def read_camera_yaml(path: str | Path) -> tuple[Camera, float | None]:
    """Read a camera file of `config/cameras` (fx fy cx cy width height [depth_scale]).

    Returns:
        (camera, depth_scale), depth_scale None when the file has none.
    """
    path = Path(path)
    data = _camera_file_data(path)
    keys = ('fx', 'fy', 'cx', 'cy', 'width', 'height')
    if not isinstance(data, dict) or any(k not in data for k in keys):
        raise DatasetError(path, f'camera file needs the keys {", ".join(keys)}')
    try:
        camera = Camera(float(data['fx']), float(data['fy']), float(data['cx']),
                        float(data['cy']), int(data['width']), int(data['height']))
        scale = float(data['depth_scale']) if 'depth_scale' in data else None
    except (TypeError, ValueError) as exc:
        raise DatasetError(path, f'camera file has a non-numeric value: {exc}') from None
    check_camera(camera, path, scale)
    return camera, scale


def camera_problem(camera: Camera, depth_scale: float | None = None) -> tuple[str, str] | None:
    """Return (field, what is wrong) of the first impossible intrinsic; None if all hold.

    A zero or negative focal length, a principal point off the image or a non-positive
    depth scale does not fail where it is read: tracking later stops on a singular
    matrix or NaN scales that name nothing (issue 25). Checked: fx, fy > 0, width and
    height > 0, 0 <= cx <= width, 0 <= cy <= height, depth_scale > 0, all finite.
    """
    for name in ('fx', 'fy'):
        value = getattr(camera, name)
        if not (np.isfinite(value) and value > 0):
            return name, f'is {value}; a focal length must be a positive number of pixels'
    for name in ('width', 'height'):
        if getattr(camera, name) <= 0:
            return name, f'is {getattr(camera, name)}; the image size must be positive'
    for name, size in (('cx', 'width'), ('cy', 'height')):
        value, limit = getattr(camera, name), getattr(camera, size)
        if not (np.isfinite(value) and 0 <= value <= limit):
            return name, (f'is {value}; the principal point must lie inside the image '
                          f'(0..{limit}, the {size})')
    if depth_scale is not None and not (np.isfinite(depth_scale) and depth_scale > 0):
        return 'depth_scale', f'is {depth_scale}; it must be a positive number per metre'
    return None


def check_camera(camera: Camera, path: str | Path, depth_scale: float | None = None,
                 fields: dict | None = None) -> None:
    """Raise DatasetError naming `path` and the field if `camera_problem` finds one.

    Args:
        fields: how the file names each field, where it differs (e.g. {'fx': 'K[0][0]'}).
    """
    problem = camera_problem(camera, depth_scale)
    if problem is not None:
        name, what = problem
        raise DatasetError(path, f'camera field {(fields or {}).get(name, name)} {what}')


def read_camera_distortion(path: str | Path) -> np.ndarray | None:
    """Return the optional `distortion: [k1, k2, p1, p2, k3]` of a camera file (None: none).

    Raises:
        DatasetError: the file cannot be read or the coefficients are not 4, 5 or 8
            finite numbers.
    """
    path = Path(path)
    data = _camera_file_data(path)
    if not isinstance(data, dict) or data.get('distortion') is None:
        return None
    try:
        return check_coefficients(data['distortion'])
    except ValueError as exc:
        raise DatasetError(path, f'camera file key distortion: {exc}') from None


def shipped_camera_file(name: str) -> Path:
    """Return the path of `config/cameras/<name>.yaml` shipped with the package."""
    from mmdslam_ros.ros_env import find_config_file
    try:
        return Path(find_config_file(f'cameras/{name}.yaml'))
    except FileNotFoundError as exc:
        raise DatasetError(f'config/cameras/{name}.yaml', str(exc)) from None


def check_frame_sizes(camera: Camera, color: np.ndarray, depth: np.ndarray,
                      color_file: Path, depth_file: Path) -> None:
    """Raise DatasetError naming the file whose image size differs from the camera's."""
    size = (camera.height, camera.width)
    if color.shape[:2] != size:
        raise DatasetError(color_file, f'colour is {color.shape[1]}x{color.shape[0]}, the '
                           f'camera is {camera.width}x{camera.height}')
    if depth.shape != size:
        raise DatasetError(depth_file, f'depth is {depth.shape[1]}x{depth.shape[0]}, the '
                           f'camera is {camera.width}x{camera.height}')


def decode_image(height: int, width: int, encoding: str, step: int, is_bigendian: bool,
                 data) -> np.ndarray:
    """Decode the fields of a sensor_msgs/Image into RGBDFrame units.

    Colour encodings (rgb8, bgr8) give [H, W, 3] uint8 RGB, mono8 gives [H, W] uint8,
    16UC1 / mono16 millimetres give [H, W] float32 metres, 32FC1 gives float32 metres with
    NaN, inf and negative values set to 0 (the frame convention for "no depth").

    Raises:
        ValueError: unknown encoding, or `data` / `step` do not fit height x width.
    """
    if encoding not in ENCODINGS:
        raise ValueError(f'unsupported image encoding {encoding!r}; '
                         f'supported: {", ".join(ENCODINGS)}')
    dtype, channels = ENCODINGS[encoding]
    row_bytes = width * channels * np.dtype(dtype).itemsize
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data
    buf = buf.reshape(-1).view(np.uint8)
    if step < row_bytes or buf.size < step * height or height <= 0 or width <= 0:
        raise ValueError(f'{encoding} image of {width}x{height} needs step >= {row_bytes} and '
                         f'{row_bytes * height} bytes, got step {step} and {buf.size} bytes')
    rows = buf[:step * height].reshape(height, step)[:, :row_bytes]
    big = is_bigendian and np.dtype(dtype).itemsize > 1
    typed = np.dtype(dtype).newbyteorder('>' if big else '<')
    pixels = np.ascontiguousarray(rows).view(typed).reshape(height, width, channels)
    pixels = pixels.astype(dtype, copy=False)
    if encoding == 'rgb8':
        return pixels.copy()
    if encoding == 'bgr8':
        return np.ascontiguousarray(pixels[..., ::-1])
    if encoding == 'mono8':
        return pixels[..., 0].copy()
    if dtype == np.uint16:
        return pixels[..., 0].astype(np.float32) / np.float32(MM_PER_M)
    depth = pixels[..., 0].astype(np.float32, copy=True)
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def encode_image(image: np.ndarray, encoding: str) -> tuple[int, bytes]:
    """Encode an RGBDFrame-unit image as sensor_msgs/Image bytes (little endian).

    Args:
        image: [H, W, 3] uint8 RGB for rgb8/bgr8, [H, W] uint8 for mono8, [H, W] float
            metres for 16UC1 (written as rounded millimetres; NaN, negative and beyond
            65.535 m -> 0 = invalid; a uint16 array is taken as millimetres) and 32FC1.
        encoding: one of rgb8, bgr8, mono8, 16UC1, 32FC1.

    Returns:
        (step, data).

    Raises:
        ValueError: unknown encoding or an image of the wrong shape for it.
    """
    if encoding not in ENCODINGS or encoding == 'mono16':
        raise ValueError(f'unsupported image encoding {encoding!r} for writing; '
                         'supported: rgb8, bgr8, mono8, 16UC1, 32FC1')
    image = np.asarray(image)
    _, channels = ENCODINGS[encoding]
    want = 3 if channels == 3 else 2
    if image.ndim != want or (channels == 3 and image.shape[2] != 3):
        shape = '[H, W, 3]' if channels == 3 else '[H, W]'
        raise ValueError(f'{encoding} needs an array of {shape}, got shape {image.shape}')
    if encoding == 'bgr8':
        out = image[..., ::-1].astype(np.uint8)
    elif encoding in ('rgb8', 'mono8'):
        out = image.astype(np.uint8, copy=False)
    elif encoding == '16UC1':
        if image.dtype == np.uint16:
            out = image
        else:
            mm = image.astype(np.float64) * MM_PER_M
            np.rint(mm, out=mm)
            # Beyond 65.535 m a saturated value would be a wrong depth: mark it invalid.
            mm[~np.isfinite(mm) | (mm < 0) | (mm > 65535)] = 0.0
            out = mm.astype(np.uint16)
    else:
        out = image.astype(np.float32, copy=False)
    if sys.byteorder == 'big' and out.dtype.itemsize > 1:
        out = out.byteswap()
    out = np.ascontiguousarray(out)
    return out.shape[1] * out.itemsize * (3 if out.ndim == 3 else 1), out.tobytes()


COLOR_IMAGE_SUFFIXES = ('.png', '.jpg', '.jpeg')


def image_files(folders: list[Path]) -> list[Path]:
    """Return the colour images under the folders: .png/.jpg files, found recursively,
    whose path below the folder does not say 'depth'.

    Raises:
        ValueError: a folder does not exist (named).
    """
    files = []
    for folder in folders:
        if not Path(folder).is_dir():
            raise ValueError(f'{folder}: not a folder of training images')
        files += sorted(p for p in Path(folder).rglob('*')
                        if p.suffix.lower() in COLOR_IMAGE_SUFFIXES
                        and 'depth' not in p.relative_to(folder).as_posix().lower())
    return files

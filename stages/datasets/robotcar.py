"""Reading Oxford RobotCar as the dataset SDK exports it (``prepare_robotcar``'s ``source:
exported``; the raw download is read by stages/datasets/robotcar_raw.py): demosaiced, undistorted
left-camera PNGs, sparse GT depth maps, and the SDK's pinhole model of that camera.

Layout accepted under ``<src>/<session>/`` (folder names are parameters of prepare_robotcar)::

    stereo/left/<timestamp>.png     8-bit colour, 1280x960, already demosaiced and undistorted
                                    (SDK: image.load_image(path, model) then save as PNG)
    depth/<timestamp>.npy           float (960, 1280) metres, 0 = no return
    depth/<timestamp>_depth.npy     the same, named as in the STEPS/RNW release
    depth/<timestamp>.png           uint16 (960, 1280), metres * 256 (KITTI convention), 0 = none

Colour: PNGs on disk are RGB in the PNG sense; OpenCV reads them as BGR, converted here once,
so the stored images are RGB (the release keeps BGR throughout).
"""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from stages.config import InputError
from stages.datasets import schema

NATIVE_SIZE = (1280, 960)  # (W, H) of the Bumblebee XB3 images
# fx, fy, cx, cy of the SDK's stereo_wide_left model (models/stereo_wide_left.txt: the model the
# SDK's camera_model.py picks for stereo/left), the
# left camera of the Bumblebee XB3 at 1280x960, valid for images undistorted by the SDK
SDK_LEFT_INTRINSICS = (983.044006, 983.044006, 643.646973, 493.378998)
DEPTH_PNG_SCALE = 256.0
DEPTH_MAX_M = 1000.0


class RobotCarError(InputError, ValueError):
    """A RobotCar file is missing or not in the expected format; the message names it."""


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def read_intrinsics_file(path: str | os.PathLike) -> np.ndarray:
    """(3, 3) K from an SDK camera model file (first line ``fx fy cx cy``) or a 3x3 ``.npy``
    (the release's ``intrinsic.npy``; a 4x4 one is cut to 3x3)."""
    path = Path(path)
    if not path.is_file():
        raise RobotCarError(f"missing intrinsics file: {path}")
    if path.suffix == ".npy":
        K = np.load(path, allow_pickle=False).astype(np.float64)
        if K.shape == (4, 4):
            K = K[:3, :3]
        if K.shape != (3, 3):
            raise RobotCarError(f"{path}: expected a 3x3 (or 4x4) matrix, got {K.shape}")
        return K
    first = path.read_text().strip().splitlines()[:1]
    try:
        values = [float(v) for v in first[0].split()] if first else []
    except ValueError:
        values = []
    if len(values) != 4:
        raise RobotCarError(f"{path}: first line must be 'fx fy cx cy' (the SDK model format), got {first}")
    return intrinsics_matrix(*values)


def read_image_file(path: str | os.PathLike) -> np.ndarray:
    """The image at ``path`` as OpenCV reads it (unchanged depth and channels); refuses a
    missing or unreadable file, naming it."""
    path = Path(path)
    if not path.is_file():
        raise RobotCarError(f"missing image: {path}")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise RobotCarError(f"corrupt or unreadable image: {path}")
    return image


def read_left_image(path: str | os.PathLike, size: tuple[int, int] = NATIVE_SIZE) -> np.ndarray:
    """(H, W, 3) uint8 RGB of one exported left-camera image, checked against ``size`` (W, H)."""
    image = read_image_file(path)
    if image.ndim == 2:
        raise RobotCarError(
            f"{path}: single-channel image: this looks like a raw Bayer frame; demosaic and undistort "
            f"it with the RobotCar SDK (image.load_image with the camera model) first"
        )
    if image.dtype != np.uint8:
        raise RobotCarError(f"{path}: expected 8-bit colour, got {image.dtype}")
    if image.shape[2] == 4:
        image = image[..., :3]
    h, w = image.shape[:2]
    if (w, h) != tuple(size):
        raise RobotCarError(f"{path}: image is {w}x{h}, expected {size[0]}x{size[1]}")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def find_depth(depth_dir: str | os.PathLike, timestamp: str, fmt: str = "auto") -> Path | None:
    """The GT file of ``timestamp`` in ``depth_dir`` for format ``auto|npy|png16``, or None."""
    depth_dir = Path(depth_dir)
    names = {"npy": (f"{timestamp}.npy", f"{timestamp}_depth.npy"), "png16": (f"{timestamp}.png",)}
    candidates = names["npy"] + names["png16"] if fmt == "auto" else names[fmt]
    for name in candidates:
        if (depth_dir / name).is_file():
            return depth_dir / name
    return None


def read_depth(path: str | os.PathLike, size: tuple[int, int] = NATIVE_SIZE) -> np.ndarray:
    """(H, W) float32 metres (0 = no return) from a ``.npy`` (metres) or 16-bit ``.png``
    (metres * 256); checks size and unit.

    Raises:
        RobotCarError: naming the file, for a wrong size, negative or non-finite values, a
            maximum above 1000 (probably millimetres) or at most 1 (probably normalised).
    """
    path = Path(path)
    if path.suffix == ".npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise RobotCarError(f"corrupt or unreadable depth: {path} ({exc})") from exc
        if not np.issubdtype(depth.dtype, np.floating):
            raise RobotCarError(f"{path}: expected float metres, got {depth.dtype} (a PNG-style integer map?)")
    else:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise RobotCarError(f"corrupt or unreadable depth: {path}")
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise RobotCarError(f"{path}: a PNG depth must be single-channel uint16 (metres * 256), got {raw.dtype} {raw.shape}")
        depth = raw.astype(np.float64) / DEPTH_PNG_SCALE
    depth = np.squeeze(depth)
    if depth.shape != (size[1], size[0]):
        raise RobotCarError(f"{path}: depth is {depth.shape}, expected ({size[1]}, {size[0]}) like the images")
    if not np.all(np.isfinite(depth)) or depth.min() < 0:
        raise RobotCarError(f"{path}: depth has negative or non-finite values (use 0 for 'no return')")
    top = float(depth.max())
    if top > DEPTH_MAX_M:
        raise RobotCarError(f"{path}: max depth {top:g} > {DEPTH_MAX_M:g}: probably millimetres, expected metres")
    if 0 < top <= 1.0:
        raise RobotCarError(f"{path}: max depth {top:g} <= 1: probably normalised or inverse depth, expected metres")
    return depth.astype(np.float32)


def resample_sparse_depth(depth: np.ndarray, height: int, width: int) -> np.ndarray:
    """Sparse depth resized to (height, width) without inventing values: every valid pixel
    moves to the pixel its centre maps to, the nearest return wins (``schema.splat_depth``).

    Args:
        depth: (H, W) metres, 0 = no return.
    Returns:
        (height, width) float32 metres, 0 = no return.
    """
    h, w = depth.shape
    rows, cols = np.nonzero(depth > 0)
    u = (cols + 0.5) * (width / w) - 0.5
    v = (rows + 0.5) * (height / h) - 0.5
    return schema.splat_depth(u, v, depth[rows, cols], height, width)

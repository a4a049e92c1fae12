"""Reading CARLA-EPE (photoreal night frames from CARLA with dense depth) from a folder.

Layouts accepted under ``<src>`` (folder names are parameters of prepare_carla_epe)::

    <src>/<sequence>/rgb/<frame>.png      8-bit colour (PNG, or .jpg), any size, all equal
    <src>/<sequence>/depth/<frame>.npy    float (H, W) metres, CARLA's far plane 1000 m
    <src>/<sequence>/depth/<frame>.png    CARLA's 24-bit depth encoding (ColorConverter.Raw):
                                          depth = (R + G*256 + B*256^2) / (256^3 - 1) * 1000 m

or the same without the sequence level (``<src>/rgb``, ``<src>/depth``: one sequence named
``main``). Frames are ordered by name with numbers compared as numbers (``9`` before ``10``).

Intrinsics come from the camera's horizontal field of view, as CARLA builds them: a pinhole with
square pixels, ``fx = fy = W / (2 tan(fov / 2))`` and the principal point at the image centre.
CARLA writes that centre as ``W / 2`` in coordinates whose integers are pixel corners; with this
project's pixel-centre convention it is ``(W - 1) / 2``.
"""
from __future__ import annotations

import math
import os
import re
from pathlib import Path

import cv2
import numpy as np

from stages.config import InputError

CARLA_FAR_M = 1000.0
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


class CarlaEpeError(InputError, ValueError):
    """A CARLA-EPE file is missing or in an unexpected format; the message names it."""


def intrinsics_from_fov(width: int, height: int, fov_deg: float) -> np.ndarray:
    """(3, 3) K in pixels for a CARLA camera of ``width`` x ``height`` and horizontal FOV."""
    if not 0 < fov_deg < 180:
        raise CarlaEpeError(f"field of view must be in (0, 180) degrees, got {fov_deg}")
    f = width / (2.0 * math.tan(math.radians(fov_deg) / 2.0))
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def decode_carla_depth(rgb: np.ndarray) -> np.ndarray:
    """CARLA's 24-bit depth image to metres.

    Args:
        rgb: (H, W, 3) uint8 in **RGB** order.
    Returns:
        (H, W) float32 metres in [0, 1000].
    """
    rgb = rgb.astype(np.float64)
    code = rgb[..., 0] + rgb[..., 1] * 256.0 + rgb[..., 2] * 65536.0
    return (code / (256.0 ** 3 - 1) * CARLA_FAR_M).astype(np.float32)


def _natural_key(name: str) -> list:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def list_sequences(src: str | os.PathLike, rgb_dir: str = "rgb") -> dict[str, Path]:
    """Sequence name -> its folder (holding ``rgb_dir``), sorted by name."""
    src = Path(src)
    if not src.is_dir():
        raise CarlaEpeError(f"CARLA-EPE folder not found: {src}")
    if (src / rgb_dir).is_dir():
        return {"main": src}
    found = {p.name: p for p in sorted(src.iterdir(), key=lambda p: _natural_key(p.name)) if (p / rgb_dir).is_dir()}
    if not found:
        raise CarlaEpeError(f"{src}: no <sequence>/{rgb_dir}/ folder (nor {rgb_dir}/ itself) found")
    return found


def list_frames(seq_dir: str | os.PathLike, rgb_dir: str = "rgb") -> list[str]:
    """Frame names (file stems) of a sequence in time order."""
    folder = Path(seq_dir) / rgb_dir
    names = [p.stem for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES]
    if len(set(names)) != len(names):
        raise CarlaEpeError(f"{folder}: two images share a name with different extensions")
    if not names:
        raise CarlaEpeError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return sorted(names, key=_natural_key)


def image_path(seq_dir: str | os.PathLike, frame: str, rgb_dir: str = "rgb") -> Path:
    for suffix in IMAGE_SUFFIXES:
        path = Path(seq_dir) / rgb_dir / f"{frame}{suffix}"
        if path.is_file():
            return path
    raise CarlaEpeError(f"missing image: {Path(seq_dir) / rgb_dir / frame}.png")


def read_image(path: str | os.PathLike) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise CarlaEpeError(f"corrupt or unreadable image: {path}")
    if image.ndim != 3 or image.dtype != np.uint8:
        raise CarlaEpeError(f"{path}: expected 8-bit colour, got {image.dtype} {image.shape}")
    return cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2RGB)


def check_depth_files(seq_dir: str | os.PathLike, frames: list[str], depth_dir: str = "depth") -> None:
    """Raise when the depth folder holds files for frames without an image (the counts of
    images and depth maps disagree: probably two folders that do not belong together)."""
    folder = Path(seq_dir) / depth_dir
    if not folder.is_dir():
        raise CarlaEpeError(f"missing depth folder: {folder}")
    known = set(frames)
    extra = sorted({p.stem for p in folder.iterdir() if p.suffix in (".npy", ".png")} - known, key=_natural_key)
    if extra:
        raise CarlaEpeError(
            f"{folder}: {len(extra)} depth files have no image in {Path(seq_dir).name}/ (first: {extra[0]}); "
            f"images and depth maps must pair by name"
        )


def depth_path(seq_dir: str | os.PathLike, frame: str, depth_dir: str = "depth", fmt: str = "auto") -> Path:
    """The depth file of ``frame`` for ``fmt`` in ``auto|npy|carla_png``."""
    base = Path(seq_dir) / depth_dir
    suffixes = {"npy": (".npy",), "carla_png": (".png",), "auto": (".npy", ".png")}[fmt]
    for suffix in suffixes:
        if (base / f"{frame}{suffix}").is_file():
            return base / f"{frame}{suffix}"
    raise CarlaEpeError(f"missing depth for frame {frame}: none of {', '.join(str(base / (frame + s)) for s in suffixes)}")


def read_depth(path: str | os.PathLike) -> np.ndarray:
    """(H, W) float32 metres from a ``.npy`` (metres) or a CARLA 24-bit ``.png``.

    Raises:
        CarlaEpeError: naming the file, for a lossy grayscale depth PNG, values that are not
            metres (max above 1000: millimetres or centimetres; max at most 1: normalised),
            negative or non-finite values.
    """
    path = Path(path)
    if path.suffix == ".npy":
        try:
            depth = np.squeeze(np.load(path, allow_pickle=False))
        except (ValueError, OSError) as exc:
            raise CarlaEpeError(f"corrupt or unreadable depth: {path} ({exc})") from exc
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
            raise CarlaEpeError(f"{path}: expected (H, W) float metres, got {depth.dtype} {depth.shape}")
    else:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise CarlaEpeError(f"corrupt or unreadable depth: {path}")
        if raw.ndim == 2:
            raise CarlaEpeError(
                f"{path}: single-channel depth PNG (CARLA's logarithmic/grayscale converter is lossy); "
                f"save the raw 24-bit depth (ColorConverter.Raw) or metres as .npy"
            )
        if raw.dtype != np.uint8:
            raise CarlaEpeError(f"{path}: expected CARLA's 8-bit 3-channel depth encoding, got {raw.dtype}")
        depth = decode_carla_depth(cv2.cvtColor(raw[..., :3], cv2.COLOR_BGR2RGB))
    if not np.all(np.isfinite(depth)) or depth.min() < 0:
        raise CarlaEpeError(f"{path}: depth has negative or non-finite values")
    top = float(depth.max())
    if top > CARLA_FAR_M * 1.001:
        raise CarlaEpeError(f"{path}: max depth {top:g} > {CARLA_FAR_M:g} (CARLA's far plane): not metres?")
    if top <= 1.0:
        raise CarlaEpeError(f"{path}: max depth {top:g} <= 1: probably CARLA's normalised depth; multiply by 1000 for metres")
    return depth.astype(np.float32)

"""Classical night-image enhancement: global HE, CLAHE, RNW's mapping-consistent HE (MCIE)
and non-local-means denoising.

All functions take and return (H, W, 3) uint8 RGB numpy images unless noted;
:func:`mcie_torch` works on float tensors inside training.

Choices:

* HE and CLAHE equalise the *luma* (Y of OpenCV's YCrCb) by default and keep the chroma, so
  colours do not shift; ``mode="rgb"`` equalises each channel on its own instead (what RNW's
  MCIE does, with clipping).
* CLAHE is OpenCV's ``createCLAHE(clipLimit, tileGridSize)``. scikit-image's
  ``equalize_adapthist`` is a different algorithm in the details (float output, clip limit
  normalised to [0, 1] instead of a multiple of the mean bin, kernel size instead of a tile
  grid, its own clipping and interpolation), so the two do not give the same image for
  "the same" settings; the project's baseline is OpenCV's (tests/test_enhance_classical.py
  shows they differ).
* MCIE (RNW): per channel, a 256-bin histogram of frame 0, each bin clipped at
  ``clip_ratio * pixels`` (0.004 as released) with the clipped overflow spread evenly over
  all 256 bins, and LUT[v] = round(255 * CDF(v) / pixels). The LUT of frame 0 is applied to
  every frame of the sequence (-1, +1), so the photometric loss compares frames under one
  mapping. On a single image it is a per-channel contrast-limited global HE.
"""
from __future__ import annotations

from typing import Literal, Sequence

import cv2
import numpy as np
import torch

MCIE_CLIP_RATIO = 0.004
BINS = 256


def _check_rgb(image: np.ndarray, name: str) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"{name}: expected an (H, W, 3) uint8 RGB image, got {image.shape} {image.dtype}")
    return image


def _on_luma(rgb: np.ndarray, fn) -> np.ndarray:
    ycc = cv2.cvtColor(rgb, cv2.COLOR_RGB2YCrCb)
    ycc[..., 0] = fn(np.ascontiguousarray(ycc[..., 0]))
    return cv2.cvtColor(ycc, cv2.COLOR_YCrCb2RGB)


def _on_channels(rgb: np.ndarray, fn) -> np.ndarray:
    return np.stack([fn(np.ascontiguousarray(rgb[..., c])) for c in range(3)], axis=-1)


def equalize_hist(rgb: np.ndarray, mode: Literal["luma", "rgb"] = "luma") -> np.ndarray:
    """Global histogram equalisation (OpenCV ``equalizeHist``).

    Args:
        rgb: (H, W, 3) uint8 RGB.
        mode: "luma" equalises Y of YCrCb (chroma kept); "rgb" each channel separately.

    Returns:
        (H, W, 3) uint8 RGB.
    """
    rgb = _check_rgb(rgb, "equalize_hist")
    if mode == "luma":
        return _on_luma(rgb, cv2.equalizeHist)
    if mode == "rgb":
        return _on_channels(rgb, cv2.equalizeHist)
    raise ValueError(f"equalize_hist: mode {mode!r} is not one of ['luma', 'rgb']")


def clahe(
    rgb: np.ndarray, clip_limit: float = 2.0, grid: int = 8, mode: Literal["luma", "rgb"] = "luma"
) -> np.ndarray:
    """Contrast-limited adaptive HE (OpenCV ``createCLAHE``; see the module docstring for how
    it differs from scikit-image's ``equalize_adapthist``).

    Args:
        rgb: (H, W, 3) uint8 RGB.
        clip_limit: OpenCV clip limit, a multiple of the mean bin height per tile (> 0).
        grid: tiles per side (``tileGridSize = (grid, grid)``, >= 1).
        mode: "luma" (Y of YCrCb) or "rgb" (per channel).

    Returns:
        (H, W, 3) uint8 RGB.
    """
    rgb = _check_rgb(rgb, "clahe")
    if not clip_limit > 0 or grid < 1:
        raise ValueError(f"clahe: clip_limit must be > 0 and grid >= 1, got {clip_limit}, {grid}")
    op = cv2.createCLAHE(clipLimit=float(clip_limit), tileGridSize=(int(grid), int(grid)))
    if mode == "luma":
        return _on_luma(rgb, op.apply)
    if mode == "rgb":
        return _on_channels(rgb, op.apply)
    raise ValueError(f"clahe: mode {mode!r} is not one of ['luma', 'rgb']")


def clip_histogram(hist: np.ndarray, limit: float | np.ndarray) -> np.ndarray:
    """Clip every bin at ``limit`` and spread the clipped overflow evenly over all bins.

    Args:
        hist: (..., bins) counts.
        limit: the clip level in counts (> 0): a number, or (..., 1) per histogram.

    Returns:
        (..., bins) float64 with the same sums as ``hist``; each bin is at most
        ``limit + overflow / bins``.
    """
    limit = np.asarray(limit, dtype=np.float64)
    if np.any(~(limit > 0)):
        raise ValueError(f"clip_histogram: limit must be > 0, got {limit}")
    hist = np.asarray(hist, dtype=np.float64)
    clipped = np.minimum(hist, limit)
    overflow = (hist - clipped).sum(axis=-1, keepdims=True)
    return clipped + overflow / hist.shape[-1]


def lut_from_histogram(hist: np.ndarray, clip_ratio: float = MCIE_CLIP_RATIO) -> np.ndarray:
    """MCIE look-up tables from per-channel histograms.

    Args:
        hist: (..., 256) counts of one image's channel(s).
        clip_ratio: clip level as a share of the pixel count (0.004 as released; in (0, 1]).

    Returns:
        (..., 256) uint8 LUTs, non-decreasing, LUT[255] = 255.
    """
    if not 0 < clip_ratio <= 1:
        raise ValueError(f"mcie: clip_ratio must be in (0, 1], got {clip_ratio}")
    hist = np.asarray(hist, dtype=np.float64)
    if hist.shape[-1] != BINS:
        raise ValueError(f"mcie: histograms need {BINS} bins, got {hist.shape[-1]}")
    pixels = hist.sum(axis=-1, keepdims=True)
    if np.any(pixels <= 0):
        raise ValueError("mcie: a histogram is empty")
    cdf = np.cumsum(clip_histogram(hist, clip_ratio * pixels), axis=-1)
    return np.clip(np.round(255.0 * cdf / pixels), 0, 255).astype(np.uint8)


def mcie_lut(frame0: np.ndarray, clip_ratio: float = MCIE_CLIP_RATIO) -> np.ndarray:
    """Per-channel MCIE LUTs of a reference frame.

    Args:
        frame0: (H, W, 3) uint8 RGB, the target frame (frame id 0).
        clip_ratio: see :func:`lut_from_histogram`.

    Returns:
        (3, 256) uint8, row c maps channel c.
    """
    frame0 = _check_rgb(frame0, "mcie_lut")
    hist = np.stack([np.bincount(frame0[..., c].reshape(-1), minlength=BINS) for c in range(3)])
    return lut_from_histogram(hist, clip_ratio)


def apply_lut(rgb: np.ndarray, lut: np.ndarray) -> np.ndarray:
    """Map channel c of ``rgb`` ((H, W, 3) uint8) through ``lut[c]`` ((3, 256) uint8)."""
    rgb = _check_rgb(rgb, "apply_lut")
    lut = np.asarray(lut)
    if lut.shape != (3, BINS):
        raise ValueError(f"apply_lut: lut must be (3, {BINS}), got {lut.shape}")
    return np.stack([lut[c][rgb[..., c]] for c in range(3)], axis=-1).astype(np.uint8)


def mcie(frames: Sequence[np.ndarray], clip_ratio: float = MCIE_CLIP_RATIO) -> list[np.ndarray]:
    """Mapping-consistent HE: the LUT of ``frames[0]`` applied to every frame.

    Args:
        frames: (H, W, 3) uint8 RGB images, ``frames[0]`` the target (frame id 0), then the
            sources (-1, +1) in any order.
        clip_ratio: see :func:`lut_from_histogram`.

    Returns:
        list of (H, W, 3) uint8 RGB, in the order given.
    """
    if len(frames) == 0:
        raise ValueError("mcie: no frames given")
    lut = mcie_lut(frames[0], clip_ratio)
    return [apply_lut(f, lut) for f in frames]


def mcie_torch(frames: torch.Tensor, clip_ratio: float = MCIE_CLIP_RATIO) -> torch.Tensor:
    """MCIE on a batch of frame stacks, for use inside training (not differentiable).

    Values are quantised to 0..255 (round(255 x)) first, so for inputs that are k / 255 the
    result equals :func:`mcie` exactly.

    Args:
        frames: (B, F, 3, H, W) float in [0, 1], RGB; index 0 along F is the target frame
            whose per-channel LUT maps all F frames of that batch element.
        clip_ratio: see :func:`lut_from_histogram`.

    Returns:
        (B, F, 3, H, W) float32 in [0, 1], values k / 255, on ``frames.device``.
    """
    if frames.ndim != 5 or frames.shape[2] != 3:
        raise ValueError(f"mcie_torch: expected (B, F, 3, H, W), got {tuple(frames.shape)}")
    b = frames.shape[0]
    with torch.no_grad():
        q = (frames.detach().clamp(0, 1) * 255.0).round().long()
        ref = q[:, 0].reshape(b, 3, -1)
        offset = (torch.arange(b * 3, device=q.device) * BINS).view(b, 3, 1)
        hist = torch.bincount((ref + offset).reshape(-1), minlength=b * 3 * BINS).view(b, 3, BINS)
        # The LUT arithmetic is shared with the numpy version (a few hundred numbers per image).
        lut = torch.from_numpy(lut_from_histogram(hist.cpu().numpy(), clip_ratio)).to(q.device).long()
        lut_flat = lut.view(-1)
        idx = q + (torch.arange(b * 3, device=q.device) * BINS).view(b, 1, 3, 1, 1)
        return lut_flat[idx].to(torch.float32) / 255.0


def denoise_nlm(
    rgb: np.ndarray,
    strength: float = 10.0,
    color_strength: float | None = None,
    template_window: int = 7,
    search_window: int = 21,
) -> np.ndarray:
    """Non-local-means denoising (OpenCV ``fastNlMeansDenoisingColored``).

    Args:
        rgb: (H, W, 3) uint8 RGB.
        strength: filter strength ``h`` for the luminance (larger removes more noise and
            more detail; OpenCV's usual 3..15).
        color_strength: ``hColor`` for the chroma; None = ``strength``.
        template_window: patch size in pixels (odd).
        search_window: search area in pixels (odd).

    Returns:
        (H, W, 3) uint8 RGB.
    """
    rgb = _check_rgb(rgb, "denoise_nlm")
    if strength < 0:
        raise ValueError(f"denoise_nlm: strength must be >= 0, got {strength}")
    hc = strength if color_strength is None else color_strength
    # OpenCV converts to CIELAB assuming BGR order: hand it BGR so L, a, b are the real ones.
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    out = cv2.fastNlMeansDenoisingColored(bgr, None, float(strength), float(hc), int(template_window), int(search_window))
    return cv2.cvtColor(out, cv2.COLOR_BGR2RGB)

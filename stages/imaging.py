"""Small image helpers on the ground floor of the package: luma / grayscale, the exposure-region
codes and their labelling from intensity, and a shared random crop.

Every package may import this module and it imports none of them (only :mod:`stages.config`
for its error type), so datasets, the SynthNight renderer, the enhancers, the evaluation and
the methods agree on one definition of "grayscale" and "under-exposed" without importing each
other (kornia keeps its colour helpers in ``kornia.color`` for the same reason).

Conventions: images are RGB. NumPy images are (H, W, 3), uint8 0..255 or float in [0, 1];
tensors are float in [0, 1] with channels at dim -3.

Luma is Rec. 601 (ITU-R BT.601): ``0.299 R + 0.587 G + 0.114 B``, what OpenCV's RGB2GRAY and
kornia's ``rgb_to_grayscale`` compute. Two tensor forms exist because they round differently
in the last bit and trained checkpoints depend on each: :func:`luma` (a weighted channel sum;
the triplet dataset's "gray" layer and the evaluation's frame batches) and :func:`to_gray`
(kornia's; what the SIE, M_h and the denoiser statistics read).

Exposure regions (the ``regions`` layer of :mod:`stages.datasets.schema`): 0 normal,
1 under-, 2 over-exposed. For datasets without labels (nuScenes, RobotCar) they come from
thresholds on the luminance of the *input* (unenhanced) frame:

* under-exposed: luminance < ``under_max`` = 0.05 (about 13/255). Below this the night frames
  of docs/synthnight.md are dominated by sensor noise (noise std 0.01-0.02), so the texture a
  depth net could use is mostly gone. 61 % of a dark nuScenes frame is below it, 5-15 % of a
  RobotCar frame.
* over-exposed: luminance > ``over_min`` = 0.90 (about 230/255): within a few codes of
  saturation, where head-lights, lamps and their glare clip and detail is lost.
* normal: everything else.

The same thresholds serve the ``baselines`` stage's exposure statistics and the evaluation's
per-region errors, so "under-exposed" means one thing across the project.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import kornia
import numpy as np
import torch
from torch import Tensor

from stages.config import ConfigError

LUMA_WEIGHTS = (0.299, 0.587, 0.114)

REGION_NORMAL, REGION_UNDER, REGION_OVER = 0, 1, 2
REGION_NAMES = {REGION_NORMAL: "normal", REGION_UNDER: "under", REGION_OVER: "over"}


# ----------------------------------------------------------------------------- grayscale


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec. 601 luma of a NumPy RGB image.

    Args:
        rgb: (H, W, 3) uint8 (0..255) or float in [0, 1], RGB order.

    Returns:
        (H, W) float64 in [0, 1].
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"luminance: expected an (H, W, 3) RGB image, got shape {rgb.shape}")
    x = rgb.astype(np.float64)
    if rgb.dtype == np.uint8:
        x /= 255.0
    return x @ np.asarray(LUMA_WEIGHTS, dtype=np.float64)


def luma(color: Tensor) -> Tensor:
    """Rec. 601 luma as the weighted sum of the channels at dim -3.

    Args:
        color: (..., 3, H, W) RGB in [0, 1], any float dtype.

    Returns:
        (..., 1, H, W) in [0, 1], the dtype of ``color``.
    """
    if color.ndim < 3 or color.shape[-3] != 3:
        raise ValueError(f"luma: expected RGB channels at dim -3, got shape {tuple(color.shape)}")
    w = torch.tensor(LUMA_WEIGHTS, dtype=color.dtype, device=color.device).view(3, 1, 1)
    return (color * w).sum(dim=-3, keepdim=True)


def to_gray(rgb: Tensor) -> Tensor:
    """Rec. 601 luma of an RGB batch with kornia (the SIE's input).

    Args:
        rgb: (B, 3, H, W) in [0, 1], RGB order.

    Returns:
        (B, 1, H, W) in [0, 1]: 0.299 R + 0.587 G + 0.114 B.
    """
    if rgb.ndim != 4 or rgb.shape[1] != 3:
        raise ValueError(f"to_gray: expected an RGB batch (B, 3, H, W), got shape {tuple(rgb.shape)}")
    return kornia.color.rgb_to_grayscale(rgb)


# ----------------------------------------------------------------------------- exposure regions


@dataclass(frozen=True)
class RegionThresholds:
    """Luminance thresholds in [0, 1] for :func:`regions_from_intensity`."""

    under_max: float = field(
        default=0.05, metadata={"min": 0.0, "max": 1.0, "help": "luminance below this is under-exposed"}
    )
    over_min: float = field(
        default=0.90, metadata={"min": 0.0, "max": 1.0, "help": "luminance above this is over-exposed"}
    )

    def validate(self, section: str) -> None:
        if not self.under_max < self.over_min:
            raise ConfigError(
                f"{section}: under_max ({self.under_max}) must be below over_min ({self.over_min})"
            )


def regions_from_intensity(rgb: np.ndarray, thresholds: RegionThresholds = RegionThresholds()) -> np.ndarray:
    """Label each pixel by thresholding the luminance of ``rgb``.

    Args:
        rgb: (H, W, 3) uint8 or float [0, 1] RGB, the input (unenhanced) frame.
        thresholds: see :class:`RegionThresholds`.

    Returns:
        (H, W) uint8: 0 normal, 1 under-exposed (luma < under_max), 2 over-exposed
        (luma > over_min).
    """
    thresholds.validate("regions")
    y = luminance(rgb)
    out = np.full(y.shape, REGION_NORMAL, dtype=np.uint8)
    out[y < thresholds.under_max] = REGION_UNDER
    out[y > thresholds.over_min] = REGION_OVER
    return out


def exposure_shares(rgb: np.ndarray, thresholds: RegionThresholds = RegionThresholds()) -> dict:
    """Share of pixels in each exposure region of ``rgb`` ((H, W, 3), uint8 or [0, 1]).

    Returns:
        {"under": float, "over": float, "normal": float}, shares in [0, 1] summing to 1.
    """
    labels = regions_from_intensity(rgb, thresholds)
    n = labels.size
    return {name: float((labels == code).sum()) / n for code, name in REGION_NAMES.items()}


# ----------------------------------------------------------------------------- crops


def random_crop(size: int, *images: Tensor) -> tuple[Tensor, ...]:
    """The same random ``size`` x ``size`` window of every image (..., H, W); a side shorter
    than ``size`` is kept whole, and ``size`` = 0 returns the images unchanged. Draws from
    torch's global generator (seeded by the training engine)."""
    if not size:
        return images
    h, w = images[0].shape[-2:]
    if any(im.shape[-2:] != (h, w) for im in images):
        raise ValueError(f"random_crop: images differ in size: {[tuple(im.shape) for im in images]}")
    ch, cw = min(size, h), min(size, w)
    top = int(torch.randint(0, h - ch + 1, ()).item())
    left = int(torch.randint(0, w - cw + 1, ()).item())
    return tuple(im[..., top : top + ch, left : left + cw] for im in images)

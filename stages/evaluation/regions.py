"""Exposure regions: which pixels of a night frame are normal, under- or over-exposed.

Datasets that know (SynthNight) store a ``regions`` layer (0 normal, 1 under-, 2 over-exposed,
see :mod:`stages.datasets.schema`). For datasets without labels (nuScenes, RobotCar) the
regions come from intensity thresholds on the luminance of the *input* (unenhanced) frame:

* under-exposed: luminance < ``under_max`` = 0.05 (about 13/255). Below this the night
  frames of SYNTHNIGHT.md are dominated by sensor noise (noise std 0.01-0.02), so the
  texture a depth net could use is mostly gone. 61 % of a dark nuScenes frame is below it,
  5-15 % of a RobotCar frame.
* over-exposed: luminance > ``over_min`` = 0.90 (about 230/255): within a few codes of
  saturation, where head-lights, lamps and their glare clip and detail is lost.
* normal: everything else.

Luminance is Rec. 601 luma ``0.299 R + 0.587 G + 0.114 B`` (what OpenCV's RGB2GRAY and
kornia's ``rgb_to_grayscale`` compute), on values in [0, 1].

The same thresholds serve the ``baselines`` stage's exposure statistics, so "under-exposed"
means one thing across the project.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stages.config import ConfigError
from stages.datasets.schema import REGION_NORMAL, REGION_OVER, REGION_UNDER

REGION_NAMES = {REGION_NORMAL: "normal", REGION_UNDER: "under", REGION_OVER: "over"}
LUMA_WEIGHTS = (0.299, 0.587, 0.114)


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


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec. 601 luma of an RGB image.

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

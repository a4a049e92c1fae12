"""Grayscale statistics of night frames, and the ranges measured on real night frames.

:func:`image_statistics` computes, for a grayscale image in [0, 1]: the median, 5th and 95th
percentiles, the shares of pixels below 0.05 / 0.10 and above 0.90 / 0.98, and ``noise``:
the robust standard deviation (1.4826 x median absolute deviation) of the image minus its
5 x 5 Gaussian blur (sigma 1), a measure of pixel-level noise that ignores smooth structure.

``REAL_NIGHT_FRAMES`` holds the values measured on six real frames (three nuScenes, three
RobotCar; docs/synthnight.md), and ``REAL_NIGHT_REFERENCE`` the per-look
range [min, max] over those frames. :func:`check_against_reference` tells whether a set of
statistics lies inside a look's range widened by a margin (a third of the range's width, at
least ``MIN_MARGIN[stat]``): three frames per look only hint at the spread of real footage,
so a strict min/max would reject frames as realistic as the measured ones.
"""
from __future__ import annotations

import cv2
import numpy as np

DEFINITION = ("Grayscale = Rec. 601 luma in [0, 1]; median, p5, p95 = percentiles; share_lt_x / share_gt_x = "
              "share of pixels below / above x; noise = 1.4826 x median absolute deviation of the image "
              "minus its 5x5 Gaussian blur (sigma 1).")
STATS = ("median", "p5", "p95", "share_lt_0.05", "share_lt_0.10", "share_gt_0.90", "share_gt_0.98", "noise")

# per frame: median, p5, p95, <0.05, <0.10, >0.90, >0.98, noise (docs/synthnight.md)
_ROWS = {
    "nuscenes": {
        "night A (768x384)": (0.039, 0.012, 0.416, 0.61, 0.82, 0.000, 0.0001, 0.013),
        "night B (768x384)": (0.102, 0.024, 0.510, 0.23, 0.49, 0.003, 0.0020, 0.019),
        "night C (1600x900)": (0.118, 0.020, 0.373, 0.21, 0.44, 0.007, 0.0060, 0.013),
    },
    "robotcar": {
        "night A (576x320)": (0.353, 0.051, 0.867, 0.05, 0.19, 0.044, 0.0195, 0.010),
        "night B (576x320)": (0.224, 0.020, 0.945, 0.15, 0.27, 0.087, 0.0237, 0.010),
        "night C (1280x960)": (0.298, 0.024, 0.980, 0.13, 0.22, 0.081, 0.0500, 0.004),
    },
}

REAL_NIGHT_FRAMES: dict[str, dict[str, dict[str, float]]] = {
    look: {frame: dict(zip(STATS, values)) for frame, values in rows.items()} for look, rows in _ROWS.items()
}

REAL_NIGHT_REFERENCE: dict[str, dict[str, tuple[float, float]]] = {
    look: {
        stat: (min(f[stat] for f in frames.values()), max(f[stat] for f in frames.values())) for stat in STATS
    }
    for look, frames in REAL_NIGHT_FRAMES.items()
}

# smallest margin per statistic, in the statistic's own units
MIN_MARGIN = {"median": 0.02, "p5": 0.008, "p95": 0.04, "share_lt_0.05": 0.04, "share_lt_0.10": 0.04,
              "share_gt_0.90": 0.004, "share_gt_0.98": 0.003, "noise": 0.003}
REL_MARGIN = 1.0 / 3.0


def image_statistics(gray01: np.ndarray) -> dict:
    """Grayscale statistics of one image.

    Args:
        gray01: (H, W) grayscale in [0, 1] (float) or uint8 (divided by 255).

    Returns:
        dict with the keys of ``STATS`` (floats).

    Example:
        >>> s = image_statistics(np.full((8, 8), 0.5))
        >>> s["median"], s["share_lt_0.05"], s["noise"]
        (0.5, 0.0, 0.0)
    """
    g = np.asarray(gray01)
    if g.ndim != 2:
        raise ValueError(f"image_statistics: expected an (H, W) grayscale image, got shape {g.shape}")
    g = g.astype(np.float64) / 255.0 if g.dtype == np.uint8 else g.astype(np.float64)
    p5, med, p95 = np.percentile(g, [5, 50, 95])
    residual = g - cv2.GaussianBlur(g, (5, 5), 1.0)
    mad = np.median(np.abs(residual - np.median(residual)))
    return {
        "median": float(med),
        "p5": float(p5),
        "p95": float(p95),
        "share_lt_0.05": float((g < 0.05).mean()),
        "share_lt_0.10": float((g < 0.10).mean()),
        "share_gt_0.90": float((g > 0.90).mean()),
        "share_gt_0.98": float((g > 0.98).mean()),
        "noise": float(1.4826 * mad),
    }


def reference_bounds(look: str) -> dict[str, tuple[float, float]]:
    """Per statistic, the accepted [low, high] for ``look``: the real range widened by the
    margin (see the module docstring); shares and percentiles are kept within [0, 1]."""
    if look not in REAL_NIGHT_REFERENCE:
        raise KeyError(f"unknown night look {look!r}; known: {sorted(REAL_NIGHT_REFERENCE)}")
    out = {}
    for stat, (lo, hi) in REAL_NIGHT_REFERENCE[look].items():
        m = max(REL_MARGIN * (hi - lo), MIN_MARGIN[stat])
        out[stat] = (max(0.0, lo - m), min(1.0, hi + m))
    return out


def check_against_reference(stats: dict, look: str) -> dict[str, bool]:
    """For each statistic in ``stats``, whether it lies within :func:`reference_bounds`."""
    bounds = reference_bounds(look)
    return {k: bool(bounds[k][0] <= stats[k] <= bounds[k][1]) for k in STATS}


def summarise(per_frame: list[dict]) -> dict:
    """Median over frames of each statistic (the figure compared with the real ranges)."""
    return {k: float(np.median([s[k] for s in per_frame])) for k in STATS} if per_frame else {}

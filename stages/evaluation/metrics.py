"""Depth metrics and the evaluation protocol as named parameters (:class:`DepthProtocol`);
:mod:`stages.evaluation.scoring` runs it over a split.

The protocol (docs/method.md section 5, as released by RNW / STEPS, itself Monodepth2's):

1. the predicted depth (h, w) is resized to the GT size (H, W) (``resize``: "nearest" as
   released, or "bilinear");
2. valid pixels: ``min_depth_m < gt < cap_m`` (strict on both sides; GT 0 = unknown is thus
   never valid), and inside ``crop`` when one is given;
3. per-image median scaling (``median_scaling``): pred *= median(gt[valid]) / median(pred[valid]);
4. the (scaled) prediction is clipped to [min_depth_m, cap_m] (``clip``);
5. the 7 standard metrics on the valid pixels; a dataset figure is the mean of the
   per-image figures (not a pixel-pooled figure).

Per-region figures (RMSE and abs_rel within the normal / under- / over-exposed pixels of an
image) use the same valid mask, the same median scale and the same clipping as the whole
image; a region with fewer than ``region_min_pixels`` valid pixels in an image is skipped for
that image, and the dataset figure of a region is the mean over the images that have it.

Two named protocols (``name``): "steps" (the default above, as released by RNW / STEPS) and
"md4all" (md4all's: valid 0.1 < gt < 80 m on nuScenes, 50 m on RobotCar, the metrics reported
both with and without median scaling: ``unscaled``). Numbers of one cannot be set beside the
other's.

All arithmetic is float64 numpy. Depths are metres.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal, Mapping, Sequence

import cv2
import numpy as np

from stages.config import ConfigError, InputError
from stages.imaging import REGION_NAMES

METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
# Garg / Eigen crop of KITTI, in the (top, bottom, left, right) fractions used by Monodepth2;
# listed for users of KITTI-shaped data, not used by default.
GARG_CROP = (0.40810811, 0.99189189, 0.03594771, 0.96405229)
PROTOCOL_NAMES = ("steps", "md4all")
#: md4all's depth caps, metres, by dataset source (the ``source`` of its sequences' meta.json)
MD4ALL_CAP_M = {"nuscenes": 80.0, "robotcar": 50.0}
MD4ALL_MIN_DEPTH_M = 0.1


class EvaluationError(InputError, ValueError):
    """An image cannot be scored (no valid GT pixels, a bad prediction); the message names it."""


@dataclass(frozen=True)
class DepthProtocol:
    """How a predicted depth map is compared with GT. Every metrics file records it."""

    cap_m: float = field(
        default=40.0,
        metadata={"gt": 0, "help": "GT depth cap, metres (40 CARLA-EPE / SynthNight, 60 nuScenes and RobotCar)"},
    )
    min_depth_m: float = field(
        default=1e-5, metadata={"min": 0, "help": "valid GT is min_depth_m < gt < cap_m; also the lower clip"}
    )
    median_scaling: bool = field(default=True, metadata={"help": "per-image median scaling of the prediction"})
    resize: Literal["nearest", "bilinear"] = field(
        default="nearest", metadata={"help": "how the prediction is resized to the GT size (nearest as released)"}
    )
    crop: tuple[float, float, float, float] | None = field(
        default=None, metadata={"min": 0.0, "max": 1.0, "help": "(top, bottom, left, right) fractions of GT size, or null"}
    )
    clip: bool = field(default=True, metadata={"help": "clip the scaled prediction to [min_depth_m, cap_m]"})
    region_min_pixels: int = field(
        default=1, metadata={"min": 1, "help": "fewest valid pixels for a region to be scored in an image"}
    )
    name: Literal["steps", "md4all"] = field(default="steps", metadata={"help": "which family's protocol this is"})
    unscaled: bool = field(
        default=False, metadata={"help": "also score without median scaling (result key 'unscaled'; md4all reports both)"}
    )

    def validate(self, section: str) -> None:
        if not self.min_depth_m < self.cap_m:
            raise ConfigError(f"{section}: min_depth_m ({self.min_depth_m}) must be below cap_m ({self.cap_m})")
        if self.crop is not None:
            top, bottom, left, right = self.crop
            if not (0.0 <= top < bottom <= 1.0 and 0.0 <= left < right <= 1.0):
                raise ConfigError(
                    f"{section}.crop: {list(self.crop)} must be (top, bottom, left, right) fractions with "
                    "0 <= top < bottom <= 1 and 0 <= left < right <= 1"
                )

    def record(self) -> dict:
        """Plain-data view for metrics files."""
        return {
            "cap_m": self.cap_m,
            "min_depth_m": self.min_depth_m,
            "median_scaling": self.median_scaling,
            "resize": self.resize,
            "crop": None if self.crop is None else list(self.crop),
            "clip": self.clip,
            "region_min_pixels": self.region_min_pixels,
            # the default protocol's record is left as it always was
            **({"name": self.name} if self.name != "steps" else {}),
            **({"unscaled": True} if self.unscaled else {}),
        }


def depth_metrics(gt: np.ndarray, pred: np.ndarray) -> dict:
    """The 7 standard metrics on matching 1-D arrays of valid pixels.

    Args:
        gt: (N,) GT depth, metres, all > 0.
        pred: (N,) predicted depth, metres, all > 0.

    Returns:
        dict with abs_rel = mean(|gt - pred| / gt), sq_rel = mean((gt - pred)^2 / gt),
        rmse = sqrt(mean((gt - pred)^2)), rmse_log = sqrt(mean((ln gt - ln pred)^2)) and
        a_k = share of pixels with max(gt / pred, pred / gt) < 1.25^k, k = 1, 2, 3.
    """
    gt = np.asarray(gt, dtype=np.float64).reshape(-1)
    pred = np.asarray(pred, dtype=np.float64).reshape(-1)
    if gt.shape != pred.shape:
        raise ValueError(f"depth_metrics: gt {gt.shape} and pred {pred.shape} differ in size")
    if gt.size == 0:
        raise EvaluationError("depth_metrics: no pixels to score")
    if not (np.all(gt > 0) and np.all(pred > 0)):
        raise EvaluationError("depth_metrics: gt and pred must be positive")
    ratio = np.maximum(gt / pred, pred / gt)
    diff = gt - pred
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt)),
        "sq_rel": float(np.mean(diff**2 / gt)),
        "rmse": float(np.sqrt(np.mean(diff**2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(ratio < 1.25)),
        "a2": float(np.mean(ratio < 1.25**2)),
        "a3": float(np.mean(ratio < 1.25**3)),
    }


def resize_prediction(pred: np.ndarray, size: tuple[int, int], mode: str) -> np.ndarray:
    """Resize a depth map to ``size`` = (H, W).

    "nearest" is OpenCV INTER_NEAREST (source index floor(dst * src / dst_size), the
    release's choice); "bilinear" is OpenCV INTER_LINEAR with pixel-centre alignment.
    """
    pred = np.asarray(pred, dtype=np.float64)
    if pred.ndim != 2:
        raise ValueError(f"resize_prediction: expected an (h, w) depth map, got shape {pred.shape}")
    if pred.shape == tuple(size):
        return pred.copy()
    flags = {"nearest": cv2.INTER_NEAREST, "bilinear": cv2.INTER_LINEAR}
    if mode not in flags:
        raise ValueError(f"resize_prediction: mode {mode!r} is not one of {sorted(flags)}")
    return cv2.resize(pred, (int(size[1]), int(size[0])), interpolation=flags[mode])


def valid_mask(gt: np.ndarray, protocol: DepthProtocol) -> np.ndarray:
    """(H, W) bool: min_depth_m < gt < cap_m, and inside the crop.

    The crop's pixel bounds are int(top * H) : int(bottom * H), int(left * W) : int(right * W)
    (truncation, as Monodepth2 does).
    """
    gt = np.asarray(gt, dtype=np.float64)
    mask = (gt > protocol.min_depth_m) & (gt < protocol.cap_m)
    if protocol.crop is not None:
        h, w = gt.shape
        top, bottom, left, right = protocol.crop
        box = np.zeros_like(mask)
        box[int(top * h) : int(bottom * h), int(left * w) : int(right * w)] = True
        mask &= box
    return mask


def align_prediction(
    pred: np.ndarray, gt: np.ndarray, protocol: DepthProtocol, name: str = "image"
) -> tuple[np.ndarray, np.ndarray, float]:
    """Steps 1-4 of the protocol: resize, valid mask, median scale, clip.

    Args:
        pred: (h, w) predicted depth, metres.
        gt: (H, W) GT depth, metres, 0 = unknown.
        protocol: the protocol.
        name: the image's name for error messages ("<seq> <frame>").

    Returns:
        (aligned prediction (H, W) float64 metres, valid mask (H, W) bool, scale ratio; the
        ratio is 1.0 without median scaling).

    Raises:
        EvaluationError: naming the image when no GT pixel is valid, or the prediction is not
            finite and positive on the valid pixels.
    """
    gt = np.asarray(gt, dtype=np.float64)
    if gt.ndim != 2:
        raise EvaluationError(f"{name}: GT must be (H, W), got shape {gt.shape}")
    pred = resize_prediction(np.asarray(pred, dtype=np.float64), gt.shape, protocol.resize)
    mask = valid_mask(gt, protocol)
    if not mask.any():
        raise EvaluationError(
            f"{name}: no valid GT pixels ({protocol.min_depth_m} < gt < {protocol.cap_m} m"
            f"{'' if protocol.crop is None else f', crop {list(protocol.crop)}'}); "
            "check the GT layer or the cap"
        )
    p = pred[mask]
    if not np.all(np.isfinite(p)) or not np.all(p > 0):
        bad = int(np.sum(~np.isfinite(p) | ~(p > 0)))
        raise EvaluationError(f"{name}: prediction is not finite and positive at {bad} valid pixels")
    ratio = 1.0
    if protocol.median_scaling:
        ratio = float(np.median(gt[mask]) / np.median(p))
        pred = pred * ratio
    if protocol.clip:
        pred = np.clip(pred, protocol.min_depth_m, protocol.cap_m)
    return pred, mask, ratio


def evaluate_image(
    pred: np.ndarray,
    gt: np.ndarray,
    protocol: DepthProtocol,
    regions: np.ndarray | None = None,
    name: str = "image",
) -> dict:
    """Score one image.

    Args:
        pred: (h, w) predicted depth, metres (any positive scale when median scaling).
        gt: (H, W) GT depth, metres, 0 = unknown.
        protocol: the protocol.
        regions: (H, W) uint8 labels (0 normal, 1 under, 2 over) or None.
        name: the image's name for error messages.

    Returns:
        {"name", the 7 metrics, "ratio": median scale, "n_pixels": valid pixel count,
        "unscaled": the 7 metrics without median scaling (only with ``protocol.unscaled``),
        "regions": {"normal"|"under"|"over": {"rmse", "abs_rel", "n_pixels"}} with only the
        regions that have at least ``region_min_pixels`` valid pixels}.
    """
    aligned, mask, ratio = align_prediction(pred, gt, protocol, name)
    gt = np.asarray(gt, dtype=np.float64)
    out = {"name": name, **depth_metrics(gt[mask], aligned[mask]), "ratio": ratio, "n_pixels": int(mask.sum())}
    if protocol.unscaled:
        raw_pred, _, _ = align_prediction(pred, gt, replace(protocol, median_scaling=False, unscaled=False), name)
        out["unscaled"] = depth_metrics(gt[mask], raw_pred[mask])
    region_out = {}
    if regions is not None:
        regions = np.asarray(regions)
        if regions.shape != gt.shape:
            raise EvaluationError(f"{name}: regions {regions.shape} and GT {gt.shape} differ in size")
        for code, region in REGION_NAMES.items():
            m = mask & (regions == code)
            n = int(m.sum())
            if n < protocol.region_min_pixels:
                continue
            diff = gt[m] - aligned[m]
            region_out[region] = {
                "rmse": float(np.sqrt(np.mean(diff**2))),
                "abs_rel": float(np.mean(np.abs(diff) / gt[m])),
                "n_pixels": n,
            }
    out["regions"] = region_out
    return out


def aggregate(per_image: Sequence[Mapping]) -> dict:
    """Dataset figures from :func:`evaluate_image` results: the mean of each per-image metric,
    the mean / std of the median-scaling ratio, and per region the mean RMSE and abs_rel over
    the images where the region was scored (None when no image has it; never NaN).

    Returns:
        {the 7 metrics, "n_images", "median_ratio_mean", "median_ratio_std",
        "unscaled": the mean of each unscaled metric (when every image has them),
        "regions": {region: {"rmse", "abs_rel", "n_images", "n_pixels"}}}.
    """
    if not per_image:
        raise EvaluationError("aggregate: no images were scored")
    out: dict = {k: float(np.mean([r[k] for r in per_image])) for k in METRIC_NAMES}
    out["n_images"] = len(per_image)
    if all("unscaled" in r for r in per_image):
        out["unscaled"] = {k: float(np.mean([r["unscaled"][k] for r in per_image])) for k in METRIC_NAMES}
    ratios = np.asarray([r["ratio"] for r in per_image], dtype=np.float64)
    out["median_ratio_mean"] = float(ratios.mean())
    out["median_ratio_std"] = float(ratios.std())
    regions = {}
    for region in REGION_NAMES.values():
        rows = [r["regions"][region] for r in per_image if region in r.get("regions", {})]
        regions[region] = {
            "rmse": float(np.mean([x["rmse"] for x in rows])) if rows else None,
            "abs_rel": float(np.mean([x["abs_rel"] for x in rows])) if rows else None,
            "n_images": len(rows),
            "n_pixels": int(sum(x["n_pixels"] for x in rows)),
        }
    out["regions"] = regions
    return out

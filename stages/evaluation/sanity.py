"""Sanity references: predictors scored by the same code as the trained methods, so every
results table shows that the yardstick discriminates.

* :func:`noisy_gt_predictor`: the GT times log-normal noise exp(sigma * N(0, 1)): close to
  perfect (abs_rel about sigma * sqrt(2 / pi) for small sigma).
* :func:`ground_plane_predictor`: the depth of a flat road seen by a level camera at height
  ``camera_height_m``: for a pixel row v below the principal point, z = h * fy / (v - cy);
  at and above the horizon (v <= cy), and wherever z would exceed ``far_m``, the far
  constant ``far_m``. Uses only K, so it is the "knows the road, nothing else" row.
* :func:`constant_predictor`: the same depth everywhere; with median scaling this is the
  GT median per image, the "knows nothing" row.

Each returns a ``predict_fn(batch) -> depth (B, 1, H, W)`` at the batch's colour resolution.
"""
from __future__ import annotations

import zlib
from typing import Callable

import torch

PredictFn = Callable[[dict], torch.Tensor]


def _size(batch: dict) -> tuple[int, int, int]:
    color = batch["color"]
    if color.ndim != 5:
        raise ValueError(f"sanity predictor: batch['color'] must be (B, F, 3, H, W), got {tuple(color.shape)}")
    return color.shape[0], color.shape[-2], color.shape[-1]


def constant_predictor(depth_m: float = 10.0) -> PredictFn:
    """Predict ``depth_m`` metres at every pixel."""
    if not depth_m > 0:
        raise ValueError(f"constant_predictor: depth_m must be > 0, got {depth_m}")

    def predict(batch: dict) -> torch.Tensor:
        b, h, w = _size(batch)
        return torch.full((b, 1, h, w), float(depth_m))

    return predict


def ground_plane_depth(K: torch.Tensor, height: int, width: int, camera_height_m: float, far_m: float) -> torch.Tensor:
    """Depth (z) of the road plane y = camera_height_m seen by a level camera.

    Args:
        K: (B, 3, 3) intrinsics in pixels for an image of (height, width).
        height, width: image size in pixels.
        camera_height_m: camera height above the road, metres (> 0).
        far_m: depth used above the horizon and the upper bound everywhere, metres.

    Returns:
        (B, 1, height, width) depth in metres, in (0, far_m].
    """
    if not camera_height_m > 0 or not far_m > 0:
        raise ValueError(f"ground_plane_depth: camera_height_m ({camera_height_m}) and far_m ({far_m}) must be > 0")
    K = K.to(torch.float64)
    v = torch.arange(height, dtype=torch.float64).view(1, height, 1)
    fy = K[:, 1, 1].view(-1, 1, 1)
    cy = K[:, 1, 2].view(-1, 1, 1)
    below = v - cy
    # A ray through row v (y down) meets y = h at z = h * fy / (v - cy), whatever its column.
    z = torch.where(below > 0, camera_height_m * fy / below.clamp(min=1e-9), torch.full_like(below, far_m))
    z = z.clamp(max=far_m).expand(-1, height, width)
    return z[:, None].to(torch.float32).contiguous()


def ground_plane_predictor(camera_height_m: float = 1.5, far_m: float = 40.0) -> PredictFn:
    """Predict the road-plane depth from ``batch["K"][:, 0]`` (see :func:`ground_plane_depth`)."""

    def predict(batch: dict) -> torch.Tensor:
        b, h, w = _size(batch)
        return ground_plane_depth(batch["K"][:, 0], h, w, camera_height_m, far_m)

    return predict


def noisy_gt_predictor(sigma: float = 0.1, gt_key: str = "depth_gt", seed: int = 0) -> PredictFn:
    """Predict ``batch[gt_key]`` times exp(sigma * N(0, 1)), independently per pixel.

    The noise of an image depends only on ``seed`` and the image's (seq, frame), so a figure
    does not change with batch order. Pixels without GT (0) get the image's median GT (they
    are not scored; a positive value keeps the prediction valid everywhere).
    """
    if sigma < 0:
        raise ValueError(f"noisy_gt_predictor: sigma must be >= 0, got {sigma}")

    def predict(batch: dict) -> torch.Tensor:
        if gt_key not in batch:
            raise KeyError(f"noisy_gt_predictor: the batch has no '{gt_key}' (keys {sorted(batch)})")
        gt = batch[gt_key].to(torch.float64)
        out = torch.empty_like(gt)
        for i in range(gt.shape[0]):
            g = gt[i]
            valid = g > 0
            fill = g[valid].median() if valid.any() else torch.tensor(1.0, dtype=torch.float64)
            key = f"{seed}/{batch['seq'][i]}/{batch['frame'][i]}".encode()
            gen = torch.Generator().manual_seed(zlib.crc32(key))
            noise = torch.randn(g.shape, generator=gen, dtype=torch.float64)
            out[i] = torch.where(valid, g, fill) * torch.exp(sigma * noise)
        return out.to(torch.float32)

    return predict

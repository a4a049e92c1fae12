"""A tiny dataset in the on-disk schema, for tests (any engineer may reuse it).

``make_tiny_dataset(root)`` writes, under ``root``:

* ``night_000`` (night) and ``day_000`` (day), ``n_frames`` frames each, ``height`` x
  ``width`` pixels, a level pinhole camera ``CAMERA_HEIGHT_M`` above a flat road, a wall
  ahead (depth varying by column) and a box in the middle; the camera moves 0.5 m forward
  per frame (poses.txt).
* layers: dense ``depth`` (metres), sparse ``lidar`` (every third row of the dense depth),
  and for the night sequence ``regions`` (labels from the luminance thresholds of
  :mod:`stages.imaging`) and ``day_rgb`` (the same view lit by day).
* splits: every night frame in night_val / night_test and every day frame in day_test;
  night_train / day_train list the interior frames only (as every prepare stage writes them:
  a training target needs both neighbours).

Everything is deterministic (seeded) and takes well under a second.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.datasets import schema
from stages.imaging import regions_from_intensity

CAMERA_HEIGHT_M = 1.5
STEP_M = 0.5


def tiny_intrinsics(height: int, width: int) -> np.ndarray:
    """(3, 3) K with fx = fy = 0.6 * width and the principal point at the image centre."""
    f = 0.6 * width
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def tiny_depth(height: int, width: int, frame_index: int = 0) -> np.ndarray:
    """(H, W) float32 metres: road plane below the horizon, a wall 14-20 m ahead (closer by
    STEP_M per frame), a box at 6 m in the middle."""
    K = tiny_intrinsics(height, width)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    wall = 17.0 + 3.0 * np.sin(u / width * 2 * np.pi) - STEP_M * frame_index
    below = v - K[1, 2]
    road = np.where(below > 0, CAMERA_HEIGHT_M * K[1, 1] / np.maximum(below, 1e-9), np.inf)
    depth = np.minimum(road, wall)
    box = (np.abs(u - width / 2) < width / 8) & (np.abs(v - height / 2) < height / 6)
    depth[box] = 6.0 - STEP_M * frame_index
    return depth.astype(np.float32)


def _day_image(depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    texture = 0.5 + 0.25 * np.sin(u * 1.3) * np.cos(v * 0.9) + 0.1 * ((u // 3 + v // 3) % 2)
    shade = np.clip(1.2 - depth / 40.0, 0.3, 1.0)
    base = np.clip(texture * shade, 0, 1)
    tint = np.array([1.0, 0.95, 0.85])
    img = base[..., None] * tint + rng.normal(0, 0.01, (h, w, 3))
    return (np.clip(img, 0, 1) * 255).round().astype(np.uint8)


def _night_image(day: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = day.shape[:2]
    img = day.astype(np.float64) / 255.0 * 0.15 + rng.normal(0, 0.015, (h, w, 3))
    v, u = np.mgrid[0:h, 0:w]
    # two "head-lights" that saturate, and a glow around them
    for cu in (w * 0.3, w * 0.7):
        r2 = (u - cu) ** 2 + (v - h * 0.55) ** 2
        img += np.exp(-r2 / 4.0)[..., None] * 1.2 + np.exp(-r2 / 30.0)[..., None] * 0.2
    # the upper-left corner gets no light at all
    img[: h // 3, : w // 3] *= 0.1
    return (np.clip(img, 0, 1) * 255).round().astype(np.uint8)


def make_tiny_dataset(
    root: str | Path,
    height: int = 24,
    width: int = 32,
    n_frames: int = 4,
    name: str = "tiny",
    depth_cap_m: float = 40.0,
    night_regions: bool = True,
    seed: int = 0,
) -> Path:
    """Write the tiny dataset under ``root`` and return ``root`` as a Path.

    Args:
        root: dataset root (created).
        height, width: image size in pixels.
        n_frames: frames per sequence.
        name: dataset.json name.
        depth_cap_m: dataset.json evaluation cap.
        night_regions: write the regions layer for the night sequence (False: datasets
            without labels, whose regions come from intensity).
        seed: noise seed.
    """
    root = Path(root)
    rng = np.random.default_rng(seed)
    schema.write_dataset_info(
        root,
        schema.DatasetInfo(name=name, source="tests/fixtures_tiny.py", height=height, width=width,
                           depth_cap_m=depth_cap_m),
    )
    K = tiny_intrinsics(height, width)
    frames = tuple(f"{i:06d}" for i in range(n_frames))
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    poses[:, 2, 3] = STEP_M * np.arange(n_frames)
    for seq, condition in (("night_000", "night"), ("day_000", "day")):
        layers = ["depth", "lidar"]
        if condition == "night":
            layers += ["day_rgb"] + (["regions"] if night_regions else [])
        schema.write_sequence_meta(
            root, seq, schema.SequenceMeta(condition=condition, K=tuple(map(tuple, K)), frames=frames,
                                           layers=tuple(layers)),
        )
        for i, frame in enumerate(frames):
            depth = tiny_depth(height, width, i)
            lidar = np.zeros_like(depth)
            lidar[::3] = depth[::3]
            day = _day_image(depth, rng)
            if condition == "night":
                night = _night_image(day, rng)
                schema.write_frame(root, seq, frame, night, depth=depth, lidar=lidar, day_rgb=day,
                                   regions=regions_from_intensity(night) if night_regions else None)
            else:
                schema.write_frame(root, seq, frame, day, depth=depth, lidar=lidar)
        schema.write_poses(root, seq, poses)
    night = [("night_000", f) for f in frames]
    day = [("day_000", f) for f in frames]
    for split, entries in (("night_train", night[1:-1]), ("night_val", night), ("night_test", night),
                           ("day_train", day[1:-1]), ("day_test", day)):
        schema.write_split(root, split, entries)
    return root

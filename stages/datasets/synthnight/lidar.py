"""A 32-beam spinning LiDAR (Velodyne HDL-32E-like) and its projection into the camera.

The sensor sits ``offset`` from the camera (default 0.3 m above it, axes aligned with the
camera's), fires ``beams`` lasers at elevations evenly spread over ``elevation_deg`` (the
HDL-32E's -30.67..+10.67 degrees, 1.33 degrees apart) every ``azimuth_step_deg``, and returns
the range of the first surface each laser meets, up to ``max_range_m``. Only the beams and
azimuths that can land in the camera image are cast. A return is dropped with probability
``dropout`` and its range gets Gaussian noise ``range_noise_m``.

Returns are projected into the camera and rasterised with a z-buffer
(:func:`stages.datasets.schema.splat_depth`). Because the LiDAR sees from a slightly different
place, it can see surfaces the camera cannot (behind an edge); such returns, whose depth
exceeds the camera's dense depth at that pixel by more than ``occlusion_tol`` (relative) +
0.2 m, are removed, so the sparse map only holds points the camera sees.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.datasets.schema import splat_depth

from . import raycast


@dataclass(frozen=True)
class LidarSpec:
    """Scan pattern and mounting (see the module docstring)."""

    beams: int = 32
    elevation_deg: tuple[float, float] = (-30.67, 10.67)
    azimuth_step_deg: float = 0.3
    offset: tuple[float, float, float] = (0.0, -0.3, 0.0)  # camera frame (x right, y down, z fwd)
    max_range_m: float = 80.0
    dropout: float = 0.02
    range_noise_m: float = 0.01
    occlusion_tol: float = 0.05


def scan_pattern(spec: LidarSpec, K: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Elevations and azimuths (radians) of the beams and firing angles that can reach the
    image (with a 2 degree margin). Elevation positive up, azimuth positive to the right."""
    el = np.radians(np.linspace(spec.elevation_deg[0], spec.elevation_deg[1], spec.beams))
    top = np.arctan((K[1, 2] + 0.5) / K[1, 1])
    bottom = np.arctan((height - 0.5 - K[1, 2]) / K[1, 1])
    margin = np.radians(2.0)
    el = el[(el < top + margin) & (el > -bottom - margin)]
    left = np.arctan((K[0, 2] + 0.5) / K[0, 0]) + margin
    right = np.arctan((width - 0.5 - K[0, 2]) / K[0, 0]) + margin
    step = np.radians(spec.azimuth_step_deg)
    az = np.arange(-np.floor(left / step), np.floor(right / step) + 1) * step
    return el, az


def scan(world_geom: dict, road, select: np.ndarray, pose: np.ndarray, K: np.ndarray, height: int, width: int,
         dense_depth: np.ndarray, spec: LidarSpec, rng: np.random.Generator,
         pattern: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Sparse depth seen by the LiDAR, in the camera image.

    Args:
        world_geom: primitives at the frame's time (:meth:`World.primitives_at`).
        road: the street (:class:`~.world.Road`).
        select: indices of the primitives near the camera.
        pose: (4, 4) camera-to-world.
        K: (3, 3) camera intrinsics.
        height, width: image size.
        dense_depth: (H, W) camera depth, metres, 0 = nothing (for the visibility check).
        spec: the sensor.
        rng: dropout and range-noise generator.
        pattern: precomputed :func:`scan_pattern` (elevations, azimuths).

    Returns:
        (H, W) float32 metres, 0 = no return.
    """
    el, az = pattern if pattern is not None else scan_pattern(spec, K, height, width)
    R = pose[:3, :3]
    origin = pose[:3, :3] @ np.asarray(spec.offset) + pose[:3, 3]
    ce, se = np.cos(el)[:, None], np.sin(el)[:, None]
    d_sensor = np.stack(np.broadcast_arrays(ce * np.sin(az)[None], -se, ce * np.cos(az)[None]), axis=-1)
    d_world = (d_sensor @ R.T).astype(np.float32)
    dirs = (d_world[..., 0], d_world[..., 1], d_world[..., 2])
    lidar_to_world = pose.copy()
    lidar_to_world[:3, 3] = origin
    ground = raycast.cast_ground(origin, dirs, road, max_t=spec.max_range_m)
    t, _ = raycast.cast_primitives(origin, dirs, world_geom, select, np.linalg.inv(lidar_to_world),
                                   raycast.azimuth_cull(az, len(el)), ground["t"], occlusion_cull=True,
                                   unit_rays=True)
    ok = np.isfinite(t) & (t <= spec.max_range_m)
    ok &= rng.random(t.shape) >= spec.dropout
    rng_t = t + spec.range_noise_m * rng.standard_normal(t.shape)
    pts = origin[None, :] + rng_t[ok][:, None] * d_world[ok].astype(np.float64)
    w2c = np.linalg.inv(pose)
    pc = pts @ w2c[:3, :3].T + w2c[:3, 3]
    z = pc[:, 2]
    front = z > 0.1
    pc, z = pc[front], z[front]
    u = K[0, 0] * pc[:, 0] / z + K[0, 2]
    v = K[1, 1] * pc[:, 1] / z + K[1, 2]
    col = np.floor(u + 0.5).astype(np.int64)
    row = np.floor(v + 0.5).astype(np.int64)
    inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    u, v, z, col, row = u[inside], v[inside], z[inside], col[inside], row[inside]
    ref = dense_depth[row, col]
    seen = (ref > 0) & (z <= ref * (1.0 + spec.occlusion_tol) + 0.2)
    return splat_depth(u[seen], v[seen], z[seen], height, width)

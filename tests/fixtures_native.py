"""Tiny datasets in the *native* formats the prepare stages read (nuScenes, RobotCar,
CARLA-EPE), built by the tests themselves in a temp folder.

nuScenes (``make_nuscenes``): the devkit's tables (every table ``NuScenes.__init__`` loads:
category, attribute, visibility, instance, sensor, calibrated_sensor, ego_pose, log, scene,
sample, sample_data, sample_annotation, map; the annotation tables empty) under
``<root>/<version>/``, a map mask PNG (the devkit asserts it exists), one 1600x900 CAM_FRONT
jpg and one LIDAR_TOP ``.pcd.bin`` (float32 x, y, z, intensity, ring) per frame. Each scene has
``n_samples`` key frames and ``sweeps`` camera/LiDAR sweeps between two key frames. The
calibration is fixed and simple enough to follow by hand:

* LIDAR_TOP in ego: translation ``LIDAR_T``, rotated +90 deg about z (lidar x = ego y);
* CAM_FRONT in ego: translation ``CAM_T``, the standard forward camera (camera z = ego x,
  camera x = -ego y, camera y = -ego z), intrinsics ``CAM_K`` (nuScenes-like);
* ego poses: heading ``EGO_YAW_DEG`` in the global frame; at a camera timestamp the ego is
  ``EGO_STEP_M`` further along its heading than at the matching LiDAR timestamp, so the
  calibration chain must compensate ego motion for the GT to land right.

RobotCar (``make_robotcar``): ``<root>/<session>/stereo/left/<ts>.png`` (demosaiced RGB,
1280x960) and ``<root>/<session>/depth/<ts>.npy`` (metres) or other GT formats.

CARLA-EPE (``make_carla_epe``): ``<root>/<seq>/rgb/<frame>.png`` and
``<root>/<seq>/depth/<frame>.npy`` (metres) or ``.png`` (CARLA's 24-bit encoding).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

# ----------------------------------------------------------------------------- nuScenes

CAM_K = np.array([[1266.417203, 0.0, 816.267019], [0.0, 1266.417203, 491.507066], [0.0, 0.0, 1.0]])
CAM_T = (1.5, 0.0, 1.5)
CAM_Q = (0.5, -0.5, 0.5, -0.5)  # w, x, y, z: columns of R are the camera axes in ego coordinates
LIDAR_T = (0.5, 0.0, 2.0)
LIDAR_Q = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))  # +90 deg about z
EGO_YAW_DEG = 30.0
EGO_STEP_M = 1.0
NATIVE_W, NATIVE_H = 1600, 900


@dataclass
class SceneSpec:
    """One fixture scene. ``t0``: first key-frame timestamp (microseconds); the first key
    frame's image is ``<log>__CAM_FRONT__<t0>.jpg`` so it can match a release test-list entry."""

    name: str
    token: str
    description: str
    log: str
    t0: int
    n_samples: int = 2
    sweeps: int = 2
    image_size: tuple[int, int] = (NATIVE_W, NATIVE_H)  # (W, H) actually written
    skip_files: Sequence[str] = field(default_factory=tuple)  # "camera" / "lidar" files not written


def _q_yaw(deg: float) -> list[float]:
    half = math.radians(deg) / 2
    return [math.cos(half), 0.0, 0.0, math.sin(half)]


def nuscenes_image(index: int, size: tuple[int, int] = (NATIVE_W, NATIVE_H)) -> np.ndarray:
    """(H, W, 3) uint8 RGB: a smooth gradient with a red block near the centre."""
    w, h = size
    v, u = np.mgrid[0:h, 0:w]
    img = np.stack([(u * 255 // max(w - 1, 1)), (v * 255 // max(h - 1, 1)), np.full_like(u, 40 + 10 * index)], -1)
    img[h // 2 - 40:h // 2 + 40, w // 2 - 40:w // 2 + 40] = (230, 20, 20)
    return img.astype(np.uint8)


def default_points() -> np.ndarray:
    """(N, 3) LiDAR-frame points computed by hand in tests/test_prepare_nuscenes.py."""
    return np.array([
        [-2.0, -22.0, -1.5],   # camera (2, 1, 20)
        [-1.0, -12.0, -1.0],   # camera (1, 0.5, 10): same pixel, nearer
        [0.0, 3.0, -0.5],      # camera (0, 0, -5): behind the camera
        [0.0, -2.5, -0.5],     # camera (0, 0, 0.5): nearer than min depth
        [3.0, -17.0, 0.5],     # camera (-3, -1, 15)
    ])


def make_nuscenes(root: str | Path, scenes: Sequence[SceneSpec], version: str = "v1.0-mini",
                  points_lidar: np.ndarray | None = None) -> Path:
    """Write a native nuScenes release with ``scenes`` under ``root``; returns ``root``."""
    root = Path(root)
    points = default_points() if points_lidar is None else np.asarray(points_lidar, dtype=np.float64)
    scan = np.zeros((len(points), 5), np.float32)
    scan[:, :3] = points
    tables: dict[str, list] = {k: [] for k in (
        "category", "attribute", "visibility", "instance", "sample_annotation", "sensor",
        "calibrated_sensor", "ego_pose", "log", "scene", "sample", "sample_data", "map")}
    tables["sensor"] = [
        {"token": "sensor-cam-front", "channel": "CAM_FRONT", "modality": "camera"},
        {"token": "sensor-lidar-top", "channel": "LIDAR_TOP", "modality": "lidar"},
    ]
    tables["calibrated_sensor"] = [
        {"token": "cs-cam-front", "sensor_token": "sensor-cam-front", "translation": list(CAM_T),
         "rotation": list(CAM_Q), "camera_intrinsic": CAM_K.tolist()},
        {"token": "cs-lidar-top", "sensor_token": "sensor-lidar-top", "translation": list(LIDAR_T),
         "rotation": list(LIDAR_Q), "camera_intrinsic": []},
    ]
    yaw = math.radians(EGO_YAW_DEG)
    heading = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    for s_i, spec in enumerate(scenes):
        log_token = f"log-{spec.token}"
        tables["log"].append({"token": log_token, "logfile": spec.log, "vehicle": "n015",
                              "date_captured": "2018-11-14", "location": "singapore-hollandvillage"})
        sample_tokens = [f"{spec.token}-sample-{k}" for k in range(spec.n_samples)]
        step_us = 500_000 // (spec.sweeps + 1)
        chains = {"CAM_FRONT": [], "LIDAR_TOP": []}
        for k, st in enumerate(sample_tokens):
            t_key = spec.t0 + k * 500_000
            tables["sample"].append({
                "token": st, "timestamp": t_key, "scene_token": spec.token,
                "prev": sample_tokens[k - 1] if k else "",
                "next": sample_tokens[k + 1] if k + 1 < spec.n_samples else "",
            })
            n_sub = 1 + (spec.sweeps if k + 1 < spec.n_samples else 0)
            for j in range(n_sub):
                t = t_key + j * step_us
                for channel in chains:
                    chains[channel].append((t, st, j == 0))
        for channel, chain in chains.items():
            is_cam = channel == "CAM_FRONT"
            tokens = [f"{spec.token}-{channel}-{i}" for i in range(len(chain))]
            for i, (t, st, key) in enumerate(chain):
                # the LiDAR fires 1 ms before the camera; the ego moves EGO_STEP_M meanwhile
                t_sd = t if is_cam else t - 1000
                position = np.array([10.0 + 50 * s_i, 20.0, 0.0]) + heading * (2.0 * i + (EGO_STEP_M if is_cam else 0.0))
                pose_token = f"pose-{tokens[i]}"
                tables["ego_pose"].append({"token": pose_token, "timestamp": t_sd,
                                           "rotation": _q_yaw(EGO_YAW_DEG), "translation": position.tolist()})
                folder = "samples" if key else "sweeps"
                ext = "jpg" if is_cam else "pcd.bin"
                filename = f"{folder}/{channel}/{spec.log}__{channel}__{t_sd}.{ext}"
                tables["sample_data"].append({
                    "token": tokens[i], "sample_token": st, "ego_pose_token": pose_token,
                    "calibrated_sensor_token": "cs-cam-front" if is_cam else "cs-lidar-top",
                    "timestamp": t_sd, "fileformat": "jpg" if is_cam else "pcd", "is_key_frame": key,
                    "height": NATIVE_H if is_cam else 0, "width": NATIVE_W if is_cam else 0,
                    "filename": filename, "prev": tokens[i - 1] if i else "",
                    "next": tokens[i + 1] if i + 1 < len(chain) else "",
                })
                path = root / filename
                path.parent.mkdir(parents=True, exist_ok=True)
                if is_cam and "camera" not in spec.skip_files:
                    rgb = nuscenes_image(i, spec.image_size)
                    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
                elif not is_cam and "lidar" not in spec.skip_files:
                    scan.tofile(path)
        tables["scene"].append({
            "token": spec.token, "log_token": log_token, "nbr_samples": spec.n_samples,
            "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
            "name": spec.name, "description": spec.description,
        })
    tables["map"] = [{"token": "map-fixture", "category": "semantic_prior", "filename": "maps/fixture.png",
                      "log_tokens": [entry["token"] for entry in tables["log"]]}]
    (root / "maps").mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(root / "maps" / "fixture.png"), np.zeros((8, 8), np.uint8))
    table_dir = root / version
    table_dir.mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        (table_dir / f"{name}.json").write_text(json.dumps(rows))
    return root


def release_scenes() -> list[SceneSpec]:
    """Five scenes named as in the packaged release lists: one day and two night training
    scenes, and one day and one night scene whose first key frame is a release test image."""
    return [
        SceneSpec("scene-0100", "0be1ff07a8f148ca9535fb7f0deaf828", "Day, parked cars", "n015-2018-07-18-11-07-57+0800", 1531883530412460),
        SceneSpec("scene-1071", "0dae482684ce4cd69a7258f55bc98d73", "Night, wet road", "n015-2018-11-21-19-58-31+0800", 1542801700000000),
        SceneSpec("scene-1086", "1b5ef5ecb2084b89aa0314d65f25d9e1", "Night, big street", "n015-2018-11-21-20-05-59+0800", 1542802000000000),
        SceneSpec("scene-0200", "daytest0000000000000000000000000", "Day, test scene", "n015-2018-07-24-11-13-19+0800", 1532402328112460),
        SceneSpec("scene-1059", "nighttest000000000000000000000000", "Night, test scene", "n015-2018-11-14-19-09-14+0800", 1542194195912460),
    ]


# ----------------------------------------------------------------------------- RobotCar

ROBOTCAR_W, ROBOTCAR_H = 1280, 960


def robotcar_image(index: int, size: tuple[int, int] = (ROBOTCAR_W, ROBOTCAR_H)) -> np.ndarray:
    """(H, W, 3) uint8 RGB: mid grey, a pure-red block centred on pixel (640, 480) (the centre
    of the 1152x640 crop), a pure-blue block at (200, 200) (cropped away)."""
    w, h = size
    img = np.full((h, w, 3), 90 + index, np.uint8)
    img[480 - 8:480 + 8, 640 - 8:640 + 8] = (255, 0, 0)
    img[200 - 8:200 + 8, 200 - 8:200 + 8] = (0, 0, 255)
    return img


def robotcar_depth(size: tuple[int, int] = (ROBOTCAR_W, ROBOTCAR_H)) -> np.ndarray:
    """(H, W) float32 metres: sparse (every 4th row and column), depth 5 + col / 100."""
    w, h = size
    depth = np.zeros((h, w), np.float32)
    v, u = np.mgrid[0:h:4, 0:w:4]
    depth[v, u] = 5.0 + u / 100.0
    return depth


def make_robotcar(root: str | Path, session: str, timestamps: Sequence[str], gt: Sequence[str] = (),
                  gt_format: str = "npy", gt_scale: float = 1.0, size: tuple[int, int] = (ROBOTCAR_W, ROBOTCAR_H),
                  bayer: bool = False) -> Path:
    """Write left-camera PNGs for ``timestamps`` and GT for ``gt`` under ``root/session``.

    ``gt_format``: ``npy`` (``<ts>.npy``), ``npy_release`` (``<ts>_depth.npy``, the release's
    name) or ``png16`` (uint16 PNG, metres * 256). ``gt_scale`` multiplies the metres (1000 to
    fake millimetres). ``bayer``: write single-channel images like the raw dataset.
    """
    base = Path(root) / session
    (base / "stereo" / "left").mkdir(parents=True, exist_ok=True)
    (base / "depth").mkdir(parents=True, exist_ok=True)
    for i, ts in enumerate(timestamps):
        rgb = robotcar_image(i, size)
        image = rgb[..., 0] if bayer else cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(base / "stereo" / "left" / f"{ts}.png"), image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    for ts in gt:
        depth = robotcar_depth(size) * gt_scale
        if gt_format == "npy":
            np.save(base / "depth" / f"{ts}.npy", depth)
        elif gt_format == "npy_release":
            np.save(base / "depth" / f"{ts}_depth.npy", depth)
        elif gt_format == "png16":
            cv2.imwrite(str(base / "depth" / f"{ts}.png"), np.round(depth * 256).astype(np.uint16))
        else:
            raise ValueError(gt_format)
    return Path(root)


def write_robotcar_lists(folder: str | Path, session: str, chunks: Sequence[Sequence[str]], test: Sequence[str]) -> Path:
    """Split lists in the release's format (header comment, ``<ts> 1`` lines, ``------``)."""
    base = Path(folder) / "robotcar" / session
    base.mkdir(parents=True, exist_ok=True)
    lines = [f"# train split of {session} data set. We commented static frames in it."]
    for k, chunk in enumerate(chunks):
        if k:
            lines.append("-" * 30)
        lines += [f"{ts} {k + 1}" for ts in chunk]
    (base / "train_split.txt").write_text("\n".join(lines) + "\n")
    (base / "test_split.txt").write_text("\n".join(test) + "\n")
    return Path(folder)


# ----------------------------------------------------------------------------- CARLA-EPE

def carla_depth(height: int, width: int, frame_index: int = 0) -> np.ndarray:
    """(H, W) float32 metres: 2 m at the top row rising to 2 + H/4 at the bottom, plus the
    frame index; the sky (top 2 rows) at CARLA's 1000 m far plane."""
    v = np.arange(height, dtype=np.float32)[:, None]
    depth = np.broadcast_to(2.0 + v / 4.0 + frame_index, (height, width)).copy()
    depth[:2] = 1000.0
    return depth.astype(np.float32)


def encode_carla_depth(depth_m: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB in CARLA's encoding: (R + G*256 + B*256^2) / (256^3 - 1) * 1000 m."""
    code = np.round(np.clip(depth_m, 0, 1000) / 1000.0 * (256 ** 3 - 1)).astype(np.int64)
    return np.stack([code % 256, (code // 256) % 256, code // 65536], -1).astype(np.uint8)


def make_carla_epe(root: str | Path, sequences: dict[str, int], size: tuple[int, int] = (128, 64),
                   depth_format: str = "npy") -> Path:
    """Write ``sequences`` (name -> frame count) of ``size`` (W, H) frames under ``root``.
    ``depth_format``: ``npy`` (metres) or ``carla_png`` (24-bit encoded PNG)."""
    w, h = size
    for seq, n in sequences.items():
        base = Path(root) / seq
        (base / "rgb").mkdir(parents=True, exist_ok=True)
        (base / "depth").mkdir(parents=True, exist_ok=True)
        for i in range(n):
            name = f"{i:06d}"
            rgb = np.zeros((h, w, 3), np.uint8)
            rgb[..., 0] = 200  # red: the colour-order check
            rgb[..., 2] = (np.arange(w) * 255 // max(w - 1, 1))[None, :]
            cv2.imwrite(str(base / "rgb" / f"{name}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            depth = carla_depth(h, w, i)
            if depth_format == "npy":
                np.save(base / "depth" / f"{name}.npy", depth)
            elif depth_format == "carla_png":
                cv2.imwrite(str(base / "depth" / f"{name}.png"), cv2.cvtColor(encode_carla_depth(depth), cv2.COLOR_RGB2BGR))
            else:
                raise ValueError(depth_format)
    return Path(root)

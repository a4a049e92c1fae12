"""Reading nuScenes in its native format through the official nuscenes-devkit.

Everything that touches the dataset's tables goes through the devkit (``NuScenes``,
``nusc.get``, ``get_sample_data_path``, ``LidarPointCloud.from_file``, ``view_points``,
pyquaternion's ``Quaternion``), so a nuScenes release the devkit reads is read the same way here.
The devkit is imported lazily: importing this module works without it, calling into it raises
an ImportError that says how to install it (``make nuscenes``).

Geometry used throughout:

* camera frame: x right, y down, z forward (nuScenes cameras already follow OpenCV);
* ``T_a_to_b`` (4, 4) maps points from frame a to frame b, metres;
* pixel coordinates have integer values at pixel centres (``stages.datasets.schema``).

numpy 2: the devkit pins numpy<2, but the parts used here (table loading, ``LidarPointCloud``,
``view_points``, ``transform_matrix``) run unchanged on numpy 2.2 (tests/test_prepare_nuscenes.py
checks them against a hand computation). One narrow deviation: ``LidarPointCloud`` keeps its points
in float32, and global coordinates are ~1e3 m, so the points are promoted to float64 before the
calibration chain (float32 would round global positions to ~0.1 mm; harmless, but free to avoid).
"""
from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any, Iterable

import cv2
import numpy as np

from stages.config import InputError
from stages.datasets import schema

if TYPE_CHECKING:  # pragma: no cover
    from nuscenes.nuscenes import NuScenes

DEVKIT_VERSION = "1.2.0"
INSTALL_HINT = (
    "nuscenes-devkit is not installed: run `make nuscenes`, i.e. "
    f"`.venv/bin/pip install --no-deps nuscenes-devkit=={DEVKIT_VERSION}` and "
    "`.venv/bin/pip install pyquaternion==0.9.9 cachetools==6.2.1 scikit-learn==1.7.2` "
    "(--no-deps because the devkit pins numpy<2 and opencv-python-headless)"
)
CAMERAS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
LIDAR = "LIDAR_TOP"


class NuScenesError(InputError, ValueError):
    """The nuScenes folder is missing something or disagrees with itself; names the file."""


def devkit() -> dict[str, Any]:
    """The devkit pieces used here, imported on first use. Raises ImportError with INSTALL_HINT."""
    try:
        from nuscenes.nuscenes import NuScenes
        from nuscenes.utils.data_classes import LidarPointCloud
        from nuscenes.utils.geometry_utils import transform_matrix, view_points
        from pyquaternion import Quaternion
    except ImportError as exc:  # the devkit or one of its runtime imports is missing
        raise ImportError(f"{INSTALL_HINT} (import failed: {exc})") from exc
    return {
        "NuScenes": NuScenes,
        "LidarPointCloud": LidarPointCloud,
        "view_points": view_points,
        "transform_matrix": transform_matrix,
        "Quaternion": Quaternion,
    }


def load(dataroot: str | os.PathLike, version: str) -> "NuScenes":
    """Open ``<dataroot>/<version>/*.json`` with the devkit (quietly).

    Raises:
        NuScenesError: when the table folder is missing (the devkit would only assert).
    """
    table_root = os.path.join(os.fspath(dataroot), version)
    if not os.path.isdir(table_root):
        raise NuScenesError(
            f"nuScenes tables not found: {table_root} (expected <src>/{version}/scene.json etc.; "
            f"is the version right? v1.0-trainval, v1.0-mini)"
        )
    for table in ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor", "log", "map"):
        if not os.path.isfile(os.path.join(table_root, f"{table}.json")):
            raise NuScenesError(f"nuScenes table missing: {os.path.join(table_root, table + '.json')}")
    return devkit()["NuScenes"](version=version, dataroot=os.fspath(dataroot), verbose=False)


# ----------------------------------------------------------------------------- scenes and frames

def scene_lookup(nusc: "NuScenes") -> dict[str, dict]:
    """Scene records by name (``scene-0061``) and by token."""
    out: dict[str, dict] = {}
    for scene in nusc.scene:
        out[scene["name"]] = scene
        out[scene["token"]] = scene
    return out


def scene_frames(nusc: "NuScenes", scene: dict, channel: str = "CAM_FRONT", keyframes_only: bool = False) -> list[dict]:
    """The ``channel`` sample_data records of one scene in time order.

    ``keyframes_only``: only the annotated key frames (2 Hz); otherwise every frame of the
    sensor (key frames and sweeps, ~12 Hz for cameras), following the sample_data prev/next
    chain from the first key frame while it stays in the scene.
    """
    first = nusc.get("sample", scene["first_sample_token"])
    if channel not in first["data"]:
        raise NuScenesError(f"scene {scene['name']}: no {channel} data in its first sample")
    if keyframes_only:
        frames, token = [], scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            frames.append(nusc.get("sample_data", sample["data"][channel]))
            token = sample["next"]
        return frames

    def in_scene(sd: dict) -> bool:
        return nusc.get("sample", sd["sample_token"])["scene_token"] == scene["token"]

    start = nusc.get("sample_data", first["data"][channel])
    while start["prev"] and in_scene(nusc.get("sample_data", start["prev"])):
        start = nusc.get("sample_data", start["prev"])
    frames, sd = [], start
    while True:
        frames.append(sd)
        if not sd["next"]:
            break
        nxt = nusc.get("sample_data", sd["next"])
        if not in_scene(nxt):
            break
        sd = nxt
    return frames


def neighbours(nusc: "NuScenes", sd: dict, count: int) -> tuple[list[dict], list[dict]]:
    """Up to ``count`` sample_data records before and after ``sd`` in its sensor chain
    (same scene), nearest first."""
    scene_token = nusc.get("sample", sd["sample_token"])["scene_token"]
    out: list[list[dict]] = []
    for key in ("prev", "next"):
        side, cur = [], sd
        while len(side) < count and cur[key]:
            cur = nusc.get("sample_data", cur[key])
            if nusc.get("sample", cur["sample_token"])["scene_token"] != scene_token:
                break
            side.append(cur)
        out.append(side)
    return out[0], out[1]


def file_stem(sd: dict) -> str:
    """``samples/CAM_FRONT/<stem>.jpg`` -> ``<stem>``: the release's test lists name images so."""
    return os.path.splitext(os.path.basename(sd["filename"]))[0]


def camera_index(nusc: "NuScenes", channel: str = "CAM_FRONT") -> dict[str, dict]:
    """Every ``channel`` sample_data record by its file stem."""
    return {file_stem(sd): sd for sd in nusc.sample_data if sd["channel"] == channel}


def scene_of(nusc: "NuScenes", sd: dict) -> dict:
    return nusc.get("scene", nusc.get("sample", sd["sample_token"])["scene_token"])


def nearest_lidar(nusc: "NuScenes", cam_sd: dict, channel: str = LIDAR) -> dict:
    """The ``channel`` sweep closest in time to a camera frame, searched along the LiDAR
    chain from the key frame of the camera frame's sample."""
    sample = nusc.get("sample", cam_sd["sample_token"])
    best = nusc.get("sample_data", sample["data"][channel])
    t = cam_sd["timestamp"]
    for key in ("prev", "next"):
        cur = best
        while cur[key]:
            nxt = nusc.get("sample_data", cur[key])
            if abs(nxt["timestamp"] - t) >= abs(cur["timestamp"] - t):
                break
            cur = nxt
        if abs(cur["timestamp"] - t) < abs(best["timestamp"] - t):
            best = cur
    return best


# ----------------------------------------------------------------------------- calibration

def sensor_to_ego(nusc: "NuScenes", sd: dict) -> np.ndarray:
    """(4, 4) T_sensor_to_ego from the sample_data's calibrated_sensor record."""
    dk = devkit()
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    return dk["transform_matrix"](cs["translation"], dk["Quaternion"](cs["rotation"]), inverse=False)


def ego_to_global(nusc: "NuScenes", sd: dict) -> np.ndarray:
    """(4, 4) T_ego_to_global at the sample_data's timestamp (its ego_pose record)."""
    dk = devkit()
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    return dk["transform_matrix"](pose["translation"], dk["Quaternion"](pose["rotation"]), inverse=False)


def camera_to_global(nusc: "NuScenes", cam_sd: dict) -> np.ndarray:
    """(4, 4) camera-to-world pose (world = nuScenes global frame), metres."""
    return ego_to_global(nusc, cam_sd) @ sensor_to_ego(nusc, cam_sd)


def camera_intrinsics(nusc: "NuScenes", cam_sd: dict) -> np.ndarray:
    """(3, 3) K in pixels of the native image (1600x900 for nuScenes)."""
    cs = nusc.get("calibrated_sensor", cam_sd["calibrated_sensor_token"])
    K = np.asarray(cs.get("camera_intrinsic") or [], dtype=np.float64)
    if K.shape != (3, 3):
        raise NuScenesError(f"calibrated_sensor {cs['token']}: camera_intrinsic is not 3x3 ({K.shape})")
    return K


def lidar_in_camera(nusc: "NuScenes", lidar_sd: dict, cam_sd: dict) -> np.ndarray:
    """LiDAR points of one sweep in the camera frame at the camera's timestamp.

    The devkit's chain (as in ``NuScenesExplorer.map_pointcloud_to_image``): lidar -> ego at
    the lidar timestamp -> global -> ego at the camera timestamp -> camera, so ego motion
    between the two timestamps is compensated.

    Returns:
        (3, N) float64 metres, x right, y down, z forward.
    """
    dk = devkit()
    Q = dk["Quaternion"]
    path = nusc.get_sample_data_path(lidar_sd["token"])
    if not os.path.isfile(path):
        raise NuScenesError(f"missing LiDAR sweep: {path}")
    size = os.path.getsize(path)
    if size % (5 * 4):
        raise NuScenesError(f"{path}: {size} bytes is not a whole number of (x, y, z, intensity, ring) float32 points")
    pc = dk["LidarPointCloud"].from_file(path)
    pc.points = pc.points.astype(np.float64)
    cs = nusc.get("calibrated_sensor", lidar_sd["calibrated_sensor_token"])
    pc.rotate(Q(cs["rotation"]).rotation_matrix)
    pc.translate(np.array(cs["translation"]))
    pose = nusc.get("ego_pose", lidar_sd["ego_pose_token"])
    pc.rotate(Q(pose["rotation"]).rotation_matrix)
    pc.translate(np.array(pose["translation"]))
    pose = nusc.get("ego_pose", cam_sd["ego_pose_token"])
    pc.translate(-np.array(pose["translation"]))
    pc.rotate(Q(pose["rotation"]).rotation_matrix.T)
    cs = nusc.get("calibrated_sensor", cam_sd["calibrated_sensor_token"])
    pc.translate(-np.array(cs["translation"]))
    pc.rotate(Q(cs["rotation"]).rotation_matrix.T)
    return pc.points[:3]


def project_lidar(points_cam: np.ndarray, K: np.ndarray, height: int, width: int, min_depth_m: float) -> np.ndarray:
    """Sparse depth map from camera-frame points: keep ``z > min_depth_m``, project with the
    devkit's ``view_points`` and K of the target pixel grid, nearest point per pixel.

    Args:
        points_cam: (3, N) metres in the camera frame.
        K: (3, 3) intrinsics of the output grid (after resize/crop).

    Returns:
        (height, width) float32 metres, 0 = no return.
    """
    z = points_cam[2]
    keep = z > min_depth_m
    if not keep.any():
        return np.zeros((height, width), np.float32)
    uv = devkit()["view_points"](points_cam[:, keep], np.asarray(K, dtype=np.float64), normalize=True)
    return schema.splat_depth(uv[0], uv[1], z[keep], height, width)


# ----------------------------------------------------------------------------- images

def read_camera_image(nusc: "NuScenes", sd: dict) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a camera sample_data; checks its size against the record."""
    path = nusc.get_sample_data_path(sd["token"])
    if not os.path.isfile(path):
        raise NuScenesError(f"missing image: {path}")
    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise NuScenesError(f"corrupt or unreadable image: {path}")
    h, w = bgr.shape[:2]
    if (w, h) != (sd["width"], sd["height"]):
        raise NuScenesError(
            f"{path}: image is {w}x{h} but sample_data says {sd['width']}x{sd['height']} "
            f"(the calibration is for the original size; do not pass resized images)"
        )
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def missing_files(nusc: "NuScenes", records: Iterable[dict]) -> list[str]:
    """Paths among ``records`` that are missing on disk."""
    return [p for p in (nusc.get_sample_data_path(r["token"]) for r in records) if not os.path.isfile(p)]


#: the md4all protocol's conditions of a validation scene, and the split each goes to
MD4ALL_SPLITS = {"day": "md4all_day_val", "rain": "md4all_rain_val", "night": "md4all_night_val"}


def official_val_scenes() -> list[str]:
    """The 150 scene names of nuScenes' official validation split, as the devkit ships them
    (``nuscenes.utils.splits.create_splits_scenes()["val"]``)."""
    try:
        from nuscenes.utils.splits import create_splits_scenes
    except ImportError as exc:
        raise ImportError(f"{INSTALL_HINT} (import failed: {exc})") from exc
    return list(create_splits_scenes()["val"])


def md4all_condition(description: str) -> str:
    """"night" when a scene's description mentions night (whatever the weather), "rain" when it
    mentions rain, "day" otherwise: the day / day-rain / night split of the md4all protocol."""
    text = description.lower()
    if "night" in text:
        return "night"
    return "rain" if "rain" in text else "day"

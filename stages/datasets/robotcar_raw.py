"""Oxford RobotCar straight from the download: raw Bayer images, the front 2D LiDAR and the
poses, turned into undistorted colour images and sparse GT depth without the dataset SDK's
scripts. Every convention below is the one of the SDK (ori-mrg/robotcar-dataset-sdk); the file
that fixes it is named at each place.

Layout of one recording, as the tar chunks unpack under ``<src>/<session>/``::

    stereo/left/<timestamp>.png    single-channel 8-bit Bayer, 1280x960, pattern gbrg
                                   (python/image.py: BAYER_STEREO = 'gbrg')
    stereo.timestamps              "<timestamp> <chunk>" per line
    lms_front/<timestamp>.bin      one scan: float64 (x, y, reflectance) triples, metres,
                                   in the LiDAR's frame, z = 0 (python/build_pointcloud.py)
    lms_front.timestamps           "<timestamp> <chunk>" per line
    vo/vo.csv                      header; source_timestamp, destination_timestamp, x, y, z,
                                   roll, pitch, yaw of a relative pose (python/interpolate_poses.py)
    gps/ins.csv                    header; timestamp, ..., northing, easting, down, ..., roll,
                                   pitch, yaw of an absolute pose (python/interpolate_poses.py)

Timestamps are integer microseconds (UNIX epoch). Outside the recordings:

* the SDK's ``models/`` folder: ``<model>.txt`` (line 1 ``fx fy cx cy``, lines 2-5 the 4x4
  ``G_camera_image``) and ``<model>_distortion_lut.bin`` (float64 [2, W*H], u then v, 0-based,
  pixels in row-major order: a pull map giving, for every undistorted pixel, where to sample the
  distorted image bilinearly); ``stereo/left`` uses ``stereo_wide_left`` (python/camera_model.py
  picks the model from the image folder; ``stereo/centre`` would be ``stereo_narrow_left``);
* the SDK's ``extrinsics/`` folder: ``<sensor>.txt``, one line ``x y z roll pitch yaw``
  (metres, radians), each the sensor's pose in the vehicle frame, R = Rz(yaw) Ry(pitch) Rx(roll)
  (python/transform.py ``build_se3_transform``). The stereo camera's is all zeros: the vehicle
  frame is the camera's (x forward, y right, z down); ``G_camera_image`` turns it into the image
  frame (x right, y down, z forward).

Chain of a LiDAR point p (homogeneous, LiDAR frame) of a scan at time t_i into the camera of an
image at time t_0 (python/build_pointcloud.py, python/project_laser_into_camera.py):

    X_camera = G_camera_posesource . inv(P(t_0)) . P(t_i) . G_posesource_laser . p

with P(t) the pose source's pose at t (interpolated), and for INS poses
``G_posesource_laser = inv(E_ins) E_lms``, ``G_camera_posesource = E_stereo E_ins``; for VO poses
(whose frame is the vehicle frame) ``G_posesource_laser = E_lms``, ``G_camera_posesource =
E_stereo``. The image coordinates are ``inv(G_camera_image) X_camera`` projected with fx fy cx cy.
"""
from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from stages.datasets import schema
from stages.datasets.robotcar import NATIVE_SIZE, RobotCarError, read_image_file

#: the SDK's image-folder -> camera-model rule (python/camera_model.py)
MODEL_OF_FOLDER = {"stereo/left": "stereo_wide_left", "stereo/centre": "stereo_narrow_left",
                   "stereo/right": "stereo_wide_right"}
#: OpenCV conversion of the SDK's stereo Bayer pattern gbrg to RGB. OpenCV names a Bayer code
#: after the second and third pixels of the second row, not after the first 2x2 block, so
#: gbrg is its "GR" code (tests/test_robotcar_raw.py checks a red patch stays red).
BAYER_GBRG_TO_RGB = cv2.COLOR_BayerGR2RGB
SCAN_TRIPLE_BYTES = 3 * 8
PoseSource = Literal["ins", "vo"]


# ----------------------------------------------------------------------------- SE(3)

def se3_from_xyzrpy(x: float, y: float, z: float, roll: float, pitch: float, yaw: float) -> np.ndarray:
    """(4, 4) float64 rigid transform of translation (x, y, z) metres and rotation
    R = Rz(yaw) Ry(pitch) Rx(roll), angles in radians (python/transform.py)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = rz @ ry @ rx
    T[:3, 3] = (x, y, z)
    return T


def xyzrpy_from_se3(T: np.ndarray) -> np.ndarray:
    """(6,) x y z roll pitch yaw of a (4, 4) transform, the inverse of :func:`se3_from_xyzrpy`
    for pitch in (-pi/2, pi/2)."""
    R = T[:3, :3]
    pitch = np.arcsin(-np.clip(R[2, 0], -1.0, 1.0))
    roll = np.arctan2(R[2, 1], R[2, 2])
    yaw = np.arctan2(R[1, 0], R[0, 0])
    return np.array([T[0, 3], T[1, 3], T[2, 3], roll, pitch, yaw])


def read_extrinsics(path: str | os.PathLike) -> np.ndarray:
    """(4, 4) sensor-to-vehicle transform from an SDK extrinsics file (``x y z roll pitch yaw``)."""
    path = Path(path)
    if not path.is_file():
        raise RobotCarError(f"missing extrinsics file: {path} (the SDK's extrinsics/ folder)")
    words = path.read_text().split()
    try:
        values = [float(w) for w in words[:6]]
    except ValueError:
        values = []
    if len(values) != 6 or not np.all(np.isfinite(values)):
        raise RobotCarError(f"{path}: expected 'x y z roll pitch yaw' (6 numbers), got {words[:6]}")
    return se3_from_xyzrpy(*values)


# ----------------------------------------------------------------------------- camera

@dataclass(frozen=True)
class CameraModel:
    """One SDK camera model: ``K`` (3, 3) pixels at 1280x960 of the undistorted image,
    ``G_camera_image`` (4, 4) image frame -> camera frame, ``lut`` (2, H, W) float32 pull map
    (u, v) into the distorted image, 0-based."""

    name: str
    K: np.ndarray
    G_camera_image: np.ndarray
    lut: np.ndarray


def model_name(image_dir: str) -> str:
    """The SDK's model for an image folder (python/camera_model.py)."""
    key = image_dir.strip("/")
    if key not in MODEL_OF_FOLDER:
        raise RobotCarError(f"image folder {image_dir!r}: no SDK camera model for it (known: {sorted(MODEL_OF_FOLDER)})")
    return MODEL_OF_FOLDER[key]


def read_camera_model(models_dir: str | os.PathLike, name: str, size: tuple[int, int] = NATIVE_SIZE) -> CameraModel:
    """Read ``<models_dir>/<name>.txt`` and ``<name>_distortion_lut.bin`` for images of ``size``
    (W, H); refuses a malformed model file or a LUT of another size, naming the file."""
    models_dir = Path(models_dir)
    txt = models_dir / f"{name}.txt"
    lut_path = models_dir / f"{name}_distortion_lut.bin"
    for path in (txt, lut_path):
        if not path.is_file():
            raise RobotCarError(f"missing camera model file: {path} (the SDK's models/ folder)")
    try:
        rows = [[float(v) for v in line.split()] for line in txt.read_text().splitlines() if line.strip()]
    except ValueError as exc:
        raise RobotCarError(f"{txt}: not a camera model (numbers expected: {exc})") from exc
    if len(rows) < 5 or len(rows[0]) != 4 or any(len(r) != 4 for r in rows[1:5]):
        raise RobotCarError(f"{txt}: expected 'fx fy cx cy' then the 4x4 G_camera_image (5 lines of 4 numbers)")
    fx, fy, cx, cy = rows[0]
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    G = np.array(rows[1:5], dtype=np.float64)
    w, h = size
    lut = np.fromfile(lut_path, dtype=np.float64)
    if lut.size != 2 * w * h:
        raise RobotCarError(f"{lut_path}: {lut.size} float64 values, expected 2 x {w}x{h} = {2 * w * h}")
    if not np.all(np.isfinite(lut)):
        raise RobotCarError(f"{lut_path}: non-finite values in the distortion look-up table")
    return CameraModel(name, K, G, lut.reshape(2, h, w).astype(np.float32))


def read_bayer(path: str | os.PathLike, size: tuple[int, int] = NATIVE_SIZE) -> np.ndarray:
    """(H, W) uint8 raw Bayer frame; refuses a colour image or another size, naming the file."""
    raw = read_image_file(path)
    if raw.ndim != 2:
        raise RobotCarError(f"{path}: a {raw.shape[2]}-channel image where a raw single-channel Bayer frame is "
                            "expected (source: raw reads the download; an SDK export is source: exported)")
    if raw.dtype != np.uint8:
        raise RobotCarError(f"{path}: expected an 8-bit Bayer frame, got {raw.dtype}")
    if (raw.shape[1], raw.shape[0]) != tuple(size):
        raise RobotCarError(f"{path}: image is {raw.shape[1]}x{raw.shape[0]}, expected {size[0]}x{size[1]}")
    return raw


def check_bayer_header(path: str | os.PathLike, size: tuple[int, int] = NATIVE_SIZE) -> None:
    """Refuse, from the PNG header alone (IHDR: width, height, bit depth, colour type), a frame
    that is not an 8-bit single-channel image of ``size``: checked for every frame before
    anything is written."""
    path = Path(path)
    with path.open("rb") as handle:
        head = handle.read(26)
    if len(head) < 26 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise RobotCarError(f"corrupt or unreadable image: {path} (not a PNG)")
    w, h = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    depth, colour = head[24], head[25]
    if colour != 0:
        channels = {2: 3, 3: 3, 4: 2, 6: 4}.get(colour, colour)
        raise RobotCarError(f"{path}: a {channels}-channel image where a raw single-channel Bayer frame is "
                            "expected (source: raw reads the download; an SDK export is source: exported)")
    if depth != 8:
        raise RobotCarError(f"{path}: expected an 8-bit Bayer frame, got {depth} bits")
    if (w, h) != tuple(size):
        raise RobotCarError(f"{path}: image is {w}x{h}, expected {size[0]}x{size[1]}")


def demosaic(bayer: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a gbrg Bayer frame (python/image.py demosaics before undistorting)."""
    return cv2.cvtColor(bayer, BAYER_GBRG_TO_RGB)


def undistort(image: np.ndarray, lut: np.ndarray) -> np.ndarray:
    """``image`` (H, W[, C]) resampled through the pull map ``lut`` (2, H, W) (u, v), bilinear,
    outside the image -> 0 (python/camera_model.py ``undistort``)."""
    return cv2.remap(image, lut[0], lut[1], interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=0)


def load_left_image(path: str | os.PathLike, model: CameraModel) -> np.ndarray:
    """(960, 1280, 3) uint8 RGB: the raw frame at ``path`` demosaiced and undistorted."""
    return undistort(demosaic(read_bayer(path)), model.lut)


# ----------------------------------------------------------------------------- LiDAR

def read_timestamps(path: str | os.PathLike) -> np.ndarray:
    """(N,) int64 microseconds from an SDK ``.timestamps`` file ("timestamp chunk" per line)."""
    path = Path(path)
    if not path.is_file():
        raise RobotCarError(f"missing timestamps file: {path}")
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            out.append(int(line.split()[0]))
        except ValueError as exc:
            raise RobotCarError(f"{path}:{n}: expected 'timestamp chunk', got {line!r}") from exc
    return np.asarray(out, dtype=np.int64)


def check_scan_file(path: str | os.PathLike) -> None:
    """Refuse a missing scan or one whose length is not a whole number of (x, y, r) float64 triples."""
    path = Path(path)
    if not path.is_file():
        raise RobotCarError(f"missing LiDAR scan: {path}")
    size = path.stat().st_size
    if size % SCAN_TRIPLE_BYTES:
        raise RobotCarError(f"{path}: {size} bytes is not a multiple of {SCAN_TRIPLE_BYTES} "
                            "(float64 x, y, reflectance triples)")


def read_scan(path: str | os.PathLike) -> np.ndarray:
    """(4, N) float64 homogeneous points (x, y, 0, 1) metres in the LiDAR frame of one 2D scan
    (python/build_pointcloud.py: reflectance dropped, z = 0); refuses a truncated or non-finite
    scan, naming the file."""
    check_scan_file(path)
    triples = np.fromfile(path, dtype=np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(triples)):
        raise RobotCarError(f"{path}: non-finite values in the scan")
    n = len(triples)
    return np.vstack([triples[:, 0], triples[:, 1], np.zeros(n), np.ones(n)])


# ----------------------------------------------------------------------------- poses

@dataclass(frozen=True)
class PoseTrack:
    """Absolute poses of one pose source: ``times`` (N,) int64 microseconds, increasing;
    ``poses`` (N, 4, 4) pose-source frame -> a fixed world frame; ``path`` the file read."""

    times: np.ndarray
    poses: np.ndarray
    path: Path

    def covers(self, t: int) -> bool:
        return bool(self.times[0] <= t <= self.times[-1])


def _read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    if not path.is_file():
        raise RobotCarError(f"missing pose file: {path}")
    with path.open(newline="") as handle:
        rows = [r for r in csv.reader(handle) if r]
    if len(rows) < 3:
        raise RobotCarError(f"{path}: fewer than two poses")
    return [h.strip() for h in rows[0]], rows[1:]


def _track(path: Path, times: list[int], poses: list[np.ndarray]) -> PoseTrack:
    t = np.asarray(times, dtype=np.int64)
    if np.any(np.diff(t) <= 0):
        k = int(np.argmax(np.diff(t) <= 0)) + 1
        raise RobotCarError(f"{path}: timestamps not increasing at pose {k} ({t[k - 1]} then {t[k]})")
    return PoseTrack(t, np.stack(poses), path)


def read_ins_poses(path: str | os.PathLike) -> PoseTrack:
    """Absolute INS poses from ``gps/ins.csv``: (northing, easting, down, roll, pitch, yaw) by
    header name (python/interpolate_poses.py ``interpolate_ins_poses``)."""
    path = Path(path)
    header, rows = _read_csv(path)
    need = ("timestamp", "northing", "easting", "down", "roll", "pitch", "yaw")
    missing = [c for c in need if c not in header]
    if missing:
        raise RobotCarError(f"{path}: header lacks columns {missing} (an INS file has {list(need)})")
    col = [header.index(c) for c in need]
    times, poses = [], []
    for n, row in enumerate(rows, 2):
        try:
            values = [float(row[c]) for c in col]
        except (ValueError, IndexError) as exc:
            raise RobotCarError(f"{path}:{n}: malformed row ({exc})") from exc
        if not np.all(np.isfinite(values)):
            raise RobotCarError(f"{path}:{n}: non-finite pose")
        times.append(int(row[col[0]]))
        poses.append(se3_from_xyzrpy(*values[1:]))
    return _track(path, times, poses)


def read_vo_poses(path: str | os.PathLike) -> PoseTrack:
    """Absolute poses chained from the relative poses of ``vo/vo.csv`` (source_timestamp,
    destination_timestamp, x, y, z, roll, pitch, yaw): the pose at the first row's
    source_timestamp is the identity and row k's pose is row k-1's times row k's relative pose
    (python/interpolate_poses.py ``interpolate_vo_poses``; the first row's relative pose only
    anchors the chain, which the origin normalisation cancels)."""
    path = Path(path)
    _, rows = _read_csv(path)
    times, poses = [], []
    current = np.eye(4)
    for n, row in enumerate(rows, 2):
        try:
            t = int(row[0])
            values = [float(v) for v in row[2:8]]
        except (ValueError, IndexError) as exc:
            raise RobotCarError(f"{path}:{n}: malformed row ({exc})") from exc
        if len(values) != 6 or not np.all(np.isfinite(values)):
            raise RobotCarError(f"{path}:{n}: expected 6 finite pose values")
        if times:
            current = current @ se3_from_xyzrpy(*values)
        times.append(t)
        poses.append(current)
    return _track(path, times, poses)


def _quaternion(R: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) of a rotation matrix."""
    w = np.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = np.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2
    y = np.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2
    z = np.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2
    x = np.copysign(x, R[2, 1] - R[1, 2])
    y = np.copysign(y, R[0, 2] - R[2, 0])
    z = np.copysign(z, R[1, 0] - R[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def _rotation(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _slerp(q0: np.ndarray, q1: np.ndarray, f: float) -> np.ndarray:
    dot = float(np.dot(q0, q1))
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 1 - 1e-12:
        q = q0 + f * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - f) * theta) * q0 + np.sin(f * theta) * q1) / np.sin(theta)


def pose_at(track: PoseTrack, t: int, sdk_interpolation: bool = False) -> np.ndarray:
    """(4, 4) pose at ``t`` microseconds: translation linear and rotation slerp between the two
    poses around ``t``. ``sdk_interpolation`` reproduces the SDK's integer division, which makes
    every fraction 0: the last pose at or before ``t`` (ori-mrg/robotcar-dataset-sdk#33)."""
    if not track.covers(t):
        raise RobotCarError(f"{track.path}: timestamp {t} outside the pose range [{track.times[0]}, {track.times[-1]}]")
    upper = int(np.searchsorted(track.times, t, side="right"))
    if upper == len(track.times):
        return track.poses[-1].copy()
    lower = upper - 1
    f = 0.0 if sdk_interpolation else (t - track.times[lower]) / (track.times[upper] - track.times[lower])
    if f == 0.0:
        return track.poses[lower].copy()
    a, b = track.poses[lower], track.poses[upper]
    T = np.eye(4)
    T[:3, :3] = _rotation(_slerp(_quaternion(a[:3, :3]), _quaternion(b[:3, :3]), f))
    T[:3, 3] = (1 - f) * a[:3, 3] + f * b[:3, 3]
    return T


# ----------------------------------------------------------------------------- GT

@dataclass(frozen=True)
class GtSettings:
    """How GT depth is built (see prepare_robotcar's ``gt_*`` parameters). Seconds, metres."""

    pose_source: PoseSource = "ins"
    window_before_s: float = 4.0
    window_after_s: float = 4.0
    min_depth_m: float = 0.1
    max_depth_m: float = 100.0
    sdk_interpolation: bool = False


@dataclass(frozen=True)
class Rig:
    """The extrinsics chain of one pose source: ``laser_to_posesource`` and
    ``posesource_to_camera`` (4, 4), and the camera model."""

    laser_to_posesource: np.ndarray
    posesource_to_camera: np.ndarray
    camera: CameraModel


def build_rig(extrinsics_dir: str | os.PathLike, camera: CameraModel, pose_source: PoseSource,
              lidar: str = "lms_front") -> Rig:
    """The chain of the module docstring from the SDK's extrinsics files (python/build_pointcloud.py,
    python/project_laser_into_camera.py)."""
    ext = Path(extrinsics_dir)
    E_lms = read_extrinsics(ext / f"{lidar}.txt")
    E_stereo = read_extrinsics(ext / "stereo.txt")
    if pose_source == "ins":
        E_ins = read_extrinsics(ext / "ins.txt")
        return Rig(np.linalg.solve(E_ins, E_lms), E_stereo @ E_ins, camera)
    if pose_source == "vo":
        return Rig(E_lms, E_stereo, camera)
    raise ValueError(f"pose_source {pose_source!r} is not 'ins' or 'vo'")


@dataclass(frozen=True)
class LidarRecording:
    """The scans of one recording: ``times`` (N,) int64 sorted, ``scan_dir`` with ``<t>.bin``."""

    times: np.ndarray
    scan_dir: Path


def open_lidar(session_dir: str | os.PathLike, lidar: str = "lms_front") -> LidarRecording:
    """The scan folder and timestamps of ``lidar`` in one recording, checked to exist."""
    session_dir = Path(session_dir)
    scan_dir = session_dir / lidar
    if not scan_dir.is_dir():
        raise RobotCarError(f"missing LiDAR scan folder: {scan_dir} (extract the {lidar} chunks of the download)")
    times = np.sort(read_timestamps(session_dir / f"{lidar}.timestamps"))
    if not len(times):
        raise RobotCarError(f"{session_dir / (lidar + '.timestamps')}: no timestamps")
    return LidarRecording(times, scan_dir)


class ScanCache:
    """The scans of the last window, kept for the next frame: consecutive frames (62.5 ms apart)
    share all but a few of the 400 scans of a -4/+4 s window."""

    def __init__(self, lidar: LidarRecording):
        self.lidar = lidar
        self.scans: dict[int, np.ndarray] = {}

    def window(self, times: np.ndarray) -> list[np.ndarray]:
        """(4, N) points of each scan at ``times`` (read once); every other scan is forgotten."""
        wanted = {int(t) for t in times}
        self.scans = {t: v for t, v in self.scans.items() if t in wanted}
        for t in times:
            if int(t) not in self.scans:
                self.scans[int(t)] = read_scan(self.lidar.scan_dir / f"{int(t)}.bin")
        return [self.scans[int(t)] for t in times]


def window_scans(lidar: LidarRecording, track: PoseTrack, t0: int, settings: GtSettings) -> np.ndarray:
    """Timestamps of the scans within [t0 - before, t0 + after] that the pose track covers."""
    lo = t0 - int(round(settings.window_before_s * 1e6))
    hi = t0 + int(round(settings.window_after_s * 1e6))
    times = lidar.times[(lidar.times >= lo) & (lidar.times <= hi)]
    return times[(times >= track.times[0]) & (times <= track.times[-1])]


def accumulate(lidar: LidarRecording, track: PoseTrack, rig: Rig, t0: int, settings: GtSettings,
               cache: ScanCache | None = None) -> np.ndarray:
    """(4, N) homogeneous points in the camera frame (vehicle axes) of the image at ``t0``: every
    scan of the window mapped by inv(P(t0)) P(t_i) ``laser_to_posesource`` then
    ``posesource_to_camera`` (python/build_pointcloud.py).

    With ``settings.sdk_interpolation`` the SDK's pairing is reproduced as well: its in-place
    insert of the origin time into the requested times shifts them by one, so scan i is placed
    with the pose of scan i + 1 and the last scan of the window is dropped
    (ori-mrg/robotcar-dataset-sdk#33)."""
    if not track.covers(t0):
        raise RobotCarError(f"{track.path}: image timestamp {t0} outside the pose range "
                            f"[{track.times[0]}, {track.times[-1]}]")
    times = window_scans(lidar, track, t0, settings)
    pose_times = times[1:] if settings.sdk_interpolation else times
    scan_times = times[:-1] if settings.sdk_interpolation else times
    inv_origin = np.linalg.inv(pose_at(track, t0, settings.sdk_interpolation))
    clouds = [np.zeros((4, 0))]
    scans = (cache or ScanCache(lidar)).window(scan_times)
    for scan, t_pose in zip(scans, pose_times):
        T = rig.posesource_to_camera @ inv_origin @ pose_at(track, int(t_pose), settings.sdk_interpolation) \
            @ rig.laser_to_posesource
        clouds.append(T @ scan)
    return np.hstack(clouds)


def project(points: np.ndarray, camera: CameraModel, settings: GtSettings,
            size: tuple[int, int] = NATIVE_SIZE) -> np.ndarray:
    """(H, W) float32 sparse depth in metres (0 = no return) of ``points`` (4, N) in the camera
    frame: image frame through inv(G_camera_image), depth = z, kept for min_depth_m < z <
    max_depth_m, nearest return per pixel (``schema.splat_depth``)."""
    xyz = np.linalg.solve(camera.G_camera_image, points)[:3]
    z = xyz[2]
    keep = (z > settings.min_depth_m) & (z < settings.max_depth_m)
    x, y, z = xyz[0, keep], xyz[1, keep], z[keep]
    K = camera.K
    u = K[0, 0] * x / z + K[0, 2]
    v = K[1, 1] * y / z + K[1, 2]
    return schema.splat_depth(u, v, z, size[1], size[0])


def gt_depth(lidar: LidarRecording, track: PoseTrack, rig: Rig, t0: int, settings: GtSettings,
             cache: ScanCache | None = None) -> np.ndarray:
    """(960, 1280) float32 sparse GT depth, metres, of the image at ``t0``."""
    return project(accumulate(lidar, track, rig, t0, settings, cache), rig.camera, settings)


def read_pose_track(session_dir: str | os.PathLike, pose_source: PoseSource) -> PoseTrack:
    """The pose track of one recording: ``gps/ins.csv`` or ``vo/vo.csv``."""
    session_dir = Path(session_dir)
    if pose_source == "ins":
        return read_ins_poses(session_dir / "gps" / "ins.csv")
    return read_vo_poses(session_dir / "vo" / "vo.csv")

"""Oxford RobotCar in its raw download formats, synthesised (used by tests/test_robotcar_raw.py,
tests/test_prepare_robotcar.py and bench/bench_prepare.py).

The scene: flat ground 1.5 m below the camera (vehicle frame: x forward, y right, z down). The
vehicle moves with a translation and a yaw that are both linear in time, so interpolating its
poses (linear translation, slerp rotation) is exact and the GT every test expects follows from
the geometry alone. The front 2D LiDAR sits where the SDK's extrinsics put it and each beam of a
scan is cut with the ground; the images are Bayer gbrg mosaics of a known colour image seen
through a distortion look-up table that is a whole-pixel shift (so undistorting is exact).

Files written (``make_models`` / ``make_extrinsics`` / ``make_session``):

    <models>/stereo_wide_left.txt, stereo_wide_left_distortion_lut.bin
    <extrinsics>/lms_front.txt, stereo.txt, ins.txt
    <root>/<session>/stereo/left/<t>.png, stereo.timestamps, lms_front/<t>.bin,
        lms_front.timestamps, gps/ins.csv, vo/vo.csv
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from stages.datasets import robotcar_raw as raw
from stages.datasets import schema

W, H = 1280, 960
#: the SDK's stereo_wide_left intrinsics and extrinsics (models/, extrinsics/ of the SDK)
INTRINSICS = (983.044006, 983.044006, 643.646973, 493.378998)
EXTRINSICS = {
    "lms_front": (1.7589, 0.2268, 1.0411, -0.0437, -1.4572, 0.0356),
    "stereo": (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    "ins": (-1.7132, 0.1181, 1.1948, -0.0125, 0.0400, 0.0050),
}
#: image frame (x right, y down, z forward) -> camera frame (x forward, y right, z down)
G_CAMERA_IMAGE = np.array([[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
#: the look-up table samples the distorted image at (u + SHIFT_U, v + SHIFT_V)
SHIFT_U, SHIFT_V = 3, -2
GROUND_Z = 1.5
SPEED_MPS, YAW0, YAW_RATE = 5.0, 0.2, 0.02
T_START = 1418756000000000
INS_HEADER = ("timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,"
              "velocity_north,velocity_east,velocity_down,roll,pitch,yaw")
VO_HEADER = "source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw"


@dataclass(frozen=True)
class Trajectory:
    """The vehicle's motion: from ``t_start`` (microseconds) at SPEED_MPS along heading YAW0
    (and 0.1 m/s sideways), the yaw turning at ``yaw_rate`` rad/s. Translation and yaw are both
    linear in time, so pose interpolation is exact; a yaw rate is only meaningful over a short
    recording (the vehicle does not turn its path with it)."""

    t_start: int = T_START
    yaw_rate: float = YAW_RATE

    def pose(self, t: int) -> np.ndarray:
        """(4, 4) vehicle -> world at ``t`` microseconds."""
        s = (t - self.t_start) / 1e6
        return raw.se3_from_xyzrpy(SPEED_MPS * s * np.cos(YAW0) - 0.1 * s * np.sin(YAW0),
                                   SPEED_MPS * s * np.sin(YAW0) + 0.1 * s * np.cos(YAW0), 0.0,
                                   0.0, 0.0, YAW0 + self.yaw_rate * s)


def extrinsic(name: str) -> np.ndarray:
    return raw.se3_from_xyzrpy(*EXTRINSICS[name])


def make_models(folder: str | Path, shift: tuple[int, int] = (SHIFT_U, SHIFT_V)) -> Path:
    """stereo_wide_left's model file and a whole-pixel-shift LUT of the real shape [2, W*H]."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lines = [" ".join(f"{v:.6f}" for v in INTRINSICS)] + [" ".join(f"{v:g}" for v in row) for row in G_CAMERA_IMAGE]
    (folder / "stereo_wide_left.txt").write_text("\n".join(lines) + "\n")
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    lut = np.stack([(u + shift[0]).ravel(), (v + shift[1]).ravel()])
    lut.astype(np.float64).tofile(folder / "stereo_wide_left_distortion_lut.bin")
    return folder


def make_extrinsics(folder: str | Path) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name, values in EXTRINSICS.items():
        (folder / f"{name}.txt").write_text(" ".join(f"{v:g}" for v in values) + "\n")
    return folder


def scene_rgb(index: int = 0) -> np.ndarray:
    """(H, W, 3) uint8 RGB undistorted image: smooth grey gradients, a pure-red block centred
    on (640, 480) and a pure-blue one on (200, 200), each 64x64 (the exported fixture's)."""
    v, u = np.mgrid[0:H, 0:W]
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = 60 + (u * 100 // W)
    rgb[..., 1] = 60 + (v * 100 // H)
    rgb[..., 2] = 90 + index % 50
    rgb[448:512, 608:672] = (255, 0, 0)
    rgb[168:232, 168:232] = (0, 0, 255)
    return rgb


def distort(rgb: np.ndarray, shift: tuple[int, int] = (SHIFT_U, SHIFT_V)) -> np.ndarray:
    """The distorted image whose LUT pull at (u + su, v + sv) gives back ``rgb``: rgb moved by
    (su, sv) (pixels the shift brings in from outside are grey)."""
    su, sv = shift
    out = np.full_like(rgb, 128)
    h, w = rgb.shape[:2]
    out[max(sv, 0):h + min(sv, 0), max(su, 0):w + min(su, 0)] = rgb[max(-sv, 0):h - max(sv, 0), max(-su, 0):w - max(su, 0)]
    return out


def mosaic_gbrg(rgb: np.ndarray) -> np.ndarray:
    """(H, W) uint8 Bayer frame of pattern gbrg (row 0: G B, row 1: R G) sampling ``rgb``."""
    bayer = np.empty(rgb.shape[:2], np.uint8)
    bayer[0::2, 0::2] = rgb[0::2, 0::2, 1]
    bayer[0::2, 1::2] = rgb[0::2, 1::2, 2]
    bayer[1::2, 0::2] = rgb[1::2, 0::2, 0]
    bayer[1::2, 1::2] = rgb[1::2, 1::2, 1]
    return bayer


def scan_points(trajectory: Trajectory, t: int, beams: int = 181, max_range: float = 60.0) -> np.ndarray:
    """(N, 3) float64 (x, y, reflectance) of the scan at ``t``: each beam of the laser's x-y
    plane cut with the ground z = GROUND_Z (world), in the laser frame."""
    T = trajectory.pose(t) @ extrinsic("lms_front")
    a = np.linspace(-np.pi / 2, np.pi / 2, beams)
    d = T[:3, :3] @ np.stack([np.cos(a), np.sin(a), np.zeros_like(a)])
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (GROUND_Z - T[2, 3]) / d[2]
    keep = np.isfinite(lam) & (lam > 0) & (lam < max_range)
    return np.stack([lam[keep] * np.cos(a[keep]), lam[keep] * np.sin(a[keep]), np.ones(int(keep.sum()))], axis=1)


@dataclass(frozen=True)
class RawSession:
    """What :func:`make_session` wrote: the folder and the timestamps of the sensors."""

    dir: Path
    images: tuple[int, ...]
    scans: np.ndarray
    poses: np.ndarray
    trajectory: Trajectory


def make_session(root: str | Path, session: str, images: Sequence[int | str], *, span_s: float = 3.0,
                 scan_hz: float = 20.0, pose_hz: float = 50.0, beams: int = 181, image_index0: int = 0,
                 yaw_rate: float = YAW_RATE) -> RawSession:
    """One recording: Bayer frames at ``images``; scans and poses from span_s before to span_s
    after each frame (poses 0.5 s further, and offset by 7 ms from the scans, so every scan pose
    is interpolated). The trajectory starts at the first frame; give ``yaw_rate`` 0 for frames
    minutes apart."""
    base = Path(root) / session
    images = tuple(int(t) for t in images)
    trajectory = Trajectory(min(images), yaw_rate)
    vehicle_pose = trajectory.pose
    scan_step, pose_step = int(1e6 / scan_hz), int(1e6 / pose_hz)
    span = int(span_s * 1e6)
    scans = np.unique(np.concatenate([np.arange(t - span, t + span + 1, scan_step) for t in images]))
    poses = np.unique(np.concatenate([np.arange(t - span - 500000 + 7000, t + span + 500000, pose_step)
                                      for t in images]))
    (base / "stereo" / "left").mkdir(parents=True, exist_ok=True)
    (base / "lms_front").mkdir(parents=True, exist_ok=True)
    (base / "gps").mkdir(exist_ok=True)
    (base / "vo").mkdir(exist_ok=True)
    for i, t in enumerate(images):
        cv2.imwrite(str(base / "stereo" / "left" / f"{t}.png"), mosaic_gbrg(distort(scene_rgb(image_index0 + i))))
    (base / "stereo.timestamps").write_text("".join(f"{t} 1\n" for t in images))
    for t in scans:
        scan_points(trajectory, int(t), beams).astype(np.float64).tofile(base / "lms_front" / f"{t}.bin")
    (base / "lms_front.timestamps").write_text("".join(f"{t} 1\n" for t in scans))
    E_ins = extrinsic("ins")
    ins_rows = [INS_HEADER]
    vo_rows = [VO_HEADER]
    for k, t in enumerate(poses):
        x, y, z, r, p, yw = (float(v) for v in raw.xyzrpy_from_se3(vehicle_pose(int(t)) @ E_ins))
        ins_rows.append(f"{t},INS_SOLUTION_GOOD,51.7,-1.2,100.0,{x!r},{y!r},{z!r},30U,0,0,0,{r!r},{p!r},{yw!r}")
        # the relative pose from the previous row (across a gap too), as the chain expects
        before = int(poses[k - 1]) if k else int(t) - pose_step
        rel = np.linalg.solve(vehicle_pose(before), vehicle_pose(int(t)))
        vo_rows.append(f"{t},{before}," + ",".join(repr(float(v)) for v in raw.xyzrpy_from_se3(rel)))
    (base / "gps" / "ins.csv").write_text("\n".join(ins_rows) + "\n")
    (base / "vo" / "vo.csv").write_text("\n".join(vo_rows) + "\n")
    return RawSession(base, images, scans, poses, trajectory)


def expected_gt(session: RawSession, t0: int, before_s: float, after_s: float, min_m: float = 0.1,
                max_m: float = 100.0) -> np.ndarray:
    """(H, W) float32 GT the stage must write for the image at ``t0``, from the scene alone:
    each scan of the window, re-read and placed with the true vehicle pose at its time, in the
    camera at t0, projected with the intrinsics, nearest point per pixel."""
    scans = session.scans[(session.scans >= t0 - before_s * 1e6) & (session.scans <= t0 + after_s * 1e6)]
    clouds = []
    for t in scans:
        pts = np.fromfile(session.dir / "lms_front" / f"{t}.bin", dtype=np.float64).reshape(-1, 3)
        hom = np.vstack([pts[:, 0], pts[:, 1], np.zeros(len(pts)), np.ones(len(pts))])
        pose = session.trajectory.pose
        clouds.append(np.linalg.solve(pose(t0), pose(int(t)) @ extrinsic("lms_front") @ hom))
    X = np.hstack(clouds)
    # vehicle (x forward, y right, z down) -> image (x right, y down, z forward)
    x, y, z = X[1], X[2], X[0]
    keep = (z > min_m) & (z < max_m)
    fx, fy, cx, cy = INTRINSICS
    return schema.splat_depth(fx * x[keep] / z[keep] + cx, fy * y[keep] / z[keep] + cy, z[keep], H, W)

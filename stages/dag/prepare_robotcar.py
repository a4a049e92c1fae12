"""Stage ``prepare_robotcar``: convert Oxford RobotCar into the project's on-disk schema, from
one of two sources (``source``):

* ``raw``: the download as it unpacks (raw Bayer left images, the front 2D LiDAR, INS and VO
  poses; layout in stages/datasets/robotcar_raw.py) with the SDK's ``models/`` and
  ``extrinsics/`` folders: images demosaiced and undistorted here, GT depth built here by
  accumulating the LiDAR along the poses (``gt_*`` parameters);
* ``exported``: images and GT depth the user exported with the SDK's own scripts (layout in
  stages/datasets/robotcar.py).

What it writes:

* one sequence per chunk of the release's train lists (``2014-12-16-18-44-24_03``), frames in
  list order (the release's neighbours: list-adjacent frames, static frames already removed);
* one sequence per contiguous run of test frames (``2014-12-16-18-44-24_test_02``; a new run
  starts where consecutive test timestamps are more than ``test_gap_s`` apart);
* images centre-cropped from 1280x960 to ``crop_width`` x ``crop_height`` (1152x640) and resized
  to ``width`` x ``height`` (576x320, INTER_AREA), stored RGB; K from the SDK's model of the
  camera (``stereo_wide_left`` for ``stereo/left``: the model file with ``source: raw``, ``fx fy
  cx cy`` or ``intrinsics_file`` with ``source: exported``), through ``schema.crop_intrinsics`` /
  ``schema.scale_intrinsics``;
* GT (the ``lidar`` layer, sparse, metres, 0 = no return): cropped like the image, then moved to
  the stored grid with the nearest return per pixel (``robotcar.resample_sparse_depth``). The
  release evaluates at 1152x640 instead; at 576x320 each stored GT pixel is the nearest of the
  2x2 GT pixels it covers. Required for every test frame; written for a validation chunk only when
  every frame of it has GT;
* splits: ``day_train`` / ``night_train``: the interior frames of the training chunks;
  ``night_val``: every ``val_stride``-th frame of ``night_val_count`` night chunks held out
  (spread evenly over the list, or the chunk indices in ``night_val_chunks``);
  ``day_test`` / ``night_test``: the release's test lists; ``md4all_day_test`` /
  ``md4all_night_test``: the same frames, the splits the md4all protocol of ``evaluate`` scores
  (md4all's own RobotCar test lists are not shipped here).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from tqdm import tqdm

from stages.config import ConfigError
from stages.datasets import robotcar as rc
from stages.datasets import robotcar_raw as raw
from stages.datasets import prepared, schema, splits

SECTION = "prepare_robotcar"
#: the md4all protocol's splits (stages/evaluation/metrics.py MD4ALL_SPLITS): the test lists again
MD4ALL_TEST_SPLITS = {"day_test": "md4all_day_test", "night_test": "md4all_night_test"}


@dataclass(frozen=True)
class PrepareRobotCarConfig:
    """Parameters of ``prepare_robotcar`` (params.yaml section ``prepare_robotcar``)."""

    name: str = field(default="robotcar", metadata={"help": "dataset name written to dataset.json"})
    source: Literal["exported", "raw"] = field(default="exported", metadata={"help": "raw: the download (Bayer images, LiDAR, poses); exported: the SDK's exported images and GT"})
    sdk_models_dir: str = field(default="", metadata={"help": "source raw: the SDK's models/ folder (camera models, distortion LUTs), relative to src or absolute"})
    sdk_extrinsics_dir: str = field(default="", metadata={"help": "source raw: the SDK's extrinsics/ folder, relative to src or absolute"})
    lidar_dir: str = field(default="lms_front", metadata={"help": "source raw: the 2D LiDAR under <src>/<session>/ (and <lidar_dir>.timestamps)"})
    gt_pose_source: Literal["ins", "vo"] = field(default="ins", metadata={"help": "source raw: poses the LiDAR is accumulated along (gps/ins.csv or vo/vo.csv)"})
    gt_window_before_s: float = field(default=4.0, metadata={"min": 0, "help": "source raw: scans from this long before the frame, seconds"})
    gt_window_after_s: float = field(default=4.0, metadata={"min": 0, "help": "source raw: scans until this long after the frame, seconds"})
    gt_min_depth_m: float = field(default=0.1, metadata={"min": 0, "help": "source raw: GT points at camera depth <= this are dropped, metres"})
    gt_max_depth_m: float = field(default=100.0, metadata={"gt": 0, "help": "source raw: GT points at camera depth >= this are dropped, metres"})
    gt_sdk_interpolation: bool = field(default=False, metadata={"help": "source raw: reproduce the SDK's pose interpolation (fraction 0, scan i with pose i+1; ori-mrg/robotcar-dataset-sdk#33)"})
    day_session: str = field(default=splits.ROBOTCAR_SESSIONS[0], metadata={"help": "day session folder (and split-list folder)"})
    night_session: str = field(default=splits.ROBOTCAR_SESSIONS[1], metadata={"help": "night session folder (and split-list folder)"})
    image_dir: str = field(default="stereo/left", metadata={"help": "images under <src>/<session>/, <timestamp>.png"})
    depth_dir: str = field(default="depth", metadata={"help": "GT under <src>/<session>/: <ts>.npy, <ts>_depth.npy or <ts>.png"})
    depth_format: Literal["auto", "npy", "png16"] = field(default="auto", metadata={"help": "GT file format (png16: metres * 256)"})
    splits_dir: str = field(default="", metadata={"help": "folder with robotcar/<session>/*.txt; empty = the packaged release lists"})
    fx: float = field(default=rc.SDK_LEFT_INTRINSICS[0], metadata={"gt": 0, "help": "source exported: focal length x, pixels at 1280x960 (SDK stereo_wide_left)"})
    fy: float = field(default=rc.SDK_LEFT_INTRINSICS[1], metadata={"gt": 0, "help": "focal length y, pixels at 1280x960"})
    cx: float = field(default=rc.SDK_LEFT_INTRINSICS[2], metadata={"help": "principal point x, pixels at 1280x960"})
    cy: float = field(default=rc.SDK_LEFT_INTRINSICS[3], metadata={"help": "principal point y, pixels at 1280x960"})
    intrinsics_file: str = field(default="", metadata={"help": "source exported: SDK model .txt or 3x3 .npy, relative to src; overrides fx fy cx cy"})
    crop_width: int = field(default=1152, metadata={"gt": 0, "help": "centre crop width, native pixels"})
    crop_height: int = field(default=640, metadata={"gt": 0, "help": "centre crop height, native pixels"})
    width: int = field(default=576, metadata={"gt": 0, "help": "stored width after resizing the crop"})
    height: int = field(default=320, metadata={"gt": 0, "help": "stored height after resizing the crop"})
    night_val_count: int = field(default=1, metadata={"min": 0, "help": "night train chunks held out for night_val (1: chunk 9, 136 frames)"})
    night_val_chunks: tuple[int, ...] = field(default=(), metadata={"help": "explicit chunk indices (0-based) for night_val; overrides the count"})
    val_stride: int = field(default=5, metadata={"min": 1, "help": "night_val lists every N-th frame of its chunks"})
    max_chunks: int = field(default=0, metadata={"min": 0, "help": "first N chunks per session (0 = all)"})
    max_frames_per_chunk: int = field(default=0, metadata={"min": 0, "help": "first N frames of each chunk (0 = all)"})
    max_test_images: int = field(default=0, metadata={"min": 0, "help": "first N test frames per session (0 = all)"})
    test_gap_s: float = field(default=0.2, metadata={"gt": 0, "help": "test frames further apart than this start a new sequence, seconds"})
    fps: float = field(default=16.0, metadata={"gt": 0, "help": "camera frame rate written to meta.json"})
    depth_cap_m: float = field(default=60.0, metadata={"gt": 0, "help": "evaluation cap written to dataset.json, metres"})
    allow_missing: bool = field(default=False, metadata={"help": "skip listed frames whose image (or test GT) is missing (counted)"})

    def validate(self, section: str) -> None:
        w, h = rc.NATIVE_SIZE
        if self.crop_width > w or self.crop_height > h:
            raise ConfigError(f"{section}.crop_width/crop_height: {self.crop_width}x{self.crop_height} exceeds the native {w}x{h}")
        prepared.check_stored_size(self, section)
        if self.source == "raw":
            for key in ("sdk_models_dir", "sdk_extrinsics_dir"):
                if not getattr(self, key):
                    raise ConfigError(f"{section}.{key}: required with source: raw (a path to the RobotCar SDK's "
                                      f"{key.split('_')[1]}/ folder)")
            if not self.gt_min_depth_m < self.gt_max_depth_m:
                raise ConfigError(f"{section}.gt_min_depth_m: {self.gt_min_depth_m} must be below gt_max_depth_m "
                                  f"({self.gt_max_depth_m})")
            if self.image_dir.strip("/") not in raw.MODEL_OF_FOLDER:
                raise ConfigError(f"{section}.image_dir: {self.image_dir!r} has no SDK camera model "
                                  f"(known: {sorted(raw.MODEL_OF_FOLDER)})")

    def gt_settings(self) -> raw.GtSettings:
        return raw.GtSettings(self.gt_pose_source, self.gt_window_before_s, self.gt_window_after_s,
                              self.gt_min_depth_m, self.gt_max_depth_m, self.gt_sdk_interpolation)


@dataclass
class _Sequence:
    name: str
    condition: str
    role: str  # train | val | test
    session: str
    frames: list
    gt: bool
    index: int


# ----------------------------------------------------------------------------- geometry

def crop_box(cfg: PrepareRobotCarConfig) -> tuple[int, int]:
    """(left, top) of the centre crop in native pixels (64, 160 for the defaults)."""
    w, h = rc.NATIVE_SIZE
    return (w - cfg.crop_width) // 2, (h - cfg.crop_height) // 2


def output_intrinsics(cfg: PrepareRobotCarConfig, K: np.ndarray) -> np.ndarray:
    left, top = crop_box(cfg)
    K = schema.crop_intrinsics(K, left, top)
    return schema.scale_intrinsics(K, cfg.width / cfg.crop_width, cfg.height / cfg.crop_height)


def output_image(cfg: PrepareRobotCarConfig, rgb: np.ndarray) -> np.ndarray:
    left, top = crop_box(cfg)
    crop = rgb[top:top + cfg.crop_height, left:left + cfg.crop_width]
    return cv2.resize(crop, (cfg.width, cfg.height), interpolation=cv2.INTER_AREA)


def output_depth(cfg: PrepareRobotCarConfig, depth: np.ndarray) -> np.ndarray:
    left, top = crop_box(cfg)
    crop = depth[top:top + cfg.crop_height, left:left + cfg.crop_width]
    return rc.resample_sparse_depth(crop, cfg.height, cfg.width)


# ----------------------------------------------------------------------------- sources

class _ExportedSource:
    """Images and GT exported with the SDK (stages/datasets/robotcar.py)."""

    def __init__(self, cfg: PrepareRobotCarConfig, src: Path):
        self.cfg, self.src = cfg, src
        if cfg.intrinsics_file:
            self.K_native = rc.read_intrinsics_file(src / cfg.intrinsics_file)
        else:
            self.K_native = rc.intrinsics_matrix(cfg.fx, cfg.fy, cfg.cx, cfg.cy)

    def _depth_dir(self, session: str) -> Path:
        return self.src / session / self.cfg.depth_dir

    def gt_missing(self, session: str, ts: str) -> str | None:
        """Why frame ``ts`` has no GT, or None when it has."""
        if rc.find_depth(self._depth_dir(session), ts, self.cfg.depth_format) is None:
            d = self._depth_dir(session)
            return f"missing GT for test frame {ts}: none of {d}/{ts}.npy, {ts}_depth.npy, {ts}.png"
        return None

    def check_image(self, session: str, ts: str) -> None:
        """Nothing to check before writing (read_left_image checks each image)."""

    def image(self, session: str, ts: str) -> np.ndarray:
        return rc.read_left_image(self.src / session / self.cfg.image_dir / f"{ts}.png")

    def gt(self, session: str, ts: str) -> np.ndarray:
        return rc.read_depth(rc.find_depth(self._depth_dir(session), ts, self.cfg.depth_format))


class _RawSource:
    """The download itself (stages/datasets/robotcar_raw.py): Bayer frames demosaiced and
    undistorted with the SDK's camera model, GT accumulated from the LiDAR along the poses."""

    def __init__(self, cfg: PrepareRobotCarConfig, src: Path):
        self.cfg, self.src = cfg, src
        self.settings = cfg.gt_settings()
        self.camera = raw.read_camera_model(src / cfg.sdk_models_dir, raw.model_name(cfg.image_dir))
        self.K_native = self.camera.K
        self.rig = raw.build_rig(src / cfg.sdk_extrinsics_dir, self.camera, cfg.gt_pose_source, cfg.lidar_dir)
        self._sessions: dict[str, tuple[raw.LidarRecording, raw.PoseTrack, raw.ScanCache]] = {}

    def _session(self, session: str) -> tuple[raw.LidarRecording, raw.PoseTrack, raw.ScanCache]:
        if session not in self._sessions:
            base = self.src / session
            lidar = raw.open_lidar(base, self.cfg.lidar_dir)
            self._sessions[session] = (lidar, raw.read_pose_track(base, self.cfg.gt_pose_source), raw.ScanCache(lidar))
        return self._sessions[session]

    def gt_missing(self, session: str, ts: str) -> str | None:
        """Why frame ``ts`` can have no GT (outside the pose range), or None; refuses a missing
        or truncated scan of its window (a malformed download is not skipped)."""
        lidar, track, _ = self._session(session)
        if not track.covers(int(ts)):
            return (f"{track.path}: frame {ts} outside the pose range [{track.times[0]}, {track.times[-1]}] "
                    f"(no GT can be built for it)")
        for t in raw.window_scans(lidar, track, int(ts), self.settings):
            raw.check_scan_file(lidar.scan_dir / f"{t}.bin")
        return None

    def check_image(self, session: str, ts: str) -> None:
        raw.check_bayer_header(self.src / session / self.cfg.image_dir / f"{ts}.png")

    def image(self, session: str, ts: str) -> np.ndarray:
        return raw.load_left_image(self.src / session / self.cfg.image_dir / f"{ts}.png", self.camera)

    def gt(self, session: str, ts: str) -> np.ndarray:
        lidar, track, cache = self._session(session)
        return raw.gt_depth(lidar, track, self.rig, int(ts), self.settings, cache)


def open_source(cfg: PrepareRobotCarConfig, src: Path) -> _ExportedSource | _RawSource:
    return _RawSource(cfg, src) if cfg.source == "raw" else _ExportedSource(cfg, src)


# ----------------------------------------------------------------------------- planning

def _contiguous_runs(timestamps: list[str], gap_s: float) -> list[list[str]]:
    runs: list[list[str]] = []
    for ts in sorted(timestamps, key=int):
        if runs and (int(ts) - int(runs[-1][-1])) / 1e6 <= gap_s:
            runs[-1].append(ts)
        else:
            runs.append([ts])
    return runs


def plan(cfg: PrepareRobotCarConfig, src: Path, skipped: list,
         source: _ExportedSource | _RawSource | None = None) -> tuple[list[_Sequence], list[int]]:
    """Decide every sequence and check the files exist (no image is read)."""
    source = source or open_source(cfg, src)
    sdir = cfg.splits_dir or None
    seqs: list[_Sequence] = []
    val_idx: list[int] = []
    for condition, session in (("day", cfg.day_session), ("night", cfg.night_session)):
        base = src / session
        if not (base / cfg.image_dir).is_dir():
            raise rc.RobotCarError(f"missing image folder: {base / cfg.image_dir} (expected <src>/<session>/{cfg.image_dir}/<timestamp>.png)")
        chunks = splits.read_chunks(splits.split_file("robotcar", session, "train_split.txt", splits_dir=sdir))
        if cfg.max_chunks:
            chunks = chunks[:cfg.max_chunks]
        if condition == "night":
            if cfg.night_val_chunks:
                bad = [i for i in cfg.night_val_chunks if not 0 <= i < len(chunks)]
                if bad:
                    raise ConfigError(f"{SECTION}.night_val_chunks: {bad} out of range (the list has {len(chunks)} chunks)")
                val_idx = sorted(set(cfg.night_val_chunks))
            else:
                val_idx = splits.pick_evenly(list(range(len(chunks))), cfg.night_val_count)
            if len(val_idx) >= len(chunks):
                raise ConfigError(f"{SECTION}.night_val_count: holding out {len(val_idx)} of {len(chunks)} night chunks leaves none to train on")
        for k, chunk in enumerate(chunks):
            frames = chunk[:cfg.max_frames_per_chunk] if cfg.max_frames_per_chunk else chunk
            role = "val" if condition == "night" and k in val_idx else "train"
            seqs.append(_Sequence(f"{session}_{k:02d}", condition, role, session, frames, False, k))
        test = splits.read_list(splits.split_file("robotcar", session, "test_split.txt", splits_dir=sdir))
        if cfg.max_test_images:
            test = test[:cfg.max_test_images]
        for k, run_ in enumerate(_contiguous_runs(test, cfg.test_gap_s)):
            seqs.append(_Sequence(f"{session}_test_{k:02d}", condition, "test", session, run_, True, k))

    kept = []
    for seq in seqs:
        image_dir = src / seq.session / cfg.image_dir
        present = []
        for ts in seq.frames:
            if not (image_dir / f"{ts}.png").is_file():
                if not cfg.allow_missing:
                    raise rc.RobotCarError(f"missing image: {image_dir / (ts + '.png')} (listed in the {seq.session} split)")
                skipped.append(f"{seq.name} {ts}: image missing")
                continue
            source.check_image(seq.session, ts)
            why = source.gt_missing(seq.session, ts) if seq.role == "test" else None
            if why is not None:
                if not cfg.allow_missing:
                    raise rc.RobotCarError(why)
                skipped.append(f"{seq.name} {ts}: GT missing")
                continue
            present.append(ts)
        if not present:
            continue
        seq.frames = present
        if seq.role == "val":
            seq.gt = all(source.gt_missing(seq.session, ts) is None for ts in present)
        kept.append(seq)
    for need in (("day", "train"), ("night", "train"), ("day", "test"), ("night", "test")):
        if not any((s.condition, s.role) == need for s in kept):
            raise rc.RobotCarError(f"no frames left for {need[0]}_{need[1]} (skipped: {skipped[:3]})")
    # test sequences first: a GT in the wrong unit or format fails before hours of images
    order = {"test": 0, "val": 1, "train": 2}
    return sorted(kept, key=lambda s: order[s.role]), val_idx


# ----------------------------------------------------------------------------- writing

def _gt_note(cfg: PrepareRobotCarConfig) -> str:
    if cfg.source != "raw":
        return ""
    interp = "the SDK's interpolation" if cfg.gt_sdk_interpolation else "interpolated poses"
    return (f"; GT: {cfg.lidar_dir} accumulated along {cfg.gt_pose_source} poses ({interp}), "
            f"-{cfg.gt_window_before_s:g}/+{cfg.gt_window_after_s:g} s, {cfg.gt_min_depth_m:g}-{cfg.gt_max_depth_m:g} m")


def run(cfg: PrepareRobotCarConfig, src_dir: str, out_dir: str) -> dict:
    """Convert RobotCar at ``src_dir`` (the download with ``source: raw``; ``<session>/stereo/left``,
    ``<session>/depth`` with ``source: exported``) into the schema at ``out_dir``. Returns a
    summary (counts per split, held-out chunks, skipped)."""
    start = time.time()
    src = Path(src_dir)
    source = open_source(cfg, src)
    K = output_intrinsics(cfg, source.K_native)
    skipped: list[str] = []
    seqs, val_idx = plan(cfg, src, skipped, source)

    out = schema.reset_dataset_dir(out_dir)
    split_lists = prepared.SplitLists(extra=tuple(MD4ALL_TEST_SPLITS.values()))
    n_frames = 0
    for seq in tqdm(seqs, desc="prepare_robotcar", unit="seq"):
        for ts in tqdm(seq.frames, desc=seq.name, leave=False, unit="frame"):
            rgb = output_image(cfg, source.image(seq.session, ts))
            lidar = output_depth(cfg, source.gt(seq.session, ts)) if seq.gt else None
            schema.write_frame(out, seq.name, ts, rgb, lidar=lidar)
        schema.write_sequence_meta(out, seq.name, schema.SequenceMeta(
            condition=seq.condition,
            K=prepared.K_tuple(K),
            frames=tuple(seq.frames),
            fps=cfg.fps,
            layers=("lidar",) if seq.gt else (),
            extra={"source": "robotcar", "session": seq.session, "role": seq.role,
                   ("chunk" if seq.role != "test" else "test_run"): seq.index},
        ))
        n_frames += len(seq.frames)
        if seq.role == "train":
            split_lists.add_train(seq.condition, seq.name, seq.frames)
        elif seq.role == "val":
            split_lists.add("night_val", seq.name, seq.frames[::cfg.val_stride])
        else:
            split_lists.add(f"{seq.condition}_test", seq.name, seq.frames)
            split_lists.add(MD4ALL_TEST_SPLITS[f"{seq.condition}_test"], seq.name, seq.frames)
    summary = {
        "sequences": len(seqs),
        "frames": n_frames,
        "night_val_chunks": val_idx,
        "night_val_has_gt": any(s.role == "val" and s.gt for s in seqs),
        "K": K.tolist(),
        "source": cfg.source,
        "skipped": skipped,
    }
    left, top = crop_box(cfg)
    return prepared.finish_prepared(
        out, cfg, split_lists, summary,
        source=f"Oxford RobotCar {cfg.day_session} (day), {cfg.night_session} (night), left stereo camera",
        notes=(f"source {cfg.source}{_gt_note(cfg)}; centre crop {cfg.crop_width}x{cfg.crop_height} at ({left}, {top}) "
               f"then resize; GT resampled to the stored grid, nearest return per pixel; night_val chunks {val_idx}"),
        start=start)

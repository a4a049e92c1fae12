"""Stage ``prepare_robotcar``: convert Oxford RobotCar (the SDK's exported left-camera images
and GT depth maps, layout in stages/datasets/robotcar.py) into the project's on-disk schema.

What it writes:

* one sequence per chunk of the release's train lists (``2014-12-16-18-44-24_03``), frames in
  list order (the release's neighbours: list-adjacent frames, static frames already removed);
* one sequence per contiguous run of test frames (``2014-12-16-18-44-24_test_02``; a new run
  starts where consecutive test timestamps are more than ``test_gap_s`` apart);
* images centre-cropped from 1280x960 to ``crop_width`` x ``crop_height`` (1152x640) and resized
  to ``width`` x ``height`` (576x320, INTER_AREA), stored RGB; K from the SDK's stereo left model
  (or ``intrinsics_file``), through ``schema.crop_intrinsics`` / ``schema.scale_intrinsics``;
* GT (the ``lidar`` layer, sparse, metres, 0 = no return): cropped like the image, then moved to
  the stored grid with the nearest return per pixel (``robotcar.resample_sparse_depth``). The
  release evaluates at 1152x640 instead; at 576x320 each stored GT pixel is the nearest of the
  2x2 GT pixels it covers. Required for every test frame; written for a validation chunk only when
  every frame of it has GT;
* splits: ``day_train`` / ``night_train``: the interior frames of the training chunks;
  ``night_val``: every ``val_stride``-th frame of ``night_val_count`` night chunks held out
  (spread evenly over the list, or the chunk indices in ``night_val_chunks``);
  ``day_test`` / ``night_test``: the release's test lists.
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
from stages.datasets import prepared, schema, splits

SECTION = "prepare_robotcar"


@dataclass(frozen=True)
class PrepareRobotCarConfig:
    """Parameters of ``prepare_robotcar`` (params.yaml section ``prepare_robotcar``)."""

    name: str = field(default="robotcar", metadata={"help": "dataset name written to dataset.json"})
    day_session: str = field(default=splits.ROBOTCAR_SESSIONS[0], metadata={"help": "day session folder (and split-list folder)"})
    night_session: str = field(default=splits.ROBOTCAR_SESSIONS[1], metadata={"help": "night session folder (and split-list folder)"})
    image_dir: str = field(default="stereo/left", metadata={"help": "images under <src>/<session>/, <timestamp>.png"})
    depth_dir: str = field(default="depth", metadata={"help": "GT under <src>/<session>/: <ts>.npy, <ts>_depth.npy or <ts>.png"})
    depth_format: Literal["auto", "npy", "png16"] = field(default="auto", metadata={"help": "GT file format (png16: metres * 256)"})
    splits_dir: str = field(default="", metadata={"help": "folder with robotcar/<session>/*.txt; empty = the packaged release lists"})
    fx: float = field(default=rc.SDK_LEFT_INTRINSICS[0], metadata={"gt": 0, "help": "focal length x, pixels at 1280x960 (SDK stereo_narrow_left)"})
    fy: float = field(default=rc.SDK_LEFT_INTRINSICS[1], metadata={"gt": 0, "help": "focal length y, pixels at 1280x960"})
    cx: float = field(default=rc.SDK_LEFT_INTRINSICS[2], metadata={"help": "principal point x, pixels at 1280x960"})
    cy: float = field(default=rc.SDK_LEFT_INTRINSICS[3], metadata={"help": "principal point y, pixels at 1280x960"})
    intrinsics_file: str = field(default="", metadata={"help": "SDK model .txt or 3x3 .npy, relative to src; overrides fx fy cx cy"})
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


# ----------------------------------------------------------------------------- planning

def _contiguous_runs(timestamps: list[str], gap_s: float) -> list[list[str]]:
    runs: list[list[str]] = []
    for ts in sorted(timestamps, key=int):
        if runs and (int(ts) - int(runs[-1][-1])) / 1e6 <= gap_s:
            runs[-1].append(ts)
        else:
            runs.append([ts])
    return runs


def plan(cfg: PrepareRobotCarConfig, src: Path, skipped: list) -> tuple[list[_Sequence], list[int]]:
    """Decide every sequence and check the files exist (no image is read)."""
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
        depth_dir = src / seq.session / cfg.depth_dir
        present = []
        for ts in seq.frames:
            if not (image_dir / f"{ts}.png").is_file():
                if not cfg.allow_missing:
                    raise rc.RobotCarError(f"missing image: {image_dir / (ts + '.png')} (listed in the {seq.session} split)")
                skipped.append(f"{seq.name} {ts}: image missing")
                continue
            if seq.role == "test" and rc.find_depth(depth_dir, ts, cfg.depth_format) is None:
                if not cfg.allow_missing:
                    raise rc.RobotCarError(
                        f"missing GT for test frame {ts}: none of {depth_dir}/{ts}.npy, {ts}_depth.npy, {ts}.png"
                    )
                skipped.append(f"{seq.name} {ts}: GT missing")
                continue
            present.append(ts)
        if not present:
            continue
        seq.frames = present
        if seq.role == "val":
            seq.gt = all(rc.find_depth(depth_dir, ts, cfg.depth_format) is not None for ts in present)
        kept.append(seq)
    for need in (("day", "train"), ("night", "train"), ("day", "test"), ("night", "test")):
        if not any((s.condition, s.role) == need for s in kept):
            raise rc.RobotCarError(f"no frames left for {need[0]}_{need[1]} (skipped: {skipped[:3]})")
    # test sequences first: a GT in the wrong unit or format fails before hours of images
    order = {"test": 0, "val": 1, "train": 2}
    return sorted(kept, key=lambda s: order[s.role]), val_idx


# ----------------------------------------------------------------------------- writing

def run(cfg: PrepareRobotCarConfig, src_dir: str, out_dir: str) -> dict:
    """Convert RobotCar at ``src_dir`` (``<session>/stereo/left``, ``<session>/depth``) into the
    schema at ``out_dir``. Returns a summary (counts per split, held-out chunks, skipped)."""
    start = time.time()
    src = Path(src_dir)
    if cfg.intrinsics_file:
        K_native = rc.read_intrinsics_file(src / cfg.intrinsics_file)
    else:
        K_native = rc.intrinsics_matrix(cfg.fx, cfg.fy, cfg.cx, cfg.cy)
    K = output_intrinsics(cfg, K_native)
    skipped: list[str] = []
    seqs, val_idx = plan(cfg, src, skipped)

    out = schema.reset_dataset_dir(out_dir)
    split_lists = prepared.SplitLists()
    n_frames = 0
    for seq in tqdm(seqs, desc="prepare_robotcar", unit="seq"):
        image_dir = src / seq.session / cfg.image_dir
        depth_dir = src / seq.session / cfg.depth_dir
        for ts in tqdm(seq.frames, desc=seq.name, leave=False, unit="frame"):
            rgb = output_image(cfg, rc.read_left_image(image_dir / f"{ts}.png"))
            lidar = None
            if seq.gt:
                lidar = output_depth(cfg, rc.read_depth(rc.find_depth(depth_dir, ts, cfg.depth_format)))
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
    summary = {
        "sequences": len(seqs),
        "frames": n_frames,
        "night_val_chunks": val_idx,
        "night_val_has_gt": any(s.role == "val" and s.gt for s in seqs),
        "K": K.tolist(),
        "skipped": skipped,
    }
    left, top = crop_box(cfg)
    return prepared.finish_prepared(
        out, cfg, split_lists, summary,
        source=f"Oxford RobotCar {cfg.day_session} (day), {cfg.night_session} (night), left stereo camera",
        notes=(f"centre crop {cfg.crop_width}x{cfg.crop_height} at ({left}, {top}) then resize; GT resampled to the "
               f"stored grid, nearest return per pixel; night_val chunks {val_idx}"),
        start=start)

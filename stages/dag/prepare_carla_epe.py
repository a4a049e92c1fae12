"""Stage ``prepare_carla_epe``: convert CARLA-EPE (photoreal CARLA night frames with dense
depth, layout in stages/datasets/carla_epe.py) into the project's on-disk schema.

What it writes:

* one sequence per source sequence (or per block of ``block_frames`` frames of it), frames in
  name order, ``condition: night`` (``day_sequences`` names any day renderings you add);
* images resized to ``resize_width`` x ``resize_height`` (INTER_AREA) then centre-cropped to
  ``width`` x ``height``; the release's (commented-out) CARLA-EPE loader did the same, 960x540
  then 768x384 at (96, 78); K from ``fov_deg`` at the native size, through
  ``schema.scale_intrinsics`` / ``schema.crop_intrinsics``;
* dense GT (the ``depth`` layer, float32 metres): resized with INTER_NEAREST_EXACT (pixel-centre
  aligned nearest neighbour, never blends a foreground and a background depth) and cropped
  like the image; sky keeps CARLA's 1000 m far
  plane, which the evaluation cap (``depth_cap_m`` = 40 m, in dataset.json) excludes;
* splits (CARLA-EPE ships none): ``night_test`` / ``night_val``: every ``eval_stride``-th frame of
  the sequences in ``test_sequences`` / ``val_sequences``, or, when those are empty,
  ``test_fraction`` / ``val_fraction`` of the night sequences spread evenly over the sorted
  names (test first, then val from the rest); ``night_train`` / ``day_train``: interior frames
  of the others; ``day_test`` is empty.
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
from stages.datasets import carla_epe as ce
from stages.datasets import prepared, schema, splits

SECTION = "prepare_carla_epe"


@dataclass(frozen=True)
class PrepareCarlaEpeConfig:
    """Parameters of ``prepare_carla_epe`` (params.yaml section ``prepare_carla_epe``)."""

    name: str = field(default="carla_epe", metadata={"help": "dataset name written to dataset.json"})
    rgb_dir: str = field(default="rgb", metadata={"help": "image folder inside each sequence"})
    depth_dir: str = field(default="depth", metadata={"help": "depth folder inside each sequence"})
    depth_format: Literal["auto", "npy", "carla_png"] = field(default="auto", metadata={"help": "npy (metres) or CARLA's 24-bit PNG; auto prefers .npy"})
    fov_deg: float = field(default=90.0, metadata={"gt": 0, "max": 179, "help": "horizontal field of view of the CARLA camera, degrees (CARLA's default 90)"})
    resize_width: int = field(default=960, metadata={"gt": 0, "help": "width after resizing the native frame"})
    resize_height: int = field(default=540, metadata={"gt": 0, "help": "height after resizing the native frame"})
    width: int = field(default=768, metadata={"gt": 0, "help": "stored width (centre crop of the resized frame)"})
    height: int = field(default=384, metadata={"gt": 0, "help": "stored height (centre crop of the resized frame)"})
    block_frames: int = field(default=0, metadata={"min": 0, "help": "cut each source sequence into blocks of N frames (0 = keep whole)"})
    day_sequences: tuple[str, ...] = field(default=(), metadata={"help": "source sequences rendered by day (day_train)"})
    val_sequences: tuple[str, ...] = field(default=(), metadata={"help": "sequences (or blocks) for night_val; empty = automatic"})
    test_sequences: tuple[str, ...] = field(default=(), metadata={"help": "sequences (or blocks) for night_test; empty = automatic"})
    val_fraction: float = field(default=0.1, metadata={"min": 0, "max": 0.5, "help": "automatic split: share of night sequences for night_val"})
    test_fraction: float = field(default=0.1, metadata={"gt": 0, "max": 0.5, "help": "automatic split: share of night sequences for night_test"})
    eval_stride: int = field(default=1, metadata={"min": 1, "help": "val/test splits list every N-th frame"})
    max_sequences: int = field(default=0, metadata={"min": 0, "help": "first N source sequences (0 = all)"})
    max_frames_per_sequence: int = field(default=0, metadata={"min": 0, "help": "first N frames of each source sequence (0 = all)"})
    fps: float = field(default=10.0, metadata={"gt": 0, "help": "frame rate written to meta.json"})
    depth_cap_m: float = field(default=40.0, metadata={"gt": 0, "help": "evaluation cap written to dataset.json, metres"})

    def validate(self, section: str) -> None:
        if self.width > self.resize_width or self.height > self.resize_height:
            raise ConfigError(
                f"{section}.width/height: {self.width}x{self.height} is larger than the resized "
                f"{self.resize_width}x{self.resize_height}"
            )
        prepared.check_stored_size(self, section)


@dataclass
class _Sequence:
    name: str
    source: str
    folder: Path
    condition: str
    frames: list
    role: str = "train"


def crop_box(cfg: PrepareCarlaEpeConfig) -> tuple[int, int]:
    """(left, top) of the centre crop in resized pixels ((96, 78) for the defaults)."""
    return (cfg.resize_width - cfg.width) // 2, (cfg.resize_height - cfg.height) // 2


def output_intrinsics(cfg: PrepareCarlaEpeConfig, native_w: int, native_h: int) -> np.ndarray:
    K = ce.intrinsics_from_fov(native_w, native_h, cfg.fov_deg)
    K = schema.scale_intrinsics(K, cfg.resize_width / native_w, cfg.resize_height / native_h)
    return schema.crop_intrinsics(K, *crop_box(cfg))


def _resize_crop(cfg: PrepareCarlaEpeConfig, array: np.ndarray, interpolation: int) -> np.ndarray:
    left, top = crop_box(cfg)
    resized = cv2.resize(array, (cfg.resize_width, cfg.resize_height), interpolation=interpolation)
    return np.ascontiguousarray(resized[top:top + cfg.height, left:left + cfg.width])


def plan(cfg: PrepareCarlaEpeConfig, src: Path) -> list[_Sequence]:
    sources = ce.list_sequences(src, cfg.rgb_dir)
    unknown = [s for s in cfg.day_sequences if s not in sources]
    if unknown:
        raise ConfigError(f"{SECTION}.day_sequences: {unknown} not found in {src} (have {list(sources)[:5]})")
    names = list(sources)[:cfg.max_sequences] if cfg.max_sequences else list(sources)
    seqs: list[_Sequence] = []
    for name in names:
        frames = ce.list_frames(sources[name], cfg.rgb_dir)
        ce.check_depth_files(sources[name], frames, cfg.depth_dir)
        if cfg.max_frames_per_sequence:
            frames = frames[:cfg.max_frames_per_sequence]
        condition = "day" if name in cfg.day_sequences else "night"
        step = cfg.block_frames or len(frames)
        blocks = [frames[i:i + step] for i in range(0, len(frames), step)]
        for b, block in enumerate(blocks):
            seq_name = name if len(blocks) == 1 else f"{name}_b{b:03d}"
            seqs.append(_Sequence(seq_name, name, sources[name], condition, block))
    night = [s for s in seqs if s.condition == "night"]
    by_name = {s.name: s for s in night}
    if cfg.test_sequences or cfg.val_sequences:
        for key in ("test_sequences", "val_sequences"):
            bad = [n for n in getattr(cfg, key) if n not in by_name]
            if bad:
                raise ConfigError(f"{SECTION}.{key}: {bad} are not night sequences here (have {list(by_name)[:5]})")
        overlap = set(cfg.test_sequences) & set(cfg.val_sequences)
        if overlap:
            raise ConfigError(f"{SECTION}: {sorted(overlap)} listed in both test_sequences and val_sequences")
        test, val = list(cfg.test_sequences), list(cfg.val_sequences)
    else:
        n_test = max(1, round(cfg.test_fraction * len(night)))
        n_val = max(1, round(cfg.val_fraction * len(night))) if cfg.val_fraction > 0 else 0
        if len(night) < n_test + n_val + 1:
            raise ce.CarlaEpeError(
                f"{src}: {len(night)} night sequences cannot give {n_test} test, {n_val} val and 1 train "
                f"sequence; set block_frames to cut long sequences into blocks, or name test_sequences/val_sequences"
            )
        test = [s.name for s in splits.pick_evenly(night, n_test)]
        val = [s.name for s in splits.pick_evenly([s for s in night if s.name not in test], n_val)]
    for name in test:
        by_name[name].role = "test"
    for name in val:
        by_name[name].role = "val"
    if not any(s.role == "train" and s.condition == "night" for s in seqs):
        raise ConfigError(f"{SECTION}: no night sequence left for training")
    return seqs


def run(cfg: PrepareCarlaEpeConfig, src_dir: str, out_dir: str) -> dict:
    """Convert CARLA-EPE at ``src_dir`` into the schema at ``out_dir``. Returns a summary."""
    start = time.time()
    src = Path(src_dir)
    seqs = plan(cfg, src)
    first = seqs[0]
    native = ce.read_image(ce.image_path(first.folder, first.frames[0], cfg.rgb_dir))
    native_h, native_w = native.shape[:2]
    K = output_intrinsics(cfg, native_w, native_h)
    # every depth file must exist before anything is written
    for seq in seqs:
        for frame in seq.frames:
            ce.depth_path(seq.folder, frame, cfg.depth_dir, cfg.depth_format)

    out = schema.reset_dataset_dir(out_dir)
    split_lists = prepared.SplitLists()
    n_frames = 0
    order = {"test": 0, "val": 1, "train": 2}
    for seq in tqdm(sorted(seqs, key=lambda s: order[s.role]), desc="prepare_carla_epe", unit="seq"):
        for frame in tqdm(seq.frames, desc=seq.name, leave=False, unit="frame"):
            path = ce.image_path(seq.folder, frame, cfg.rgb_dir)
            rgb = ce.read_image(path)
            if rgb.shape[:2] != (native_h, native_w):
                raise ce.CarlaEpeError(f"{path}: image is {rgb.shape[1]}x{rgb.shape[0]}, the first is {native_w}x{native_h}")
            dpath = ce.depth_path(seq.folder, frame, cfg.depth_dir, cfg.depth_format)
            depth = ce.read_depth(dpath)
            if depth.shape != (native_h, native_w):
                raise ce.CarlaEpeError(f"{dpath}: depth is {depth.shape[1]}x{depth.shape[0]}, its image {native_w}x{native_h}")
            schema.write_frame(out, seq.name, frame,
                               _resize_crop(cfg, rgb, cv2.INTER_AREA),
                               depth=_resize_crop(cfg, depth, cv2.INTER_NEAREST_EXACT))
        schema.write_sequence_meta(out, seq.name, schema.SequenceMeta(
            condition=seq.condition,
            K=prepared.K_tuple(K),
            frames=tuple(seq.frames),
            fps=cfg.fps,
            layers=("depth",),
            extra={"source": "carla_epe", "source_sequence": seq.source, "role": seq.role},
        ))
        n_frames += len(seq.frames)
        if seq.role == "train":
            split_lists.add_train(seq.condition, seq.name, seq.frames)
        else:
            split_lists.add(f"night_{seq.role}", seq.name, seq.frames[::cfg.eval_stride])
    test_seqs = [s.name for s in seqs if s.role == "test"]
    val_seqs = [s.name for s in seqs if s.role == "val"]
    summary = {
        "sequences": len(seqs),
        "frames": n_frames,
        "test_sequences": test_seqs,
        "val_sequences": val_seqs,
        "native_size": [native_w, native_h],
        "K": K.tolist(),
    }
    left, top = crop_box(cfg)
    return prepared.finish_prepared(
        out, cfg, split_lists, summary,
        source=f"CARLA-EPE at {src.name} (native {native_w}x{native_h}, fov {cfg.fov_deg} deg)",
        notes=(f"resize {cfg.resize_width}x{cfg.resize_height} then centre crop at ({left}, {top}); dense GT "
               f"(nearest resize), sky at 1000 m; test {test_seqs}, val {val_seqs}"),
        start=start)

"""Stage ``prepare_nuscenes``: convert a nuScenes release (native format, read through the
official devkit) into the project's on-disk schema (stages/datasets/schema.py).

What it writes (``out_dir`` = ``data/nuscenes`` by default in dvc.yaml):

* one sequence per training scene (``scene-1071``): every CAM_FRONT frame of the scene in
  time order (``frames: all``, ~12 Hz, needs the ``sweeps/`` blobs) or only the key frames
  (``frames: keyframes``, 2 Hz), with camera-to-global poses from the devkit's ego poses;
* one sequence per test image (``scene-1077_1542194195912460``): the listed key frame, plus
  ``test_context`` neighbouring frames on each side when asked for;
* images resized from 1600x900 to ``resize_width`` x ``resize_height`` (INTER_AREA), then
  cropped at (``crop_left``, ``crop_top``) to ``width`` x ``height``; K follows through
  ``schema.scale_intrinsics`` / ``schema.crop_intrinsics``. The default (768x432, then 48 rows
  off the top, i.e. the sky) keeps square pixels; ``resize_height: 384, crop_top: 0`` is the
  release's anisotropic resize of the whole frame;
* sparse GT (the ``lidar`` layer): the nearest LIDAR_TOP sweep projected through the full
  calibration chain into the stored pixel grid, nearest point per pixel, metres, 0 = no return;
  written for every frame of the validation and test sequences (``lidar_for: all``: every frame);
* splits: ``day_train`` / ``night_train``: the interior frames (both neighbours exist) of the
  training scenes; ``night_val``: the key frames of ``night_val_count`` night training scenes
  held out (spread evenly over the sorted names, never a scene holding a test image; or the
  names in ``night_val_scenes``); ``day_test`` / ``night_test``: the release's 500 + 500 images;
* the md4all protocol's splits (``md4all_splits``): one sequence per official validation scene
  of nuScenes (the devkit's ``create_splits_scenes()["val"]``) present in the version
  (``scene-0003_md4all``), its CAM_FRONT key frames with the ``lidar`` layer, listed in
  ``md4all_day_val``, ``md4all_rain_val`` or ``md4all_night_val`` by the scene description
  (``nuscenes.md4all_condition``). A training scene (day_train, night_train or night_val) that is
  an official validation scene would contaminate those numbers: ``md4all_overlap`` says whether
  such scenes leave the md4all splits (default), leave training, or stop the stage.

``selection: release`` takes the scenes and test images from the STEPS release lists
(stages/datasets/splits/nuscenes/); ``selection: description`` is for versions those lists do
not cover (v1.0-mini): night = scene description mentions "night", and the last
``heldout_test_scenes`` scenes of each condition (by name) give the test key frames. That is not
the paper's protocol and the summary says so.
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
from stages.datasets import nuscenes as nk
from stages.datasets import prepared, schema, splits

SECTION = "prepare_nuscenes"


@dataclass(frozen=True)
class PrepareNuScenesConfig:
    """Parameters of ``prepare_nuscenes`` (params.yaml section ``prepare_nuscenes``)."""

    version: str = field(default="v1.0-trainval", metadata={"help": "nuScenes version folder: v1.0-trainval, v1.0-mini"})
    name: str = field(default="nuscenes", metadata={"help": "dataset name written to dataset.json"})
    camera: str = field(default="CAM_FRONT", metadata={"choices": nk.CAMERAS, "help": "camera channel"})
    selection: Literal["release", "description"] = field(
        default="release", metadata={"help": "scenes from the release split lists, or by scene description (v1.0-mini)"}
    )
    splits_dir: str = field(default="", metadata={"help": "folder with nuscenes/*.txt lists; empty = the packaged release lists"})
    frames: Literal["all", "keyframes"] = field(
        default="all", metadata={"help": "training sequences: every camera frame (~12 Hz, needs sweeps/) or key frames (2 Hz)"}
    )
    width: int = field(default=768, metadata={"gt": 0, "help": "stored width, pixels"})
    height: int = field(default=384, metadata={"gt": 0, "help": "stored height, pixels"})
    resize_width: int = field(default=768, metadata={"gt": 0, "help": "width after resizing the native frame"})
    resize_height: int = field(default=432, metadata={"gt": 0, "help": "height after resizing the native frame"})
    crop_left: int = field(default=0, metadata={"min": 0, "help": "columns removed on the left after resizing"})
    crop_top: int = field(default=48, metadata={"min": 0, "help": "rows removed at the top after resizing"})
    night_val_count: int = field(default=4, metadata={"min": 0, "help": "night training scenes held out for night_val"})
    night_val_scenes: tuple[str, ...] = field(default=(), metadata={"help": "explicit night_val scenes (names or tokens); overrides the count"})
    heldout_test_scenes: int = field(default=1, metadata={"min": 1, "help": "selection=description: test scenes per condition"})
    max_scenes: int = field(default=0, metadata={"min": 0, "help": "at most this many training scenes per condition (0 = all)"})
    max_frames_per_scene: int = field(default=0, metadata={"min": 0, "help": "first N frames of each scene (0 = all)"})
    max_test_images: int = field(default=0, metadata={"min": 0, "help": "first N test images per condition (0 = all)"})
    test_context: int = field(default=0, metadata={"min": 0, "help": "neighbouring frames stored on each side of a test image"})
    lidar_for: Literal["eval", "all"] = field(default="eval", metadata={"help": "write the lidar layer for val/test sequences only, or all"})
    min_depth_m: float = field(default=1.0, metadata={"gt": 0, "help": "drop LiDAR points nearer than this (camera z, metres; the devkit's min_dist)"})
    max_lidar_dt_s: float = field(default=0.05, metadata={"gt": 0, "help": "largest camera-LiDAR time offset accepted, seconds"})
    depth_cap_m: float = field(default=60.0, metadata={"gt": 0, "help": "evaluation cap written to dataset.json, metres"})
    allow_missing: bool = field(default=False, metadata={"help": "skip listed scenes/images missing from the version or the disk (counted in the summary)"})
    md4all_splits: bool = field(default=True, metadata={"help": "also write md4all_{day,rain,night}_val: key frames of the official validation scenes"})
    md4all_overlap: Literal["drop_from_md4all", "drop_from_train", "error"] = field(
        default="drop_from_md4all", metadata={"help": "a training scene that is an official validation scene: left out of the md4all splits, of training, or an error"})
    md4all_max_scenes: int = field(default=0, metadata={"min": 0, "help": "at most this many validation scenes per md4all split (0 = all)"})

    def validate(self, section: str) -> None:
        if not self.version.strip():
            raise ConfigError(f"{section}.version: must not be empty")
        if self.crop_left + self.width > self.resize_width:
            raise ConfigError(
                f"{section}.crop_left + width = {self.crop_left + self.width} exceeds resize_width {self.resize_width}"
            )
        if self.crop_top + self.height > self.resize_height:
            raise ConfigError(
                f"{section}.crop_top + height = {self.crop_top + self.height} exceeds resize_height {self.resize_height}"
            )
        prepared.check_stored_size(self, section)


@dataclass
class _Sequence:
    name: str
    condition: str
    role: str  # train | val | test
    records: list
    eval_index: list
    lidar: bool
    scene: dict


# ----------------------------------------------------------------------------- geometry

def output_intrinsics(cfg: PrepareNuScenesConfig, K: np.ndarray, native_w: int, native_h: int) -> np.ndarray:
    """(3, 3) K of the stored image: resize native -> resize_width x resize_height, then crop."""
    K = schema.scale_intrinsics(K, cfg.resize_width / native_w, cfg.resize_height / native_h)
    return schema.crop_intrinsics(K, cfg.crop_left, cfg.crop_top)


def output_image(cfg: PrepareNuScenesConfig, rgb: np.ndarray) -> np.ndarray:
    """(height, width, 3) uint8 from a native (H, W, 3) uint8 frame."""
    # INTER_AREA: a 0.48x downscale with bilinear would alias the night noise into the image
    small = cv2.resize(rgb, (cfg.resize_width, cfg.resize_height), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(small[cfg.crop_top:cfg.crop_top + cfg.height, cfg.crop_left:cfg.crop_left + cfg.width])


# ----------------------------------------------------------------------------- selection

def _resolve(entries: list[str], lookup: dict, path: Path, cfg: PrepareNuScenesConfig, skipped: list) -> list[dict]:
    found, missing = [], []
    for entry in entries:
        (found if entry in lookup else missing).append(lookup.get(entry, entry))
    if missing:
        if not cfg.allow_missing:
            raise nk.NuScenesError(
                f"{path}: {len(missing)} of {len(entries)} scenes are not in nuScenes {cfg.version} "
                f"(first: {missing[:3]}); for v1.0-mini use selection: description, or allow_missing: true"
            )
        skipped.extend(f"scene {m} ({path.name}): not in {cfg.version}" for m in missing)
    return found


def _release_selection(cfg: PrepareNuScenesConfig, nusc, skipped: list) -> tuple[list, list, dict]:
    lookup = nk.scene_lookup(nusc)
    sdir = cfg.splits_dir or None
    day_path = splits.split_file("nuscenes", "day_train_split.txt", splits_dir=sdir)
    night_path = splits.split_file("nuscenes", "night_train_split.txt", splits_dir=sdir)
    token_path = splits.split_file("nuscenes", "night_train_split_token.txt", splits_dir=sdir)
    day = _resolve(splits.read_list(day_path), lookup, day_path, cfg, skipped)
    night = _resolve(splits.read_list(night_path), lookup, night_path, cfg, skipped)
    # the release ships the night scenes twice (names, tokens): both must name the same scenes
    by_token = {lookup[t]["name"] for t in splits.read_list(token_path) if t in lookup}
    by_name = {s["name"] for s in night}
    if by_token != by_name:
        raise nk.NuScenesError(
            f"{night_path} and {token_path} disagree: only in the names list {sorted(by_name - by_token)[:5]}, "
            f"only in the token list {sorted(by_token - by_name)[:5]}"
        )
    index = nk.camera_index(nusc, cfg.camera)
    tests = {}
    for cond in ("day", "night"):
        path = splits.split_file("nuscenes", f"{cond}_test_split.txt", splits_dir=sdir)
        stems = splits.read_list(path)
        missing = [s for s in stems if s not in index]
        if missing and not cfg.allow_missing:
            raise nk.NuScenesError(
                f"{path}: {len(missing)} of {len(stems)} test images are not {cfg.camera} frames of "
                f"nuScenes {cfg.version} (first: {missing[:3]})"
            )
        skipped.extend(f"test image {m} ({path.name}): not in {cfg.version}" for m in missing)
        tests[cond] = [index[s] for s in stems if s in index]
    return day, night, tests


def _description_selection(cfg: PrepareNuScenesConfig, nusc) -> tuple[list, list, dict]:
    scenes = sorted(nusc.scene, key=lambda s: s["name"])
    night = [s for s in scenes if "night" in s["description"].lower()]
    day = [s for s in scenes if "night" not in s["description"].lower()]
    tests = {}
    out = []
    for cond, group in (("day", day), ("night", night)):
        if len(group) <= cfg.heldout_test_scenes:
            raise nk.NuScenesError(
                f"selection=description: {cfg.version} has {len(group)} {cond} scenes, need more than "
                f"heldout_test_scenes={cfg.heldout_test_scenes}"
            )
        held = group[-cfg.heldout_test_scenes:]
        tests[cond] = [sd for s in held for sd in nk.scene_frames(nusc, s, cfg.camera, keyframes_only=True)]
        out.append(group[:-cfg.heldout_test_scenes])
    return out[0], out[1], tests


def plan(cfg: PrepareNuScenesConfig, nusc, skipped: list) -> tuple[list[_Sequence], dict]:
    """Decide every sequence to write (no image is read). Returns (sequences, notes)."""
    if cfg.selection == "release":
        day, night, tests = _release_selection(cfg, nusc, skipped)
    else:
        day, night, tests = _description_selection(cfg, nusc)
    day = sorted(day, key=lambda s: s["name"])
    night = sorted(night, key=lambda s: s["name"])
    if cfg.max_scenes:
        day, night = day[:cfg.max_scenes], night[:cfg.max_scenes]
    for cond, tl in tests.items():
        if cfg.max_test_images:
            tests[cond] = tl[:cfg.max_test_images]
    day, night, md4all, overlap = _md4all_scenes(cfg, nusc, day, night)
    if not day or not night:
        raise nk.NuScenesError(f"no {'day' if not day else 'night'} training scene found in nuScenes {cfg.version}"
                               + (" (md4all_overlap: drop_from_train removed the official validation scenes)"
                                  if overlap and cfg.md4all_overlap == "drop_from_train" else ""))

    test_scenes = {nk.scene_of(nusc, sd)["token"] for tl in tests.values() for sd in tl}
    if cfg.night_val_scenes:
        lookup = {k: s for s in night for k in (s["name"], s["token"])}
        unknown = [v for v in cfg.night_val_scenes if v not in lookup]
        if unknown:
            raise ConfigError(f"{SECTION}.night_val_scenes: {unknown} are not night training scenes here")
        val = [lookup[v] for v in cfg.night_val_scenes]
    else:
        candidates = [s for s in night if s["token"] not in test_scenes]
        val = splits.pick_evenly(candidates, cfg.night_val_count)
    val_tokens = {s["token"] for s in val}
    bad = [s["name"] for s in val if s["token"] in test_scenes]
    if bad:
        raise ConfigError(f"{SECTION}.night_val_scenes: {bad} hold test images; night_val must not touch the test set")
    night_train = [s for s in night if s["token"] not in val_tokens]
    if not night_train:
        raise ConfigError(
            f"{SECTION}.night_val_count: holding out {len(val)} of {len(night)} night scenes leaves none to train on"
        )

    seqs: list[_Sequence] = []
    keyframes_only = cfg.frames == "keyframes"
    for cond, role, group in (("day", "train", day), ("night", "train", night_train), ("night", "val", val)):
        for scene in group:
            records = nk.scene_frames(nusc, scene, cfg.camera, keyframes_only=keyframes_only)
            if cfg.max_frames_per_scene:
                records = records[:cfg.max_frames_per_scene]
            eval_index = [i for i, sd in enumerate(records) if sd["is_key_frame"]] if role == "val" else []
            seqs.append(_Sequence(scene["name"], cond, role, records, eval_index,
                                  role == "val" or cfg.lidar_for == "all", scene))
    for cond in ("day", "night"):
        for sd in tests[cond]:
            before, after = nk.neighbours(nusc, sd, cfg.test_context)
            records = before[::-1] + [sd] + after
            scene = nk.scene_of(nusc, sd)
            seqs.append(_Sequence(f"{scene['name']}_{sd['timestamp']}", cond, "test", records, [len(before)], True, scene))
        if not tests[cond]:
            raise nk.NuScenesError(f"no {cond} test image found in nuScenes {cfg.version}")

    for scene in md4all:
        records = nk.scene_frames(nusc, scene, cfg.camera, keyframes_only=True)
        condition = "night" if nk.md4all_condition(scene["description"]) == "night" else "day"
        seqs.append(_Sequence(f"{scene['name']}_md4all", condition, "md4all", records, list(range(len(records))),
                              True, scene))

    train_tokens = {s["token"] for s in day + night_train}
    notes = {
        "night_val_scenes": [s["name"] for s in val],
        "test_images_in_train_scenes": sum(
            1 for tl in tests.values() for sd in tl if nk.scene_of(nusc, sd)["token"] in train_tokens
        ),
        "protocol": "STEPS release split lists" if cfg.selection == "release"
        else "scene descriptions (not the paper's protocol)",
        "md4all_scenes": {split: [s["name"] for s in md4all if nk.MD4ALL_SPLITS[nk.md4all_condition(s["description"])] == split]
                          for split in nk.MD4ALL_SPLITS.values()} if cfg.md4all_splits else {},
        "md4all_overlap": {"scenes": overlap, "resolved": cfg.md4all_overlap if overlap else None},
    }
    return seqs, notes


def _md4all_scenes(cfg: PrepareNuScenesConfig, nusc, day: list, night: list) -> tuple[list, list, list, list[str]]:
    """(day, night training scenes, md4all validation scenes, the overlap's names): the official
    validation scenes present in the version, sorted by name, each split's first
    ``md4all_max_scenes``; a training scene among them is resolved by ``md4all_overlap``."""
    if not cfg.md4all_splits:
        return day, night, [], []
    official = set(nk.official_val_scenes())
    overlap = sorted(s["name"] for s in day + night if s["name"] in official)
    if overlap and cfg.md4all_overlap == "error":
        raise nk.NuScenesError(
            f"training scenes {overlap} are official nuScenes validation scenes (the md4all protocol's test "
            f"set); set {SECTION}.md4all_overlap to drop_from_md4all or drop_from_train")
    if cfg.md4all_overlap == "drop_from_train":
        day = [s for s in day if s["name"] not in official]
        night = [s for s in night if s["name"] not in official]
    dropped = set(overlap) if cfg.md4all_overlap == "drop_from_md4all" else set()
    scenes = sorted((s for s in nusc.scene if s["name"] in official and s["name"] not in dropped),
                    key=lambda s: s["name"])
    if cfg.md4all_max_scenes:
        by_split: dict[str, list] = {}
        for s in scenes:
            by_split.setdefault(nk.md4all_condition(s["description"]), []).append(s)
        scenes = sorted((s for group in by_split.values() for s in group[:cfg.md4all_max_scenes]),
                        key=lambda s: s["name"])
    return day, night, scenes, overlap


# ----------------------------------------------------------------------------- writing

def _write_sequence(cfg: PrepareNuScenesConfig, nusc, out: Path, seq: _Sequence) -> int:
    first = seq.records[0]
    K_native = nk.camera_intrinsics(nusc, first)
    for sd in seq.records[1:]:
        if not np.allclose(nk.camera_intrinsics(nusc, sd), K_native):
            raise nk.NuScenesError(f"{seq.name}: camera intrinsics change within the sequence (frame {sd['token']})")
    K = output_intrinsics(cfg, K_native, first["width"], first["height"])
    frames = [str(sd["timestamp"]) for sd in seq.records]
    if len(set(frames)) != len(frames):
        raise nk.NuScenesError(f"{seq.name}: two frames share a timestamp")
    max_dt = 0.0
    for sd, frame in zip(tqdm(seq.records, desc=seq.name, leave=False, unit="frame"), frames):
        if (sd["width"], sd["height"]) != (first["width"], first["height"]):
            raise nk.NuScenesError(f"{seq.name}: frame {frame} is {sd['width']}x{sd['height']}, the first is "
                                   f"{first['width']}x{first['height']}")
        rgb = output_image(cfg, nk.read_camera_image(nusc, sd))
        lidar = None
        if seq.lidar:
            lidar_sd = nk.nearest_lidar(nusc, sd)
            dt = abs(lidar_sd["timestamp"] - sd["timestamp"]) / 1e6
            if dt > cfg.max_lidar_dt_s:
                raise nk.NuScenesError(
                    f"{nusc.get_sample_data_path(sd['token'])}: nearest {nk.LIDAR} sweep is {dt:.3f} s away "
                    f"(max_lidar_dt_s = {cfg.max_lidar_dt_s})"
                )
            max_dt = max(max_dt, dt)
            lidar = nk.project_lidar(nk.lidar_in_camera(nusc, lidar_sd, sd), K, cfg.height, cfg.width, cfg.min_depth_m)
        schema.write_frame(out, seq.name, frame, rgb, lidar=lidar)
    schema.write_poses(out, seq.name, np.stack([nk.camera_to_global(nusc, sd) for sd in seq.records]))
    stamps = np.array([sd["timestamp"] for sd in seq.records], dtype=np.float64)
    fps = 1e6 / float(np.median(np.diff(stamps))) if len(stamps) > 1 else (2.0 if cfg.frames == "keyframes" else 12.0)
    schema.write_sequence_meta(out, seq.name, schema.SequenceMeta(
        condition=seq.condition,
        K=prepared.K_tuple(K),
        frames=tuple(frames),
        fps=round(fps, 3),
        layers=("lidar",) if seq.lidar else (),
        extra={
            "source": "nuscenes",
            "version": cfg.version,
            "scene": seq.scene["name"],
            "scene_token": seq.scene["token"],
            "role": seq.role,
            "sample_data_tokens": [sd["token"] for sd in seq.records],
            "key_frames": [f for f, sd in zip(frames, seq.records) if sd["is_key_frame"]],
            "max_lidar_dt_s": round(max_dt, 4),
        },
    ))
    return len(frames)


def run(cfg: PrepareNuScenesConfig, src_dir: str, out_dir: str) -> dict:
    """Convert nuScenes at ``src_dir`` (holds ``<version>/``, ``samples/``, ``sweeps/``,
    ``maps/``) into the schema at ``out_dir``. Returns a summary (counts per split, the
    held-out scenes, what was skipped)."""
    start = time.time()
    nusc = nk.load(src_dir, cfg.version)
    skipped: list[str] = []
    seqs, notes = plan(cfg, nusc, skipped)
    # a scene or image whose files are not on disk is an error unless allow_missing
    kept = []
    for seq in seqs:
        missing = nk.missing_files(nusc, seq.records)
        if seq.lidar:
            missing += nk.missing_files(nusc, [nk.nearest_lidar(nusc, sd) for sd in seq.records])
        if missing:
            if not cfg.allow_missing:
                hint = " (frames: all needs the sweeps/ blobs; try frames: keyframes)" if cfg.frames == "all" else ""
                raise nk.NuScenesError(
                    f"{seq.name}: {len(missing)} files missing (of {len(seq.records)} frames), first {missing[0]}{hint}"
                )
            skipped.append(f"{seq.name}: {len(missing)} files missing on disk")
            continue
        kept.append(seq)
    roles = {(seq.condition, seq.role) for seq in kept}
    for need in (("day", "train"), ("night", "train"), ("day", "test"), ("night", "test")):
        if need not in roles:
            raise nk.NuScenesError(f"nothing left for {need[0]}_{need[1]} after skipping missing files: {skipped[:3]}")

    out = schema.reset_dataset_dir(out_dir)
    split_lists = prepared.SplitLists(extra=tuple(nk.MD4ALL_SPLITS.values()))
    n_frames = 0
    for seq in tqdm(kept, desc="prepare_nuscenes", unit="seq"):
        n_frames += _write_sequence(cfg, nusc, out, seq)
        frames = [str(sd["timestamp"]) for sd in seq.records]
        if seq.role == "md4all":
            split_lists.add(nk.MD4ALL_SPLITS[nk.md4all_condition(seq.scene["description"])], seq.name, frames)
        elif seq.role == "train":
            split_lists.add_train(seq.condition, seq.name, frames)
        else:
            split = "night_val" if seq.role == "val" else f"{seq.condition}_test"
            split_lists.add(split, seq.name, [frames[i] for i in seq.eval_index])
    summary = {"version": cfg.version, "sequences": len(kept), "frames": n_frames, **notes, "skipped": skipped}
    return prepared.finish_prepared(
        out, cfg, split_lists, summary,
        source=f"nuScenes {cfg.version} {cfg.camera} via nuscenes-devkit {nk.DEVKIT_VERSION}",
        notes=(f"resize {cfg.resize_width}x{cfg.resize_height} then crop at ({cfg.crop_left}, {cfg.crop_top}); "
               f"GT: LIDAR_TOP projected (nearest point per pixel, min depth {cfg.min_depth_m} m); "
               f"splits: {notes['protocol']}; night_val scenes {notes['night_val_scenes']}"),
        start=start)

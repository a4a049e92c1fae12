"""Stage ``generate``: render SynthNight, the procedural night/day street benchmark.

Real night datasets cannot be downloaded here, so the project renders its own: a street
world per sequence (road with markings and kerbs, facades with windows, parked and moving
cars, lamp posts, trees, clutter), seen from a forward-driving car at 1.5 m, rendered by day
and by night in two looks (``nuscenes``: black, headlight-lit; ``robotcar``: orange sodium
lamps with halos), with dense depth, 32-beam LiDAR, exposure regions, moving-object masks and
poses as ground truth. See :mod:`stages.datasets.synthnight` for the renderer.

Outputs:

* ``out_dir``: the dataset in the schema of :mod:`stages.datasets.schema` (dataset.json name
  ``synthnight``, ``depth_cap_m`` from the config). Sequences are named ``<split>_<nnn>``;
  splits are disjoint in sequences; the train split files list only frames with both
  neighbours (-1, +1); every night sequence (night_train, night_val, night_test) carries the
  matched day rendering (``day_rgb``) of every frame: night_train's train the oracle row (the
  night recipe on the day views of the same frames), the others validate and score it.
* ``figures_dir``: ``contact_sheet.png`` (rows of examples: day, night, dense depth, sparse
  depth, regions), ``realism.json`` and ``realism.md`` (SynthNight night statistics per look
  beside the ranges measured on real frames).

Resume: each sequence's files end with a ``.done`` marker holding its full job; a re-run
skips sequences whose marker matches and re-renders the rest, so an interrupted run finishes
with the same bytes as an uninterrupted one.

Profiles: the defaults below are the ``default`` profile (96 x 320, about 2000 frames, about
two minutes on 2 cores). The smoke setting the tests use is :data:`SMOKE`
(48 x 160, 2 sequences x 6 frames per split, 1 worker).
"""
from __future__ import annotations

import dataclasses
import os
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from tqdm import tqdm

from stages import io
from stages.config import ConfigError, build
from stages.datasets import realism, schema
from stages.datasets.synthnight.determinism import (baseline_spawn_environment, check_manifest,
                                                    pin_render_process)
from stages.datasets.synthnight.sequence import DONE_MARKER, SequenceJob, render_sequence
from stages.imaging import luminance

SECTION = "generate"
# seed component per split, so adding sequences to one split leaves the others unchanged
SPLIT_CODES = {"day_train": 1, "night_train": 2, "night_val": 3, "night_test": 4, "day_test": 5}
TRAIN_SPLITS = ("day_train", "night_train")
MATCHED_DAY_SPLITS = ("night_train", "night_val", "night_test")


@dataclass(frozen=True)
class GenerateConfig:
    """Section ``generate`` of params.yaml (defaults: the default profile)."""

    seed: int = field(default=0, metadata={"min": 0, "help": "dataset seed; sequence i of a split is seeded by (seed, split, i)"})
    height: int = field(default=96, metadata={"min": 16, "max": 1024, "help": "image height, pixels"})
    width: int = field(default=320, metadata={"min": 16, "max": 2048, "help": "image width, pixels"})
    fps: float = field(default=10.0, metadata={"gt": 0, "max": 60, "help": "frames per second"})
    speed_mps: tuple[float, float] = field(default=(6.0, 11.0), metadata={"min": 0.5, "max": 30.0, "help": "(min, max) ego speed, m/s"})
    day_train_sequences: int = field(default=8, metadata={"min": 1, "help": "sequences in day_train"})
    night_train_sequences: int = field(default=8, metadata={"min": 1, "help": "sequences in night_train"})
    night_val_sequences: int = field(default=2, metadata={"min": 1, "help": "sequences in night_val"})
    night_test_sequences: int = field(default=4, metadata={"min": 1, "help": "sequences in night_test"})
    day_test_sequences: int = field(default=2, metadata={"min": 1, "help": "sequences in day_test"})
    train_frames: int = field(default=80, metadata={"min": 3, "max": 10000, "help": "frames per train sequence (split files list frames 1..N-2)"})
    eval_frames: int = field(default=50, metadata={"min": 1, "max": 10000, "help": "frames per val/test sequence"})
    robotcar_share: float = field(default=0.5, metadata={"min": 0.0, "max": 1.0, "help": "share of night sequences with the robotcar look (the rest: nuscenes), spread evenly"})
    curvature_max: float = field(default=1.0 / 150.0, metadata={"min": 0.0, "max": 0.02, "help": "largest road curvature, 1/m"})
    max_depth_m: float = field(default=250.0, metadata={"gt": 0, "help": "dense depth beyond this is stored as 0 (unknown)"})
    depth_cap_m: float = field(default=40.0, metadata={"gt": 0, "help": "evaluation cap written to dataset.json, metres"})
    lidar_beams: int = field(default=32, metadata={"min": 2, "max": 256, "help": "LiDAR beams over -30.67..+10.67 deg"})
    lidar_azimuth_step_deg: float = field(default=0.3, metadata={"min": 0.05, "max": 5.0, "help": "LiDAR azimuth resolution, degrees"})
    workers: int = field(default=2, metadata={"min": 1, "max": 64, "help": "parallel render processes"})
    contact_rows: int = field(default=4, metadata={"min": 1, "max": 16, "help": "example rows in the contact sheet"})
    realism_stride: int = field(default=5, metadata={"min": 1, "help": "every n-th night frame enters the realism statistics"})

    def validate(self, section: str) -> None:
        lo, hi = self.speed_mps
        if lo > hi:
            raise ConfigError(f"{section}.speed_mps: min {lo} exceeds max {hi}")


# The smoke profile the tests use: seconds, not minutes.
SMOKE = dict(height=48, width=160, day_train_sequences=2, night_train_sequences=2, night_val_sequences=2,
             night_test_sequences=2, day_test_sequences=2, train_frames=6, eval_frames=6, workers=1,
             contact_rows=2, realism_stride=1)


def smoke_config(**overrides) -> GenerateConfig:
    """:data:`SMOKE` as a validated config, with ``overrides``."""
    return build(GenerateConfig, {**SMOKE, **overrides}, SECTION)


def plan(cfg: GenerateConfig) -> list[SequenceJob]:
    """Every sequence to render, in split order."""
    counts = {
        "day_train": cfg.day_train_sequences, "night_train": cfg.night_train_sequences,
        "night_val": cfg.night_val_sequences, "night_test": cfg.night_test_sequences,
        "day_test": cfg.day_test_sequences,
    }
    jobs = []
    for split, n in counts.items():
        night = split.startswith("night")
        for i in range(n):
            # Bresenham spread: the robotcar sequences are evenly interleaved with nuscenes ones
            robotcar = int(np.floor((i + 1) * cfg.robotcar_share + 1e-9) - np.floor(i * cfg.robotcar_share + 1e-9)) == 1
            jobs.append(SequenceJob(
                name=f"{split}_{i:03d}", split=split, split_code=SPLIT_CODES[split], index=i, seed=cfg.seed,
                condition="night" if night else "day", look=("robotcar" if robotcar else "nuscenes") if night else "",
                frames=cfg.train_frames if split in TRAIN_SPLITS else cfg.eval_frames,
                height=cfg.height, width=cfg.width, fps=cfg.fps, speed_mps=tuple(cfg.speed_mps),
                curvature_max=cfg.curvature_max, with_day=split in MATCHED_DAY_SPLITS,
                max_depth_m=cfg.max_depth_m, lidar_beams=cfg.lidar_beams,
                lidar_azimuth_step_deg=cfg.lidar_azimuth_step_deg,
            ))
    return jobs


def _prepare_out_dir(root: Path, keep: set[str]) -> None:
    """Mark ``root`` as being built and remove everything but the sequences in ``keep``.

    Like :func:`schema.reset_dataset_dir`, refuses a non-empty folder that is not a dataset
    (no dataset.json, no build marker), but keeps finished sequences for the resume.
    """
    if root.exists() and not root.is_dir():
        raise schema.SchemaError(f"output path exists and is not a folder: {root}")
    if root.is_dir() and any(root.iterdir()):
        if not ((root / "dataset.json").is_file() or (root / schema.BUILDING_MARKER).is_file()):
            raise schema.SchemaError(
                f"refusing to overwrite {root}: it is not empty and holds no dataset.json "
                f"(not a dataset written by this project)")
    root.mkdir(parents=True, exist_ok=True)
    io.write_text(root / schema.BUILDING_MARKER, "build in progress\n")
    (root / "dataset.json").unlink(missing_ok=True)
    for child in root.iterdir():
        if child.name in (schema.BUILDING_MARKER, "sequences"):
            continue
        shutil.rmtree(child) if child.is_dir() else child.unlink()
    seq_dir = root / "sequences"
    if seq_dir.is_dir():
        for child in seq_dir.iterdir():
            if child.name not in keep:
                shutil.rmtree(child) if child.is_dir() else child.unlink()


def _render_all(jobs: list[SequenceJob], root: Path, workers: int) -> list[dict]:
    """Render ``jobs`` in ``workers`` spawned processes (one for ``workers`` 1) whose numpy, libm,
    OpenBLAS, torch and OpenCV run their x86-64 baseline code (no SIMD dispatch), so that every
    CPU type renders the same bytes (:mod:`stages.datasets.synthnight.determinism`)."""
    total = sum(j.frames for j in jobs)
    results = []
    with tqdm(total=total, desc="generate", unit="frame") as bar:
        # longest first, for a balanced finish
        order = sorted(jobs, key=lambda j: -j.frames * (2 if j.with_day else 1))
        with baseline_spawn_environment(), ProcessPoolExecutor(
                max_workers=max(1, workers), mp_context=get_context("spawn"), initializer=pin_render_process) as pool:
            futures = [pool.submit(render_sequence, job, root) for job in order]
            for fut in as_completed(futures):
                res = fut.result()
                bar.update(res["frames"])
                results.append(res)
        results.sort(key=lambda r: r["name"])
    return results


def _write_splits(root: Path, jobs: list[SequenceJob]) -> None:
    for split in schema.SPLITS:
        entries = []
        for job in jobs:
            if job.split != split:
                continue
            frames = range(1, job.frames - 1) if split in TRAIN_SPLITS else range(job.frames)
            entries += [(job.name, f"{i:06d}") for i in frames]
        schema.write_split(root, split, entries)


def realism_report(root: Path, jobs: list[SequenceJob], stride: int) -> dict:
    """Grayscale statistics of the night frames per look (read back from disk) beside the
    ranges measured on real frames."""
    reader = schema.DatasetReader(root) if (root / "dataset.json").is_file() else None
    per_look: dict[str, list[dict]] = {}
    for job in jobs:
        if job.condition != "night":
            continue
        for i in range(0, job.frames, stride):
            path = root / "sequences" / job.name / "rgb" / f"{i:06d}.png"
            rgb = reader.rgb(job.name, f"{i:06d}") if reader else io.read_png(path)
            per_look.setdefault(job.look, []).append(realism.image_statistics(luminance(rgb)))
    report = {"definition": realism.DEFINITION, "looks": {}}
    for look, stats in sorted(per_look.items()):
        summary = realism.summarise(stats)
        within = realism.check_against_reference(summary, look)
        frame_pass = float(np.mean([all(realism.check_against_reference(s, look).values()) for s in stats]))
        report["looks"][look] = {
            "frames": len(stats),
            "median_over_frames": summary,
            "real_range": {k: list(v) for k, v in realism.REAL_NIGHT_REFERENCE[look].items()},
            "accepted_range": {k: list(v) for k, v in realism.reference_bounds(look).items()},
            "within": within,
            "all_within": all(within.values()),
            "share_of_frames_all_within": frame_pass,
        }
    return report


def _realism_markdown(report: dict) -> str:
    lines = ["# SynthNight realism: night grayscale statistics per look", "",
             report["definition"], "",
             "SynthNight value = median over the sampled night frames; real range = min..max over the "
             "real frames of docs/synthnight.md; accepted = real range widened by the margin "
             "(stages/datasets/realism.py).", ""]
    for look, r in report["looks"].items():
        lines += [f"## {look} ({r['frames']} frames; all within: {r['all_within']}; "
                  f"frames with every statistic within: {r['share_of_frames_all_within']:.0%})", "",
                  "| statistic | SynthNight | real range | accepted | within |", "|---|---|---|---|---|"]
        for k in realism.STATS:
            lo, hi = r["real_range"][k]
            alo, ahi = r["accepted_range"][k]
            lines.append(f"| {k} | {r['median_over_frames'][k]:.4f} | {lo:.4f}..{hi:.4f} | "
                         f"{alo:.4f}..{ahi:.4f} | {'yes' if r['within'][k] else 'NO'} |")
        lines.append("")
    return "\n".join(lines)


def contact_sheet(root: Path, jobs: list[SequenceJob], path: Path, rows: int, cap_m: float) -> None:
    """Rows of examples from night_test (both looks when present): matched day, night,
    dense depth, sparse depth (dilated to be visible) and exposure regions."""
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    reader = schema.DatasetReader(root)
    pool = [j for j in jobs if j.split == "night_test"] or [j for j in jobs if j.condition == "night"]
    # alternate looks, then walk through frames of the sequences
    picks = []
    for r in range(rows):
        job = pool[r % len(pool)]
        frame = f"{(job.frames // 2 + 7 * (r // len(pool))) % job.frames:06d}"
        picks.append((job, frame))
    cols = ["day (matched)", "night", "dense depth", "LiDAR depth", "regions"]
    fig, axes = plt.subplots(rows, len(cols), figsize=(3.2 * len(cols), 1.15 * rows * 3.2 * reader.info.height
                                                          / reader.info.width + 0.4), squeeze=False)
    for r, (job, frame) in enumerate(picks):
        day = reader.day_rgb(job.name, frame) if reader.has(job.name, "day_rgb") else np.zeros_like(reader.rgb(job.name, frame))
        lidar = reader.lidar(job.name, frame)
        lidar_vis = cv2.dilate(lidar, np.ones((2, 2), np.uint8))
        panels = [day, reader.rgb(job.name, frame), reader.depth(job.name, frame),
                  np.ma.masked_equal(lidar_vis, 0.0), reader.regions(job.name, frame)]
        for c, img in enumerate(panels):
            ax = axes[r, c]
            if c in (2, 3):
                ax.set_facecolor("black")
                ax.imshow(np.ma.masked_equal(img, 0.0) if c == 2 else img, cmap="magma_r", vmin=0, vmax=cap_m,
                          interpolation="nearest")
            elif c == 4:
                ax.imshow(img, cmap="viridis", vmin=0, vmax=2, interpolation="nearest")
            else:
                ax.imshow(img, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(cols[c], fontsize=9)
            if c == 0:
                ax.set_ylabel(f"{job.look}\n{job.name[len(job.split) + 1:]}/{frame}", fontsize=7)
    fig.suptitle(f"SynthNight: depth colour 0..{cap_m:g} m (black: unknown); regions 0 normal / 1 under / 2 over",
                 fontsize=9)
    fig.tight_layout()
    with io.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png", metadata={"Software": None})
    plt.close(fig)


def run(cfg: GenerateConfig, out_dir: str | os.PathLike, figures_dir: str | os.PathLike) -> dict:
    """Render the dataset into ``out_dir`` and the figures into ``figures_dir``.

    Returns:
        A summary: sequences, frames, how many sequences were rendered or skipped (resume),
        the wall time, and per look whether the realism statistics are within range.
    """
    if not isinstance(cfg, GenerateConfig):
        raise TypeError(f"generate.run: cfg must be a GenerateConfig, got {type(cfg).__name__}")
    t0 = time.perf_counter()
    root = Path(out_dir)
    figures = Path(figures_dir)
    jobs = plan(cfg)
    # finished sequences of the same job survive; anything else (stale or half-written) goes
    done = {j.name for j in jobs if j.is_done(root)}
    _prepare_out_dir(root, keep=done)
    results = _render_all(jobs, root, cfg.workers)
    _write_splits(root, jobs)
    schema.write_dataset_info(root, schema.DatasetInfo(
        name="synthnight", source="stages/dag/generate.py (procedural renderer, stages/datasets/synthnight)",
        height=cfg.height, width=cfg.width, depth_cap_m=cfg.depth_cap_m,
        notes=("depth: camera z in metres, 0 = sky or beyond max_depth_m; lidar: 32-beam scan, 0 = no return; "
               "regions from the noise-free image (luma < 0.05 under, > 0.90 over); moving: independently "
               "moving cars; poses: camera-to-world"),
    ))
    schema.finish_dataset_dir(root)
    # the default profile's test set is the committed one on every CPU type (a mismatch raises)
    manifest_note = check_manifest(root, dataclasses.asdict(cfg))
    print(manifest_note, file=sys.stderr)  # a status line: stdout is the caller's (scripts parse it)
    figures.mkdir(parents=True, exist_ok=True)
    report = realism_report(root, jobs, cfg.realism_stride)
    io.write_json(figures / "realism.json", report)
    io.write_text(figures / "realism.md", _realism_markdown(report))
    contact_sheet(root, jobs, figures / "contact_sheet.png", cfg.contact_rows, cfg.depth_cap_m)
    return {
        "sequences": len(jobs),
        "frames": sum(j.frames for j in jobs),
        "rendered": sum(not r["skipped"] for r in results),
        "skipped": sorted(r["name"] for r in results if r["skipped"]),
        "seconds": round(time.perf_counter() - t0, 2),
        "realism_within": {look: r["all_within"] for look, r in report["looks"].items()},
        "config": dataclasses.asdict(cfg),
        "manifest": manifest_note,
    }


__all__ = ["GenerateConfig", "SMOKE", "smoke_config", "plan", "run", "realism_report", "contact_sheet",
           "DONE_MARKER"]

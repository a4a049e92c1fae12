"""Stages ``score`` and ``evaluate``: score every trained checkpoint and the sanity references
on the test splits, against dense GT and against sparse LiDAR GT wherever the dataset has them.

``score`` (one DVC stage per (variant, seed), a ``matrix:`` in dvc.yaml) scores one night
checkpoint, and ``score_day`` (one per seed) the day prior of that seed three times: on the
frames (row ``day``), on their matched day views (row ``oracle_day_views``) and on the frames
with the BatchNorm statistics of the night training frames (row ``day_night_bn``); ``evaluate`` scores
the sanity rows, then gathers the ``score`` and ``score_day`` outputs into one file per row (the
mean over seeds) and a small headline file. Both read
only checkpoints, the dataset and the params: never wall times or logs, so a checkout of
identical weights re-runs nothing.

Layout of the outputs (``<ds>`` is ``data.name``, e.g. synthnight)::

    artifacts/scores/<ds>/<variant>/seed<seed>/        stage score@<variant>-<seed>
                                                       (day, oracle_day_views, day_night_bn:
                                                        score_day@<row>-<seed>)
        metrics.json      one run: the <method>.json schema below, plus "seed" and "checkpoint"
        per_image.json    one run, image by image (below)
        predictions/      <seq>__<frame>.npy (+ .enhanced.png): the first save_predictions frames
    artifacts/metrics/<ds>/                            stage evaluate
        <method>.json     day, the oracle, every variant (mean over its seeds), the sanity rows
        per_image/<method>.json   day, the oracle and the sanity rows, image by image; for a
                          variant {"method", "dataset", "seeds": {"<seed>": its per_image.json}}
    artifacts/predictions/<ds>/                        stage evaluate: the report's figures
        index.json, <method>/<seq>__<frame>.npy (a variant's are those of its first seed)
    metrics/<ds>.json                                  stage evaluate, tracked by git (headline)

``<method>.json``::

    {"method": "steps", "dataset": "synthnight", "kind": "method" | "prior" | "oracle" | "sanity",
     "night_test": {"dense": <result>, "sparse": <result>},
     "day_test":   {"dense": <result>, "sparse": <result>},
     "skipped": {"day_test/sparse": "why"},
     "seeds": [1024, 1, 2]}              # seeded rows (variants, day, oracle): the runs averaged

where ``<result>`` is :func:`stages.evaluation.scoring.evaluate_predictions`'s dict (the 7
metrics, median-ratio statistics, per-region figures and the protocol record). For a variant
every number of ``<result>`` is the mean over its seeds and ``<result>["seed_std"]`` holds the
sample standard deviation over seeds (ddof 1, :func:`stages.evaluation.statistics.seed_summary`;
0.0 for one seed) of the 7 metrics. The current report reads these files unchanged.

``per_image.json`` (one run, or one row of ``per_image/``)::

    {"method": "steps", "seed": 1024 | null, "dataset": "synthnight",
     "night_test": {"dense": [{"seq": "night_000", "frame": "000012", "abs_rel": ..., "sq_rel",
                               "rmse", "rmse_log", "a1", "a2", "a3", "ratio", "n_pixels",
                               "regions": {"normal"|"under"|"over": {"rmse", "abs_rel",
                                                                     "n_pixels"}}}, ...],
                    "sparse": [...]},
     "day_test": {...}}

Images are in the split file's order and scored on the same frames for every method, so two
methods (or two seeds) pair image by image on (seq, frame).

``metrics/<ds>.json`` (small, tracked by git: ``dvc exp show`` / ``dvc metrics diff`` compare
experiments with it)::

    {"<first split>": {"<first GT kind>": {"day": {"abs_rel", "a1"},
                                          "<variant>": {"abs_rel", "abs_rel_std", "a1"}}}}

``abs_rel_std`` is the sample standard deviation over seeds (ddof 1; present with two seeds or
more). Every scored split also carries ``"differences"``: on its first GT kind, the chain
statistic of each pair of ``evaluate.differences``, of Table II's steps
(``evaluate.ablation_steps``) and of every A/A row ``<v>-<v>_aa``, keyed ``"<a>-<b>"``::

    "differences": {"steps-rnw": {"mean", "lo", "hi", "mde", "nu", "sigma", "sigma_pooled", "tau",
                                  "n", "n_seq", "images", "shows_target"}, ...}

(AbsRel, A - B; :meth:`stages.evaluation.statistics.ChainDifference.record`: lo/hi/mde from the
sigma pooled over all these pairs with its nu, ``sigma`` the pair's own; docs/benchmark_design.md).
``artifacts/metrics/<ds>/differences.json`` holds the same for every split and GT kind, with the
pooled sigma: ``{split: {kind: {"pooled": {"sigma", "nu"}, "pairs": {...}}}}``.

The day prior is also scored on the matched day renderings of the night frames, as the row
``oracle_day_views`` (kind "oracle"). A night variant named ``oracle_*`` (``oracle_md2`` in the
default profile: Monodepth2's night recipe, same start, steps and schedule, trained on the matched
day renderings of the night training frames, ``data.train_views: day_matched``) is scored on the
day views too (kind "oracle"): the attainable ceiling of a night method of the same budget,
the same frames with the night taken away. The row ``day_night_bn`` (kind "prior") is the day
prior on the night frames with its depth net's BatchNorm statistics re-estimated on the night
training frames and no weight changed (AdaBN): the floor a night method starts from, the part of
its gain over ``day`` that needs no training (docs/findings.md#the-night-penalty).

Two protocols (``protocols``): ``steps`` (default) scores ``splits`` with the protocol of the
section's first keys (:class:`stages.evaluation.metrics.DepthProtocol`, the RNW / STEPS
release's); ``md4all`` scores ``md4all_splits`` with md4all's (valid ``md4all_min_depth_m`` < gt <
``md4all_cap_m``: 80 m for nuScenes and 50 m for RobotCar by default, with and without median
scaling: the result's ``unscaled`` figures); ``both`` scores both sets. Each split has one
protocol, recorded in its results (``protocol.name``), so the two are never averaged together.

Methods given as functions: ``run(..., methods={"steps": predict_fn, ...})`` with
``predict_fn(batch) -> depth (B, 1, h, w)`` metres, or a dict with "depth" and "enhanced" (see
:mod:`stages.evaluation.scoring`). The sanity rows (``sanity_noisy_gt``,
``sanity_ground_plane``, ``sanity_constant``) are always scored by ``evaluate``.
"""
from __future__ import annotations

import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Mapping, Sequence

import numpy as np
import torch

from stages import io
from stages.config import ConfigError, read_params
from stages.datasets.schema import DatasetReader, check_split_names
from stages.evaluation.metrics import MD4ALL_CAP_M, MD4ALL_MIN_DEPTH_M, METRIC_NAMES, DepthProtocol
from stages.evaluation.scoring import GT_LAYERS, evaluate_split, has_gt, split_entries
from stages.evaluation.sanity import constant_predictor, ground_plane_predictor, noisy_gt_predictor
from stages.evaluation.statistics import chain_comparisons, pooled_sigma, seed_summary, seeded_values
from stages.imaging import RegionThresholds
from stages.tooling.layout import prediction_files
from stages.tooling.pipeline import (DAY_NIGHT_BN, DAY_PRIOR, ORACLE_DAY_VIEWS, ORACLE_PREFIX, seeds_of,
                                     trained_checkpoints)

METHOD_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")
GT_KEYS = {"dense": "depth_gt", "sparse": "lidar_gt"}
SANITY_NAMES = ("sanity_noisy_gt", "sanity_ground_plane", "sanity_constant")
# DAY_PRIOR ("day"): the day prior (train_day), scored on the test frames as they are;
# ORACLE_DAY_VIEWS, the same on their matched day views; DAY_NIGHT_BN, the same frames with the
# night training frames' BatchNorm statistics: their row names live with the stage paths in
# stages.tooling.pipeline, which the report reads too
#: the rows of stage score_day, each scored once per seed from that seed's day prior
DAY_ROWS = (DAY_PRIOR, ORACLE_DAY_VIEWS, DAY_NIGHT_BN)
#: the night variant whose precise-BN calibration batches give row DAY_NIGHT_BN its statistics:
#: the raw night training frames (its depth net sees them as they are)
NIGHT_STATISTICS_VARIANT = "md2"


def on_matched_day_views(predict_fn: Callable) -> Callable:
    """``predict_fn`` fed the matched day rendering of each frame (same camera, geometry and GT,
    in daylight) instead of the frame itself; frames without one (day splits) go in as they are.
    With the day prior this is the oracle row: what a model of the same budget reaches when the
    night is taken away and nothing else changes."""
    def predict(batch: Mapping[str, Any]):
        if "day_matched" in batch:
            batch = {**batch, "color": batch["day_matched"]}
        return predict_fn(batch)
    return predict


def with_night_statistics(checkpoint: str | os.PathLike, params_path: str | os.PathLike | Mapping[str, Any],
                          data_dir: str | os.PathLike, seed: int):
    """The day prior ``checkpoint`` with its depth net's BatchNorm statistics re-estimated on the
    night training frames, no weight changed (AdaBN, Li et al. 2016): row ``day_night_bn``, what
    a night method gets before any training step, the floor beside ``day``.

    The statistics are those every night run of ``seed`` validates with (precise BN over the
    same fixed batches of ``train_night.<NIGHT_STATISTICS_VARIANT>``'s training split, built from
    ``params_path`` and ``seed`` by :func:`stages.methods.training_data.calibration_inputs`), so this row and
    the night runs' first validations differ only by what training changed. Returns a
    :class:`~stages.methods.predictor.Predictor` (fast inference form, which copies the
    statistics in; the checkpoint's own net is left as it was)."""
    from stages.methods.predictor import Predictor, load_predictor
    from stages.methods.training_data import calibration_inputs
    from stages.tooling.pipeline import load_stage_config
    from stages.training.batchnorm import recalibrated_batchnorm

    plain = load_predictor(checkpoint, fast=False)
    night = load_stage_config("train_night", params_path, {"init": "scratch"}, variant=NIGHT_STATISTICS_VARIANT,
                              seed=int(seed))
    inputs = calibration_inputs(night, data_dir)
    with recalibrated_batchnorm({"depth.encoder": plain.depth.encoder}, inputs):
        return Predictor(plain.cfg, plain.depth, plain.sie, plain.denoiser, device=plain.device,
                         with_mask=plain.with_mask, info=plain.info)


@dataclass(frozen=True)
class EvaluateConfig:
    """Section ``evaluate`` of params.yaml: the protocol (see
    :class:`stages.evaluation.metrics.DepthProtocol`), the sanity rows and what to score."""

    cap_m: float | None = field(default=None, metadata={"gt": 0, "help": "GT cap, metres; null = dataset.json depth_cap_m"})
    min_depth_m: float = field(default=1e-5, metadata={"min": 0, "help": "valid GT is min_depth_m < gt < cap_m"})
    median_scaling: bool = field(default=True, metadata={"help": "per-image median scaling"})
    resize: Literal["nearest", "bilinear"] = field(default="nearest", metadata={"help": "prediction resize to GT size"})
    crop: tuple[float, float, float, float] | None = field(
        default=None, metadata={"min": 0.0, "max": 1.0, "help": "(top, bottom, left, right) fractions, or null"})
    clip: bool = field(default=True, metadata={"help": "clip the scaled prediction to [min_depth_m, cap_m]"})
    region_min_pixels: int = field(default=1, metadata={"min": 1, "help": "fewest valid pixels to score a region"})
    under_max: float = field(default=RegionThresholds.under_max, metadata={"min": 0, "max": 1, "help": "luma < this: under-exposed (unlabelled data)"})
    over_min: float = field(default=RegionThresholds.over_min, metadata={"min": 0, "max": 1, "help": "luma > this: over-exposed (unlabelled data)"})
    camera_height_m: float = field(default=1.5, metadata={"gt": 0, "help": "ground-plane reference: camera height, metres"})
    ground_far_m: float | None = field(default=None, metadata={"gt": 0, "help": "ground-plane reference: depth above the horizon; null = cap"})
    constant_depth_m: float = field(default=10.0, metadata={"gt": 0, "help": "constant reference depth, metres"})
    noise_sigma: float = field(default=0.1, metadata={"min": 0, "help": "noisy-GT reference: log-normal sigma"})
    noise_seed: int = field(default=0, metadata={"help": "noisy-GT reference: seed"})
    splits: tuple[str, ...] = field(default=("night_test", "day_test"), metadata={"help": "splits to score"})
    gt_kinds: tuple[str, ...] = field(default=("dense", "sparse"), metadata={"help": "GT kinds to score where present"})
    max_images: int = field(default=0, metadata={"min": 0, "help": "first N frames of each split (0 = all)"})
    save_predictions: int = field(default=4, metadata={"min": 0, "help": "frames of the first split saved for the report"})
    protocols: Literal["steps", "md4all", "both"] = field(default="steps", metadata={
        "help": "steps: score `splits` with the protocol above; md4all: score `md4all_splits` with md4all's; both"})
    md4all_splits: tuple[str, ...] = field(
        default=("md4all_night_val", "md4all_day_val", "md4all_rain_val", "md4all_night_test", "md4all_day_test"),
        metadata={"help": "splits of the md4all protocol (those the dataset lacks, or lists empty, are skipped)"})
    md4all_cap_m: float | None = field(default=None, metadata={
        "gt": 0, "help": "md4all GT cap, metres; null = by dataset: 80 nuScenes, 50 RobotCar"})
    md4all_min_depth_m: float = field(default=MD4ALL_MIN_DEPTH_M, metadata={"min": 0, "help": "md4all: valid GT is min < gt < cap"})
    md4all_crop: tuple[float, float, float, float] | None = field(default=None, metadata={
        "min": 0.0, "max": 1.0, "help": "md4all: (top, bottom, left, right) fractions of the stored frame, or null"})
    differences: tuple[tuple[str, str], ...] = field(
        default=(("steps", "rnw"), ("rnw", "md2"), ("steps", "md2"), ("he", "md2"), ("md2", "oracle_md2")),
        metadata={"help": "variant pairs (A, B) whose chain statistic of A - B goes to metrics/<ds>.json "
                          "(differences); absent variants are skipped, every A/A row <v>-<v>_aa is added"})
    ablation_steps: tuple[str, ...] = field(
        default=("rnw", "steps_separate", "steps_nomask", "steps_mh", "steps", "steps_denoise"),
        metadata={"help": "Table II's variants in order: each present one against the previous present one "
                          "goes to differences too"})

    def validate(self, section: str) -> None:
        bad = [k for k in self.gt_kinds if k not in GT_LAYERS]
        if bad or not self.gt_kinds:
            raise ConfigError(f"{section}.gt_kinds: {list(self.gt_kinds)} must be a non-empty subset of {sorted(GT_LAYERS)}")
        if not self.splits:
            raise ConfigError(f"{section}.splits: give at least one split")
        check_split_names(self.splits, f"{section}.splits")
        self.thresholds().validate(section)
        self.protocol(self.cap_m or 40.0).validate(section)
        both = sorted(set(self.splits) & set(self.md4all_splits)) if self.protocols == "both" else []
        if both:
            raise ConfigError(f"{section}.md4all_splits: {both} are in splits too (one split, one protocol)")
        if self.protocols != "steps":
            if not self.md4all_splits:
                raise ConfigError(f"{section}.md4all_splits: give at least one split for protocols {self.protocols}")
            self.md4all_protocol(self.md4all_cap_m or 80.0).validate(f"{section}.md4all_*")

    def scored_splits(self) -> tuple[str, ...]:
        """The splits ``protocols`` scores, STEPS's first."""
        return {"steps": self.splits, "md4all": self.md4all_splits,
                "both": self.splits + self.md4all_splits}[self.protocols]

    def md4all_protocol(self, cap_m: float) -> DepthProtocol:
        """md4all's protocol: min_depth < gt < cap, median scaling and the unscaled figures."""
        return DepthProtocol(cap_m=float(cap_m), min_depth_m=self.md4all_min_depth_m, median_scaling=True,
                             resize=self.resize, crop=self.md4all_crop, clip=self.clip,
                             region_min_pixels=self.region_min_pixels, name="md4all", unscaled=True)

    def protocol_for(self, split: str, reader: DatasetReader) -> DepthProtocol:
        """The protocol of ``split``: md4all's for a split of ``md4all_splits`` (its cap from
        ``md4all_cap_m`` or the dataset's source), the STEPS protocol otherwise."""
        if split not in self.md4all_splits or self.protocols == "steps":
            return self.protocol(reader.info.depth_cap_m)
        if self.md4all_cap_m is not None:
            return self.md4all_protocol(self.md4all_cap_m)
        entries = reader.split(split)
        source = reader.meta(entries[0][0]).extra.get("source") if entries else None
        if source not in MD4ALL_CAP_M:
            raise ConfigError(f"evaluate.md4all_cap_m: null, and {reader.root} (sequence source {source!r}) is not "
                              f"one of {sorted(MD4ALL_CAP_M)}: give the cap")
        return self.md4all_protocol(MD4ALL_CAP_M[source])

    def protocol(self, dataset_cap_m: float) -> DepthProtocol:
        """The protocol, with the dataset's cap unless ``cap_m`` is set."""
        return DepthProtocol(
            cap_m=float(self.cap_m if self.cap_m is not None else dataset_cap_m),
            min_depth_m=self.min_depth_m, median_scaling=self.median_scaling, resize=self.resize,
            crop=self.crop, clip=self.clip, region_min_pixels=self.region_min_pixels,
        )

    def thresholds(self) -> RegionThresholds:
        return RegionThresholds(under_max=self.under_max, over_min=self.over_min)


def sanity_methods(cfg: EvaluateConfig, protocol: DepthProtocol, gt_kind: str) -> dict[str, Callable]:
    """The three reference predictors for one GT kind (the noisy one perturbs that GT)."""
    far = cfg.ground_far_m if cfg.ground_far_m is not None else protocol.cap_m
    return {
        "sanity_noisy_gt": noisy_gt_predictor(cfg.noise_sigma, GT_KEYS[gt_kind], cfg.noise_seed),
        "sanity_ground_plane": ground_plane_predictor(cfg.camera_height_m, far),
        "sanity_constant": constant_predictor(cfg.constant_depth_m),
    }


class _Saver:
    """Keeps the raw predictions of the first ``n`` frames of a split for the report."""

    def __init__(self, root: Path, method: str, frames: set[tuple[str, str]]):
        self.root, self.method, self.frames = root, method, frames

    def __call__(self, seq: str, frame: str, batch: dict, depth: torch.Tensor, enhanced: torch.Tensor | None) -> None:
        if (seq, frame) not in self.frames:
            return
        depth_file, enhanced_file = prediction_files(self.root, self.method, seq, frame)
        io.write_npy(depth_file, depth[0].numpy().astype(np.float32))
        if enhanced is not None:
            img = (enhanced.clamp(0, 1).permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            io.write_png(enhanced_file, img)


HEADLINE_METRICS = ("abs_rel", "a1")
#: artifacts/metrics/<ds>/differences.json: :func:`differences` on every split and GT kind
DIFFERENCES_FILE = "differences.json"


def _kind(name: str) -> str:
    """"sanity" (reference predictors), "prior" (the day prior, as it is or with the night
    frames' BatchNorm statistics), "oracle" (a row named
    ``oracle_*``: the day prior, or a variant trained, on the matched day views) or "method"
    (a night variant, or a method given to ``evaluate``)."""
    if name in SANITY_NAMES:
        return "sanity"
    if name.startswith(ORACLE_PREFIX):
        return "oracle"
    return "prior" if name in (DAY_PRIOR, DAY_NIGHT_BN) else "method"


def _check_names(methods: Mapping[str, Any]) -> None:
    for name in methods:
        if not METHOD_NAME.match(name) or name.startswith("sanity_"):
            raise ValueError(f"evaluate: method name {name!r} must match {METHOD_NAME.pattern} and not start with 'sanity_'")


def _jobs(cfg: EvaluateConfig, reader: DatasetReader) -> tuple[list[tuple[str, list[str]]], dict[str, str]]:
    """The (split, GT kinds present) pairs to score and what is skipped (a split without a
    split file, a GT kind the dataset lacks). A listed split whose file is empty is an error:
    scoring nothing would let the report go out without its main table."""
    jobs: list[tuple[str, list[str]]] = []
    skipped: dict[str, str] = {}
    for split in cfg.scored_splits():
        split_file = reader.root / "splits" / f"{split}.txt"
        if not split_file.is_file():
            skipped[split] = f"no split file {split_file}"
            continue
        entries = split_entries(reader, split, cfg.max_images)
        if not entries and split in cfg.md4all_splits and cfg.protocols != "steps":
            # a version without scenes of one condition (v1.0-mini has no rain) lists none
            skipped[split] = f"{split_file} lists no frames"
            continue
        if not entries:
            raise ValueError(f"evaluate: {split_file} lists no frames (evaluate.splits names {split!r}); "
                             "re-run the dataset's generate/prepare stage or drop the split")
        kinds = []
        for kind in cfg.gt_kinds:
            if has_gt(reader, entries, kind):
                kinds.append(kind)
            else:
                skipped[f"{split}/{kind}"] = f"dataset {reader.info.name} has no '{GT_LAYERS[kind]}' layer for {split}"
        if kinds:
            jobs.append((split, kinds))
    if not jobs:
        raise ValueError(f"evaluate: nothing to score in {reader.root} ({skipped})")
    return jobs, skipped


def _image_record(image: Mapping[str, Any]) -> dict:
    """One per-image row: the frame, the 7 metrics, the median ratio and the region figures."""
    regions = {r: {k: v[k] for k in ("rmse", "abs_rel", "n_pixels")} for r, v in image.get("regions", {}).items()}
    return {"seq": image["seq"], "frame": image["frame"], **{k: image[k] for k in METRIC_NAMES},
            "ratio": image["ratio"], "n_pixels": image["n_pixels"], "regions": regions}


def _score_methods(cfg: EvaluateConfig, reader: DatasetReader, methods: Mapping[str, Callable],
                   pred_root: Path | None, progress: bool, sanity: bool
                   ) -> tuple[dict[str, dict], dict[str, dict], list[tuple[str, list[str]]], dict[str, str], list[str]]:
    """Score ``methods`` (and the sanity rows when ``sanity``) on every (split, GT kind).

    Returns:
        (files {name: <method>.json data}, per_image {name: {split: {kind: [rows]}}}, jobs,
        skipped, scored ["name split kind", ...]). Predictions of the first split's first
        ``save_predictions`` frames go to ``pred_root/<name>/`` when ``pred_root`` is given.
    """
    thresholds = cfg.thresholds()
    jobs, skipped = _jobs(cfg, reader)
    save_split = jobs[0][0]
    save_frames = set(split_entries(reader, save_split, cfg.save_predictions)) if cfg.save_predictions else set()
    saved: set[str] = set()
    names = (list(SANITY_NAMES) if sanity else []) + list(methods)
    files: dict[str, dict] = {}
    per_image: dict[str, dict] = {}
    scored = []
    for split, kinds in jobs:
        protocol = cfg.protocol_for(split, reader)
        # The noisy-GT reference perturbs the GT it is scored against, so it runs once per
        # GT kind; every other predictor runs once per frame and is scored against all kinds.
        runs = []
        if sanity:
            runs += [("sanity_noisy_gt", sanity_methods(cfg, protocol, k)["sanity_noisy_gt"], [k]) for k in kinds]
        fixed = {**(sanity_methods(cfg, protocol, kinds[0]) if sanity else {}), **methods}
        runs += [(name, fixed[name], kinds) for name in names if name != "sanity_noisy_gt"]
        for name, fn, run_kinds in runs:
            saver = None
            if pred_root is not None and save_frames and split == save_split and name not in saved:
                saver = _Saver(pred_root, name, save_frames)
                saved.add(name)
            results = evaluate_split(
                reader, split, fn, protocol, run_kinds, name, max_images=cfg.max_images,
                region_thresholds=thresholds, on_prediction=saver, progress=progress, keep_images=True,
            )
            entry = files.setdefault(name, {"method": name, "dataset": reader.info.name,
                                            "kind": _kind(name)})
            for kind, result in results.items():
                images = result.pop("images")
                per_image.setdefault(name, {}).setdefault(split, {})[kind] = [_image_record(i) for i in images]
                entry.setdefault(split, {})[kind] = result
                scored.append(f"{name} {split} {kind}")
    for name in names:
        data = files[name]
        data = {"method": data["method"], "dataset": data["dataset"], "kind": data["kind"],
                **{split: {k: data[split][k] for k in kinds} for split, kinds in jobs}}
        if skipped:
            data["skipped"] = dict(skipped)
        files[name] = data
        per_image[name] = {split: {k: per_image[name][split][k] for k in kinds} for split, kinds in jobs}
    return files, per_image, jobs, skipped, sorted(scored)


def _per_image_file(name: str, seed: int | None, dataset: str, rows: Mapping[str, Any]) -> dict:
    return {"method": name, "seed": seed, "dataset": dataset, **rows}


def score(
    cfg: EvaluateConfig,
    data_dir: str | os.PathLike,
    checkpoint: str | os.PathLike,
    out_dir: str | os.PathLike,
    method: str,
    seed: int,
    progress: bool = False,
    params_path: str | os.PathLike | Mapping[str, Any] | None = None,
) -> dict:
    """Stages ``score`` and ``score_day``: one trained checkpoint (one (variant, seed), or the
    day prior of one seed) on every split and GT kind; writes ``out_dir/{metrics.json,
    per_image.json, predictions/}`` (module docstring). An oracle row (``method``
    ``oracle_day_views``, or a variant ``oracle_*`` trained on the day views) feeds the
    checkpoint the matched day views (:func:`on_matched_day_views`); row ``day_night_bn`` scores
    the day prior with the night training frames' BatchNorm statistics
    (:func:`with_night_statistics`, which needs ``params_path``).

    Args:
        cfg: the validated ``evaluate`` section (the same protocol as ``evaluate``).
        data_dir: dataset root in the schema.
        checkpoint: the run's ``best.pt`` (stages.dag.train output).
        out_dir: this run's folder, e.g. artifacts/scores/<ds>/<variant>/seed<seed>.
        method: the variant's name (or ``day`` / ``oracle_day_views`` / ``day_night_bn`` for a
            day prior); seed: the run's engine seed (from the DAG's seeds matrix).
        progress: tqdm bars.
        params_path: the params (file or mapping) of the night runs: row ``day_night_bn``
            rebuilds their calibration batches from it; unused by every other row.

    Returns:
        {"method", "seed", "checkpoint", "headline": abs_rel on the first split's first GT kind}.
    """
    from stages.methods.predictor import load_predictor

    _check_names({method: None})
    reader = DatasetReader(data_dir)
    out_dir = Path(out_dir)
    if method == DAY_NIGHT_BN:
        if params_path is None:
            raise ValueError(f"score: row {DAY_NIGHT_BN} needs params_path (the night runs' params, for their "
                             "calibration batches)")
        predictor = with_night_statistics(checkpoint, params_path, data_dir, seed)
    else:
        predictor = load_predictor(checkpoint)
    if method.startswith(ORACLE_PREFIX):
        predictor = on_matched_day_views(predictor)
    files, per_image, jobs, _, _ = _score_methods(
        cfg, reader, {method: predictor}, out_dir / "predictions", progress, sanity=False)
    data = {**files[method], "seed": int(seed), "checkpoint": str(checkpoint)}
    io.write_json(out_dir / "metrics.json", data)
    io.write_json(out_dir / "per_image.json", _per_image_file(method, int(seed), reader.info.name, per_image[method]))
    split, kinds = jobs[0]
    return {"method": method, "seed": int(seed), "checkpoint": str(checkpoint),
            "headline": data[split][kinds[0]]["abs_rel"]}


def mean_over_seeds(runs: Sequence[Mapping[str, Any]]) -> dict:
    """One variant's ``<method>.json`` from its runs' ``metrics.json`` (same splits and GT
    kinds): every number of each ``<result>`` averaged over the runs, ``seed_std`` (the sample
    std, ddof 1, of :func:`~stages.evaluation.statistics.seed_summary`) of the 7 metrics, other values from the first run; a region scored in only some runs keeps the
    runs that have it (its ``None`` figures stay ``None`` when no run has them).

    Raises:
        ValueError: no runs, or runs that disagree on the splits / GT kinds they scored.
    """
    if not runs:
        raise ValueError("mean_over_seeds: no runs")
    first = runs[0]
    layout = {k: sorted(v) for k, v in first.items() if isinstance(v, Mapping) and k not in ("skipped",)}
    for r in runs[1:]:
        other = {k: sorted(v) for k, v in r.items() if isinstance(v, Mapping) and k not in ("skipped",)}
        if other != layout:
            raise ValueError(f"mean_over_seeds: {first.get('method')} seed {r.get('seed')} scored {other}, "
                             f"seed {first.get('seed')} scored {layout}")

    def mean(values: list) -> Any:
        present = [v for v in values if v is not None]
        if all(isinstance(v, Mapping) for v in present) and present:
            keys = [k for k in present[0] if all(k in v for v in present)]
            return {k: mean([v[k] for v in present]) for k in keys}
        if present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
            m = float(np.mean(present))
            return int(round(m)) if all(isinstance(v, int) for v in present) and m == int(m) else m
        return values[0]

    out = {"method": first["method"], "dataset": first["dataset"], "kind": first["kind"]}
    for split, kinds in layout.items():
        out[split] = {}
        for kind in kinds:
            results = [r[split][kind] for r in runs]
            merged = mean(results)
            merged["protocol"] = dict(results[0]["protocol"])
            merged["seed_std"] = {m: seed_summary([r[m] for r in results]).std for m in METRIC_NAMES}
            out[split][kind] = merged
    if "skipped" in first:
        out["skipped"] = dict(first["skipped"])
    out["seeds"] = [r["seed"] for r in runs]
    return out


def difference_pairs(cfg: EvaluateConfig, variants: Sequence[str]) -> list[tuple[str, str]]:
    """``cfg.differences`` and Table II's steps (each present ``cfg.ablation_steps`` variant
    against the previous present one), in that order, once each; the A/A rows are added by
    :func:`~stages.evaluation.statistics.chain_comparisons`."""
    pairs = [tuple(p) for p in cfg.differences]
    present = [v for v in cfg.ablation_steps if v in variants]
    for b, a in zip(present, present[1:]):
        if (a, b) not in pairs:
            pairs.append((a, b))
    return pairs


def differences(cfg: EvaluateConfig, seeded_rows: Mapping[str, Mapping[str, Any]],
                jobs: Sequence[tuple[str, Sequence[str]]]) -> dict:
    """The chain statistic of every difference pair on every (split, GT kind):
    ``{split: {kind: {"pooled": {"sigma", "nu"}, "pairs": {"<a>-<b>": record}}}}`` with the
    records of :meth:`~stages.evaluation.statistics.ChainDifference.record`, sigma pooled over
    all pairs of that split and kind and the A/A rows (docs/benchmark_design.md).

    Args:
        seeded_rows: variant -> seed name -> that run's per_image.json.
        jobs: the (split, GT kinds) scored.
    """
    per_image = {v: {"seeds": by_seed} for v, by_seed in seeded_rows.items()}
    out: dict[str, dict] = {}
    for split, kinds in jobs:
        for kind in kinds:
            runs = seeded_values(per_image, split, kind)
            found = chain_comparisons(runs, difference_pairs(cfg, list(runs)))
            sigma, nu = pooled_sigma([(d.sigma, d.n) for d in found.values() if d.sigma is not None])
            out.setdefault(split, {})[kind] = {
                "pooled": {"sigma": None if sigma is None else round(sigma, 5), "nu": nu},
                "pairs": {k: d.record() for k, d in found.items()}}
    return out


def headline(files: Mapping[str, Mapping[str, Any]], split: str, kind: str) -> dict:
    """The small git-tracked metrics file: ``{split: {kind: {method: {abs_rel[, abs_rel_std], a1}}}}``
    for every non-sanity row (``abs_rel_std`` for variants with two seeds or more)."""
    rows = {}
    for name, data in files.items():
        if data["kind"] == "sanity":
            continue
        result = data[split][kind]
        row = {"abs_rel": result["abs_rel"]}
        if len(data.get("seeds", [])) > 1:
            row["abs_rel_std"] = result["seed_std"]["abs_rel"]
        row.update({m: result[m] for m in HEADLINE_METRICS if m != "abs_rel"})
        rows[name] = {k: round(float(v), 5) for k, v in row.items()}
    return {split: {kind: rows}}


def run(
    cfg: EvaluateConfig,
    data_dir: str | os.PathLike,
    metrics_dir: str | os.PathLike,
    methods: Mapping[str, Callable] | None = None,
    predictions_dir: str | os.PathLike | None = None,
    progress: bool = False,
    checkpoints: Mapping[str, str | os.PathLike] | None = None,
    day_checkpoint: str | os.PathLike | None = None,
    scores_dir: str | os.PathLike | None = None,
    params_path: str | os.PathLike | Mapping[str, Any] | None = None,
    headline_path: str | os.PathLike | None = None,
) -> dict:
    """Stage ``evaluate``: score the sanity rows, ``methods``, ``checkpoints`` (and
    ``day_checkpoint``) on ``cfg.splits`` x ``cfg.gt_kinds``, and gather the ``score`` runs of
    every (variant, seed) that ``params_path`` lists, and the ``score_day`` runs of the day
    prior of every seed (rows ``day`` and ``oracle_day_views``, unless ``day_checkpoint`` is
    given), into one file per row (module docstring for the layout).

    Args:
        cfg: the validated section.
        data_dir: dataset root in the schema.
        metrics_dir: folder for ``<method>.json`` and ``per_image/`` (artifacts/metrics/<ds>).
        methods: trained methods, name -> predict_fn; names become file names
            (letters, digits, ``_ . + -``) and must not start with "sanity_".
        predictions_dir: where to save a few raw predictions for the report; None = don't.
        progress: tqdm bars.
        checkpoints: more methods as name -> checkpoint file (stages.dag.train output), rebuilt
            with :func:`stages.methods.predictor.load_predictor`.
        day_checkpoint: one day prior's checkpoint, scored here as rows ``day`` and
            ``oracle_day_views`` (the DAG gathers them per seed from ``scores_dir`` instead).
        scores_dir: the ``score`` / ``score_day`` stages' root (artifacts/scores/<ds>); with
            ``params_path`` (a params file or its mapping), whose night_methods /
            denoised_night_methods / seeds say which runs to gather.
        headline_path: the small git-tracked metrics file (metrics/<ds>.json); None = don't.

    Returns:
        {"dataset", "protocol" (the record without split/GT), "methods": [names],
        "scored": ["method split gt_kind", ...], "skipped": {"split/gt_kind": why},
        "headline": {method: abs_rel on the first split's first GT kind},
        "runs": {variant: [seeds]}}.
    """
    reader = DatasetReader(data_dir)
    metrics_dir = Path(metrics_dir)
    methods = dict(methods or {})
    checkpoints = dict(checkpoints or {})
    if day_checkpoint is not None:
        checkpoints = {DAY_PRIOR: day_checkpoint, **checkpoints}
    runs: dict[str, list[tuple[int, Path]]] = {}
    if scores_dir is not None or params_path is not None:
        if scores_dir is None or params_path is None:
            raise ValueError("evaluate: scores_dir and params_path go together (the runs to gather)")
        if isinstance(params_path, Mapping):
            params, params_path = params_path, "<params>"
        else:
            params = read_params(params_path)
        trained = list(trained_checkpoints(params))
        if day_checkpoint is None:
            # every seed's day prior, scored by score_day@<row>-<seed>
            trained = [(row, seed) for row in DAY_ROWS for seed in seeds_of(params, params_path)] + trained
        for variant, seed in trained:
            runs.setdefault(variant, []).append((seed, Path(scores_dir) / variant / f"seed{seed}"))
    if checkpoints:
        from stages.methods.predictor import load_predictor

        for name, path in checkpoints.items():
            if name in methods:
                raise ValueError(f"evaluate: method {name!r} given both as a function and as checkpoint {path}")
            methods[name] = load_predictor(path)
    if DAY_PRIOR in methods and ORACLE_DAY_VIEWS not in methods:
        methods[ORACLE_DAY_VIEWS] = on_matched_day_views(methods[DAY_PRIOR])
    clash = sorted(set(runs) & set(methods))
    if clash:
        raise ValueError(f"evaluate: {clash} are both scored here and gathered from {scores_dir}")
    _check_names({**methods, **runs})
    pred_root = Path(predictions_dir) if predictions_dir is not None else None
    files, per_image, jobs, skipped, scored = _score_methods(cfg, reader, methods, pred_root, progress, sanity=True)
    names = list(files)

    seeded_rows: dict[str, dict[str, Any]] = {}
    for variant, seeded in runs.items():
        results = []
        for seed, run_dir in seeded:
            path = run_dir / "metrics.json"
            if not path.is_file():
                stage = "score_day" if variant in DAY_ROWS else "score"
                raise FileNotFoundError(f"evaluate: {path} is missing: run stage {stage} for {variant} seed {seed} "
                                        "(dvc repro evaluate runs it)")
            data = io.read_json(path)
            if data.get("method") != variant or data.get("seed") != seed:
                raise ValueError(f"evaluate: {path} holds method {data.get('method')!r} seed {data.get('seed')!r}, "
                                 f"expected {variant!r} seed {seed}")
            want = {split: sorted(kinds) for split, kinds in jobs}
            got = {k: sorted(v) for k, v in data.items() if isinstance(v, Mapping) and k != "skipped"}
            if got != want:
                raise ValueError(f"evaluate: {path} scored {got}, this evaluate scores {want}: "
                                 "its score stage ran with other evaluate params")
            results.append(data)
            rows_path = run_dir / "per_image.json"
            if rows_path.is_file():
                seeded_rows.setdefault(variant, {})[str(seed)] = io.read_json(rows_path)
        files[variant] = mean_over_seeds(results)
        names.append(variant)
        scored += [f"{variant} {split} {kind}" for split, kinds in jobs for kind in kinds]
        # score() saved them as <run_dir>/predictions/<variant>/ (the _Saver layout)
        first_predictions = seeded[0][1] / "predictions" / variant
        if pred_root is not None and first_predictions.is_dir():
            target = pred_root / variant
            if target.exists():
                shutil.rmtree(target)
            shutil.copytree(first_predictions, target)

    for name in names:
        io.write_json(metrics_dir / f"{name}.json", files[name])
    for name, rows in per_image.items():
        io.write_json(metrics_dir / "per_image" / f"{name}.json", _per_image_file(name, None, reader.info.name, rows))
    for variant, by_seed in seeded_rows.items():
        # every run of a variant in one file, so the report pairs methods image by image over seeds
        io.write_json(metrics_dir / "per_image" / f"{variant}.json",
                      {"method": variant, "dataset": reader.info.name, "seeds": by_seed})
    if pred_root is not None and cfg.save_predictions:
        save_split = jobs[0][0]
        ordered = [list(e) for e in split_entries(reader, save_split, cfg.save_predictions)]
        drawn = sorted(p.name for p in pred_root.iterdir() if p.is_dir()) if pred_root.is_dir() else []
        io.write_json(pred_root / "index.json", {"split": save_split, "frames": ordered,
                                                  "methods": sorted(set(drawn) & set(names))})
    first_split, first_kinds = jobs[0]
    found = differences(cfg, seeded_rows, jobs)
    io.write_json(metrics_dir / DIFFERENCES_FILE, found)
    if headline_path is not None:
        small = headline(files, first_split, first_kinds[0])
        for split, kinds in jobs:
            # each split's differences on its first GT kind (the headline's for the first split)
            small.setdefault(split, {})["differences"] = found[split][kinds[0]]["pairs"]
        io.write_json(headline_path, small)
    return {
        "dataset": reader.info.name,
        "protocol": cfg.protocol(reader.info.depth_cap_m).record(),
        "methods": names,
        "scored": sorted(scored),
        "skipped": skipped,
        "headline": {n: files[n][first_split][first_kinds[0]]["abs_rel"] for n in names},
        "runs": {v: [s for s, _ in seeded] for v, seeded in runs.items()},
    }

"""Stage ``evaluate``: score every method and the sanity references on the test splits,
against dense GT and against sparse LiDAR GT wherever the dataset has them.

Layout of the outputs (chosen for ``dvc metrics show``: one small file per method):

``<metrics_dir>/<method>.json``::

    {"method": "steps", "dataset": "synthnight", "kind": "method" | "sanity",
     "night_test": {"dense": <result>, "sparse": <result>},
     "day_test":   {"dense": <result>, "sparse": <result>},
     "skipped": {"day_test/sparse": "why"}}

where ``<result>`` is :func:`stages.evaluation.protocol.evaluate_predictions`'s dict (the 7
metrics, median-ratio statistics, per-region figures and the protocol record). With
``metrics_dir = artifacts/metrics/<dataset>`` this is the project's
``artifacts/metrics/<dataset>/<method>.json`` contract, split and GT kind one level down.

``<predictions_dir>/<method>/<seq>__<frame>.npy`` (when ``predictions_dir`` is given): the
raw predicted depth (h, w) float32 metres of the first ``save_predictions`` frames of the
first split, plus ``<seq>__<frame>.enhanced.png`` when the predictor returns an enhanced
image; ``<predictions_dir>/index.json`` lists those frames. The report draws from them.

Methods: ``run(..., methods={"steps": predict_fn, ...})`` with ``predict_fn(batch) ->
depth (B, 1, h, w)`` metres, or a dict with "depth" and "enhanced" (see
:mod:`stages.evaluation.protocol`). The sanity rows (``sanity_noisy_gt``,
``sanity_ground_plane``, ``sanity_constant``) are always scored.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal, Mapping

import numpy as np
import torch

from stages import io
from stages.config import ConfigError
from stages.datasets.schema import DatasetReader
from stages.evaluation.metrics import DepthProtocol
from stages.evaluation.protocol import GT_LAYERS, evaluate_split, has_gt, split_entries
from stages.evaluation.regions import RegionThresholds
from stages.evaluation.sanity import constant_predictor, ground_plane_predictor, noisy_gt_predictor

METHOD_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")
GT_KEYS = {"dense": "depth_gt", "sparse": "lidar_gt"}
SANITY_NAMES = ("sanity_noisy_gt", "sanity_ground_plane", "sanity_constant")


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

    def validate(self, section: str) -> None:
        bad = [k for k in self.gt_kinds if k not in GT_LAYERS]
        if bad or not self.gt_kinds:
            raise ConfigError(f"{section}.gt_kinds: {list(self.gt_kinds)} must be a non-empty subset of {sorted(GT_LAYERS)}")
        if not self.splits:
            raise ConfigError(f"{section}.splits: give at least one split")
        self.thresholds().validate(section)
        self.protocol(self.cap_m or 40.0).validate(section)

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
        self.dir, self.frames = root / method, frames

    def __call__(self, seq: str, frame: str, batch: dict, depth: torch.Tensor, enhanced: torch.Tensor | None) -> None:
        if (seq, frame) not in self.frames:
            return
        stem = f"{seq}__{frame}"
        io.write_npy(self.dir / f"{stem}.npy", depth[0].numpy().astype(np.float32))
        if enhanced is not None:
            img = (enhanced.clamp(0, 1).permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            io.write_png(self.dir / f"{stem}.enhanced.png", img)


def run(
    cfg: EvaluateConfig,
    data_dir: str | os.PathLike,
    metrics_dir: str | os.PathLike,
    methods: Mapping[str, Callable] | None = None,
    predictions_dir: str | os.PathLike | None = None,
    progress: bool = False,
    checkpoints: Mapping[str, str | os.PathLike] | None = None,
) -> dict:
    """Score the sanity rows and ``methods`` on ``cfg.splits`` x ``cfg.gt_kinds``.

    Args:
        cfg: the validated section.
        data_dir: dataset root in the schema.
        metrics_dir: folder for ``<method>.json`` (e.g. artifacts/metrics/<dataset>).
        methods: trained methods, name -> predict_fn; names become file names
            (letters, digits, ``_ . + -``) and must not start with "sanity_".
        predictions_dir: where to save a few raw predictions for the report; None = don't.
        progress: tqdm bars.
        checkpoints: trained methods as name -> checkpoint file (stages.train output),
            rebuilt with :func:`stages.methods.predictor.load_predictor`; joined to ``methods``.

    Returns:
        {"dataset", "protocol" (the record without split/GT), "methods": [names],
        "scored": ["method split gt_kind", ...], "skipped": {"split/gt_kind": why},
        "headline": {method: abs_rel on the first split's first GT kind}}.
    """
    reader = DatasetReader(data_dir)
    metrics_dir = Path(metrics_dir)
    methods = dict(methods or {})
    if checkpoints:
        from stages.methods.predictor import load_predictor

        for name, path in checkpoints.items():
            if name in methods:
                raise ValueError(f"evaluate: method {name!r} given both as a function and as checkpoint {path}")
            methods[name] = load_predictor(path)
    for name in methods:
        if not METHOD_NAME.match(name) or name.startswith("sanity_"):
            raise ValueError(f"evaluate: method name {name!r} must match {METHOD_NAME.pattern} and not start with 'sanity_'")
    protocol = cfg.protocol(reader.info.depth_cap_m)
    thresholds = cfg.thresholds()

    jobs: list[tuple[str, list[str]]] = []  # (split, GT kinds present)
    skipped: dict[str, str] = {}
    for split in cfg.splits:
        if not (reader.root / "splits" / f"{split}.txt").is_file():
            skipped[split] = f"no split file {reader.root}/splits/{split}.txt"
            continue
        entries = split_entries(reader, split, cfg.max_images)
        if not entries:
            skipped[split] = "the split is empty"
            continue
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

    save_split = jobs[0][0]
    save_frames = set(split_entries(reader, save_split, cfg.save_predictions)) if cfg.save_predictions else set()
    pred_root = Path(predictions_dir) if predictions_dir is not None else None
    saved_methods: set[str] = set()

    files: dict[str, dict] = {}
    scored = []
    names = list(SANITY_NAMES) + list(methods)
    for split, kinds in jobs:
        # The noisy-GT reference perturbs the GT it is scored against, so it runs once per
        # GT kind; every other predictor runs once per frame and is scored against all kinds.
        runs = [("sanity_noisy_gt", sanity_methods(cfg, protocol, k)["sanity_noisy_gt"], [k]) for k in kinds]
        fixed = {**sanity_methods(cfg, protocol, kinds[0]), **methods}
        runs += [(name, fixed[name], kinds) for name in names if name != "sanity_noisy_gt"]
        for name, fn, run_kinds in runs:
            saver = None
            if pred_root is not None and save_frames and split == save_split and name not in saved_methods:
                saver = _Saver(pred_root, name, save_frames)
                saved_methods.add(name)
            results = evaluate_split(
                reader, split, fn, protocol, run_kinds, name, max_images=cfg.max_images,
                region_thresholds=thresholds, on_prediction=saver, progress=progress,
            )
            entry = files.setdefault(name, {"method": name, "dataset": reader.info.name,
                                            "kind": "sanity" if name in SANITY_NAMES else "method"})
            for kind, result in results.items():
                entry.setdefault(split, {})[kind] = result
                scored.append(f"{name} {split} {kind}")
    for name in names:
        data = files[name]
        data = {"method": data["method"], "dataset": data["dataset"], "kind": data["kind"],
                **{split: {k: data[split][k] for k in kinds} for split, kinds in jobs}}
        if skipped:
            data["skipped"] = dict(skipped)
        files[name] = data
        io.write_json(metrics_dir / f"{name}.json", data)
    if pred_root is not None and save_frames:
        ordered = [list(e) for e in split_entries(reader, save_split, cfg.save_predictions)]
        io.write_json(pred_root / "index.json", {"split": save_split, "frames": ordered, "methods": sorted(saved_methods)})
    first_split, first_kinds = jobs[0]
    return {
        "dataset": reader.info.name,
        "protocol": protocol.record(),
        "methods": names,
        "scored": sorted(scored),
        "skipped": skipped,
        "headline": {n: files[n][first_split][first_kinds[0]]["abs_rel"] for n in names},
    }

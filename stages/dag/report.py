"""Stage ``report``: ``results.md`` with the paper-shaped tables and a figure per method.

Reads the evaluate stage's metrics files and saved predictions, and the baselines stage's
enhancement statistics (formats in :mod:`stages.evaluation.tables_and_figures`). Writes in ``out_dir``:

* ``results.md``: the Table I-shaped comparison (``split``, ``gt_kind``), the dense-vs-sparse
  table, the per-region table (RMSE / AbsRel in normal, under-, over-exposed pixels), the
  same comparison on each of ``extra_splits``, and the enhancement table;
* ``figures/<method>.png``: for ``figure_frames`` test frames, the input, the method's
  enhanced input (when it has an enhancer), the predicted depth, the GT and the per-pixel
  abs_rel error of the protocol-aligned prediction.

Predictions for the figures come from ``predictions`` (method -> predict_fn, run here on the
figure frames) or else from the files the evaluate stage saved under ``predictions_dir``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

import numpy as np
import torch

from stages import io
from stages.datasets.schema import DatasetReader, check_split_names
from stages.evaluation import curves
from stages.evaluation import tables_and_figures as rep
from stages.evaluation.metrics import DepthProtocol, EvaluationError
from stages.evaluation.scoring import GT_LAYERS, frame_batch, split_entries, split_output
from stages.tooling.layout import prediction_files
from stages.tooling.pipeline import DAY_PRIOR, ORACLE_DAY_VIEWS, day_run_dir, night_run_dir, sie_run_dir


@dataclass(frozen=True)
class ReportConfig:
    """Section ``report`` of params.yaml."""

    title: str = field(default="nightsteps results", metadata={"help": "heading of results.md"})
    split: str = field(default="night_test", metadata={"help": "split of the main tables and the figures"})
    gt_kind: str = field(default="dense", metadata={"choices": ("dense", "sparse"), "help": "GT of the main table"})
    extra_splits: tuple[str, ...] = field(default=("day_test",), metadata={"help": "further splits with a main-table copy"})
    method_order: tuple[str, ...] = field(default=(), metadata={"help": "rows first in this order; others by name, sanity last"})
    figure_frames: int = field(default=3, metadata={"min": 0, "help": "frames per method figure"})
    colormap: str = field(default="magma", metadata={"help": "matplotlib colour map for depth"})
    error_max: float = field(default=0.5, metadata={"gt": 0, "help": "abs_rel mapped to the brightest error colour"})
    comparisons: tuple[tuple[str, str], ...] = field(
        default=(("steps", "rnw"), ("rnw", "md2"), ("steps", "md2"), ("he", "md2")),
        metadata={"help": "variant pairs (A, B) whose AbsRel difference A - B gets a paired bootstrap interval"})
    ablation: tuple[tuple[str, str], ...] = field(
        default=(("RNW", "rnw"), ("separate SIE", "steps_separate"), ("joint SIE", "steps_nomask"),
                 ("joint + M_h", "steps_mh"), ("joint + M_uc", "steps"), ("joint + M_uc + denoise", "steps_denoise")),
        metadata={"help": "(label, variant) rows of the ablation table (Table II), in order; absent variants are skipped"})
    night_floor: str = field(default="md2", metadata={"help": "the night method whose gap to the oracle is the headroom"})
    night_ceiling: str = field(default="oracle_day_views", metadata={
        "help": "the oracle row of the headroom: oracle_day_views (the day prior on the matched day views) or a "
                "variant trained on the day views of the night frames (oracle_md2: the same budget as the floor)"})
    region_comparisons: tuple[tuple[str, str], ...] = field(
        default=(("rnw", "md2"), ("steps_nomask", "rnw"), ("steps", "steps_nomask"), ("steps", "rnw")),
        metadata={"help": "variant pairs (A, B) whose per-region AbsRel difference A - B gets a paired interval "
                          "(the paper's Fig. 5: RNW, joint SIE, joint + M_uc); absent variants are skipped"})

    def validate(self, section: str) -> None:
        check_split_names((self.split,), f"{section}.split")
        check_split_names(self.extra_splits, f"{section}.extra_splits")


def _protocol_from(result: Mapping) -> DepthProtocol:
    rec = result["protocol"]
    crop = rec.get("crop")
    return DepthProtocol(cap_m=rec["cap_m"], min_depth_m=rec["min_depth_m"], median_scaling=rec["median_scaling"],
                         resize=rec["resize"], crop=None if crop is None else tuple(crop), clip=rec["clip"],
                         region_min_pixels=rec.get("region_min_pixels", 1))


def _figure_frames(cfg: ReportConfig, reader: DatasetReader, predictions_dir: Path | None) -> list[tuple[str, str]]:
    if predictions_dir is not None and (predictions_dir / "index.json").is_file():
        index = io.read_json(predictions_dir / "index.json")
        if index.get("split") == cfg.split:
            return [tuple(f) for f in index["frames"]][: cfg.figure_frames]
    if not (reader.root / "splits" / f"{cfg.split}.txt").is_file():
        return []
    return split_entries(reader, cfg.split, cfg.figure_frames) if cfg.figure_frames else []


def _prediction(method: str, seq: str, frame: str, reader: DatasetReader,
                predictions: Mapping[str, Callable], predictions_dir: Path | None):
    """(depth (h, w) metres, enhanced (h, w, 3) uint8 or None), or None when unavailable."""
    if method in predictions:
        with torch.no_grad():
            depth, enhanced = split_output(predictions[method](frame_batch(reader, seq, frame)))
        enh = None
        if enhanced is not None:
            enh = (enhanced[0].clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255).round().astype(np.uint8)
        return depth[0, 0].detach().cpu().double().numpy(), enh
    if predictions_dir is None:
        return None
    path, enh_path = prediction_files(predictions_dir, method, seq, frame)
    if not path.is_file():
        return None
    return io.read_npy(path).astype(np.float64), (io.read_png(enh_path) if enh_path.is_file() else None)


def _gt_for_figure(reader: DatasetReader, seq: str, frame: str, prefer: str) -> tuple[np.ndarray | None, str | None]:
    for kind in (prefer, "dense", "sparse"):
        if reader.has(seq, GT_LAYERS[kind]):
            return getattr(reader, GT_LAYERS[kind])(seq, frame), kind
    return None, None


def method_figure(cfg: ReportConfig, method: str, data: Mapping, frames, reader: DatasetReader,
                  predictions: Mapping[str, Callable], predictions_dir: Path | None, path: Path) -> bool:
    """Draw ``path`` for one method; False when it has no prediction for any figure frame."""
    rows = []
    for seq, frame in frames:
        got = _prediction(method, seq, frame, reader, predictions, predictions_dir)
        if got is None:
            continue
        depth, enhanced = got
        gt, kind = _gt_for_figure(reader, seq, frame, cfg.gt_kind)
        result = rep.result_of(data, cfg.split, kind) if kind else None
        protocol = _protocol_from(result) if result else DepthProtocol(cap_m=reader.info.depth_cap_m)
        row = [(f"input {seq} {frame}", reader.rgb(seq, frame))]
        if enhanced is not None:
            row.append(("enhanced", enhanced))
        row.append((f"{method} depth", rep.depth_to_rgb(depth, protocol.cap_m, cfg.colormap)))
        if gt is not None:
            row.append((f"GT ({kind})", rep.depth_to_rgb(gt, protocol.cap_m, cfg.colormap)))
            try:
                err = rep.error_to_rgb(depth, gt, protocol, f"{seq} {frame}", cfg.error_max)
                row.append((f"abs rel error (0..{cfg.error_max:g})", err))
            except EvaluationError:
                row.append(("no valid GT", None))
        rows.append(row)
    if not rows:
        return False
    rep.image_grid(rows, path, title=f"{method} on {reader.info.name} {cfg.split}")
    return True


def learning_curves(metrics: Mapping[str, dict], runs_dir: Path, fig_dir: Path) -> str:
    """The "Learning curves" section: validation curves of the day prior and of the SIE of
    every seed (``runs_dir/train_day/seed<seed>/dvclive`` and
    ``runs_dir/pretrain_sie/seed<seed>/dvclive``, the seeds of ``metrics["day"]``) and of every
    seeded night run of ``metrics`` (``runs_dir/train_night/<variant>/seed<seed>/dvclive``),
    drawn to ``fig_dir/curves_{day,sie,night}.png``, and the flattening table of all of them."""
    prior = {}
    seeds = [int(s) for s in (metrics.get(DAY_PRIOR) or {}).get("seeds") or []]
    for name, run_dir in ((DAY_PRIOR, day_run_dir), ("sie", sie_run_dir)):
        runs = {s: Path(run_dir(s, runs_dir)) / "dvclive" for s in seeds}
        if runs and all(d.is_dir() for d in runs.values()):
            prior[name] = runs
    night = {name: {int(s): Path(night_run_dir(name, int(s), runs_dir)) / "dvclive" for s in data["seeds"]}
             for name, data in metrics.items()
             if data.get("seeds") and (data.get("kind") == "method" or data.get("kind") == "oracle"
                                       and name != ORACLE_DAY_VIEWS)}
    out = ["\n## Learning curves\n",
           "Validation after every `val_every` steps (AbsRel on the run's validation split for depth runs, "
           f"the SIE loss for the SIE); a run has flattened when its last two validations differ by at most "
           f"{100 * curves.FLAT_TOLERANCE:g}%. The day prior is selected on its validation split, every night "
           "run on night_val. With `engine.bn_recalibration_batches` above 0 (the default profile: 16) a "
           "depth run validates, and its best.pt is scored, with BatchNorm statistics averaged over that "
           "many fixed training batches (precise BN, docs/findings.md#the-night-penalty) instead of training's "
           "running averages. Each seed keeps one line style in every figure (the legend names it); a dotted "
           "line marks a learning-rate drop (its factor beside it).\n\n"]
    # (figure name, {run name: {seed: dvclive dir}}, title); a missing day prior / SIE draws nothing
    figures = [(name, {name: prior[name]}, title) for name, title in
               ((DAY_PRIOR, "day prior (train_day), one line per seed"), ("sie", "SIE pretraining, one line per seed")) if name in prior]
    if night:
        figures.append(("night", night, "night runs, one line per seed"))
    for name, runs, title in figures:
        path = fig_dir / f"curves_{name}.png"
        curves.draw_curves(runs, path, title=title)
        out.append(f"![learning curves: {title}](figures/{path.name})\n\n")
    out.append(curves.flattening_table({**prior, **night}))
    return "".join(out)


CHAIN_STATISTIC_TEXT = (
    "The column `over chains` is the benchmark's statistic (docs/benchmark_design.md): the unit is the seed "
    "chain; d_s is the mean over the test images of A - B in chain s, the estimate the mean of d_s over the "
    "chains, its standard error sqrt(sigma^2 / n + tau^2 / n_seq) with sigma the SD of d_s pooled over every "
    "pair of the run and its A/A rows ({pooled}), tau the spread of a bootstrap over the test sequences and "
    "n_seq their number; the interval is mean +- t_0.975,nu SE and the MDE (t_0.975,nu + t_0.80,nu) SE, the "
    "smallest true difference found with 80% power. An interval that contains 0 reads \"no effect larger than "
    "<MDE>\": a difference smaller than that may be there. An MDE from fewer than 10 degrees of freedom "
    "cannot show that a target is met. A/A rows (`<v> - <v>_aa`: one method trained twice per chain, one "
    "random stream drawn anew) measure the noise floor; their means enter no decision.\n\n")


def _pooled_text(pooled: tuple[float | None, int] | None) -> str:
    if pooled is None:
        return "here pooled over the pairs of each table: the evaluate stage's differences.json is absent"
    sigma, nu = pooled
    return "no pair has two chains" if sigma is None else f"sigma {sigma:.4f}, nu {nu}"


def run(
    cfg: ReportConfig,
    metrics_dir: str | os.PathLike,
    baselines_dir: str | os.PathLike | None,
    data_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    predictions: Mapping[str, Callable] | None = None,
    predictions_dir: str | os.PathLike | None = None,
    runs_dir: str | os.PathLike | None = None,
) -> dict:
    """Write ``results.md`` and ``figures/<method>.png`` in ``out_dir``.

    Args:
        cfg: the validated section.
        metrics_dir: the evaluate stage's metrics folder.
        baselines_dir: the baselines stage's folder (enhancement.json), or None.
        data_dir: the dataset root (for the figure frames and GT).
        out_dir: output folder (created).
        predictions: method -> predict_fn used for the figures (overrides saved files).
        predictions_dir: the evaluate stage's saved predictions, or None.
        runs_dir: the training stages' root (artifacts/): with it, the learning curves of
            the day prior, the SIE and every night run of the metrics files (their seeds) go
            to ``figures/curves_*.png`` with the table of which have flattened.

    Returns:
        {"results": path of results.md, "methods": [names], "figures": {method: path},
        "notes": [what was missing]}.
    """
    out_dir = Path(out_dir)
    reader = DatasetReader(data_dir)
    metrics = rep.load_metrics(metrics_dir)
    if not metrics:
        raise FileNotFoundError(f"report: no metrics files (<method>.json) in {metrics_dir}")
    predictions = dict(predictions or {})
    pred_dir = Path(predictions_dir) if predictions_dir is not None else None
    order = cfg.method_order
    methods = rep.order_methods(list(metrics), order)
    notes: list[str] = []

    parts = [f"# {cfg.title}\n", f"Dataset: **{reader.info.name}** ({reader.info.source}). "
             "Sanity rows: `sanity_noisy_gt` (GT with log-normal noise: the floor), "
             "`sanity_ground_plane` (flat road from the camera height and K), `sanity_constant` "
             "(one depth everywhere: the ceiling). A method worth reporting sits between them.\n"]
    # the protocol of the main split, named beside every table drawn from it
    tag = f"; {rep.protocol_label(metrics, cfg.split, cfg.gt_kind)}"
    parts.append(f"## Depth on {cfg.split}, {cfg.gt_kind} GT (Table I){tag}\n")
    parts.append(rep.protocol_summary(metrics, cfg.split, cfg.gt_kind))
    parts.append("Rows trained with several seeds show mean ± sample standard deviation (ddof 1) over "
                 "their seeds.\n\n")
    parts.append(rep.metrics_table(metrics, cfg.split, cfg.gt_kind, order))
    parts.append(f"\n## Headroom on {cfg.split}: the night penalty and the share of it each method recovers{tag}\n")
    parts.append("Oracle rows see the matched day rendering of every night frame (same camera, geometry and GT, "
                 "in daylight): `oracle_day_views` is the day prior scored on them; `oracle_md2` is the night "
                 "recipe of `md2` (the same start, steps, schedule and seed) trained on the day renderings of the "
                 "night training frames and scored on the day views of the test frames: the same budget with the "
                 f"night taken away. The ceiling here is `{cfg.night_ceiling}`. The share closed is "
                 "(floor - method) / (floor - oracle), 0% at the floor. Below every night method lies "
                 "`day_night_bn`: the day prior on the night frames with its BatchNorm statistics re-estimated "
                 "on the night training frames (the batches md2's night run of the same seed calibrates on) and "
                 "no weight changed, what a night method gets without a training step.\n\n")
    per_image = rep.load_per_image(metrics_dir)
    pooled = rep.load_pooled(metrics_dir, cfg.split, cfg.gt_kind)
    parts.append(rep.headroom_table(metrics, cfg.split, cfg.gt_kind, cfg.night_floor, cfg.night_ceiling, order,
                                    per_image=per_image, pooled=pooled))
    parts.append(f"\n## Are the differences real? ({cfg.split}, {cfg.gt_kind} GT){tag}\n")
    parts.append("Paired bootstrap over the test images (the same images for both methods) and over the "
                 "seeds. A seed names a whole chain (the night run of seed s starts from the day prior of seed s), "
                 "so two methods with the same seeds are resampled seed by seed, the same draw for both; "
                 "2000 replicates, 95% percentile interval. "
                 "A difference whose interval contains 0 is marked not significant. Negative = A better. "
                 "The frames of a sequence are consecutive views of one scene, not independent samples, so "
                 "the interval is optimistic when a split has few sequences: the last column gives the "
                 "difference in each sequence (mean over its frames and the seeds), to show whether it "
                 "holds scene by scene. With few seeds the bootstrap's seed level is too narrow (three values "
                 "resampled with replacement, normal-like quantiles where a mean of three needs Student's t). "
                 "The column `t over the seeds` is the t interval of the mean of the per-seed differences "
                 "(images averaged within each seed; methods with the same seeds only): it takes the seeds as "
                 "the sample and these test images as given. A difference that both intervals exclude from 0 "
                 "holds on both counts (scripts/seed_interval_coverage.py measures how often each covers a "
                 "zero difference on null benchmarks shaped like this run).\n\n")
    parts.append(CHAIN_STATISTIC_TEXT.format(pooled=_pooled_text(pooled)))
    parts.append(rep.significance_table(per_image, cfg.split, cfg.gt_kind, cfg.comparisons, pooled=pooled))
    parts.append(f"\n## Ablation on {cfg.split}, {cfg.gt_kind} GT (Table II){tag}\n")
    parts.append("Each step against the one above it, paired over images and seeds, and per sequence "
                 "(`make ablations` trains every variant of this table).\n\n")
    parts.append(rep.ablation_table(metrics, per_image, cfg.split, cfg.gt_kind, cfg.ablation, pooled=pooled))
    parts.append(f"\n## Dense vs sparse GT on {cfg.split} (Table III){tag}\n")
    parts.append(rep.dense_sparse_table(metrics, cfg.split, order))
    parts.append(f"\n## Per exposure region on {cfg.split}, {cfg.gt_kind} GT (Fig. 6){tag}\n")
    parts.append("RMSE (m) and AbsRel within the normal, under- and over-exposed pixels; n = images "
                 "in which the region has valid GT. Same median scale as the whole image.\n\n")
    parts.append(rep.region_table(metrics, cfg.split, cfg.gt_kind, order))
    parts.append("\nWhere the differences sit: per region, paired over the images in which the region has GT and "
                 "over seeds, and per sequence (negative = A better there).\n\n")
    parts.append(rep.region_significance_table(per_image, cfg.split, cfg.gt_kind, cfg.region_comparisons))
    for split in cfg.extra_splits:
        parts.append(f"\n## Depth on {split}, {cfg.gt_kind} GT; {rep.protocol_label(metrics, split, cfg.gt_kind)}\n")
        parts.append(rep.protocol_summary(metrics, split, cfg.gt_kind))
        parts.append(rep.metrics_table(metrics, split, cfg.gt_kind, order))
    md4all_splits = rep.protocol_splits(metrics, "md4all")
    if md4all_splits:
        parts.append("\n## Depth under the md4all protocol\n")
        parts.append("md4all's protocol (evaluate.protocols: md4all or both): nuScenes' official validation scenes "
                     "split into day, day-rain and night by their description, RobotCar's test frames, valid GT "
                     "0.1-80 m (nuScenes) or 0.1-50 m (RobotCar), reported with and without median scaling. These "
                     "numbers are not comparable with the STEPS-protocol tables above.\n")
        for split in md4all_splits:
            for kind in GT_LAYERS:
                if not any(rep.result_of(d, split, kind) for d in metrics.values()):
                    continue
                parts.append(f"\n### {split}, {kind} GT, median scaling\n")
                parts.append(rep.protocol_summary(metrics, split, kind))
                parts.append(rep.metrics_table(metrics, split, kind, order))
                parts.append(f"\n### {split}, {kind} GT, no median scaling\n")
                parts.append(rep.unscaled_table(metrics, split, kind, order))

    parts.append("\n## Enhancement: classical baselines and the pretrained SIE (stage baselines)\n")
    enh_path = Path(baselines_dir) / "enhancement.json" if baselines_dir is not None else None
    if enh_path is not None and enh_path.is_file():
        enh = io.read_json(enh_path)
        parts.append(f"{enh.get('message', '')} Split {enh.get('split')}, {enh.get('n_images')} frames.\n\n")
        parts.append(rep.enhancement_table(enh))
        for name, caption in (("enhancement.png", "classical enhancement"),
                              ("sie.png", "the pretrained SIE: input, illumination x, enhanced I / x"),
                              ("illumination.png", "the pretrained SIE's illumination against the input")):
            fig = enh_path.parent / name
            if fig.is_file():
                parts.append(f"\n![{caption}]({os.path.relpath(fig, out_dir)})\n")
    else:
        notes.append(f"no enhancement.json in {baselines_dir}")
        parts.append("_The baselines stage's enhancement.json was not found._\n")

    if runs_dir is not None:
        parts.append(learning_curves(metrics, Path(runs_dir), out_dir / "figures"))

    parts.append(f"\n## Figures ({cfg.split})\n")
    frames = _figure_frames(cfg, reader, pred_dir)
    figures = {}
    for method in methods:
        path = out_dir / "figures" / f"{method}.png"
        if frames and method_figure(cfg, method, metrics[method], frames, reader, predictions, pred_dir, path):
            figures[method] = str(path)
            parts.append(f"\n### {method}\n\n![{method}](figures/{method}.png)\n")
        else:
            notes.append(f"no predictions to draw for {method}")
    if notes:
        parts.append("\n## Notes\n\n" + "".join(f"- {n}\n" for n in notes))
    results = out_dir / "results.md"
    io.write_text(results, "\n".join(p.rstrip("\n") + "\n" for p in parts if p))
    return {"results": str(results), "methods": methods, "figures": figures, "notes": notes}

"""The ablation notebook's engine (notebooks/ablation.ipynb): train a chosen set of night
variants, each with a chosen set of seeds, score them under the ``evaluate`` protocol, and draw
their table (mean ± std over seeds) and training curves.

It calls the same functions as the DAG's stages (``train_night`` then ``score``), starting
from the DAG's day prior and pretrained SIE of the same seed (and the denoiser for
``denoise: true`` variants),
so its numbers are those ``dvc repro`` would give the same variants; it writes into its own
folder, outside DVC's outputs::

    <out_dir>/<variant>/seed<seed>/{checkpoints/, dvclive/, summary.json}   (train_night)
    <out_dir>/scores/<variant>/seed<seed>/{metrics.json, per_image.json}    (score)
    <out_dir>/table.md, <out_dir>/curves.png

A run already complete in ``out_dir`` resumes from its last checkpoint (nothing to train).
The DVC way to the same comparison is a queued sweep (README, "Profiles and experiments").
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Sequence

from stages import io
from stages.config import ConfigError, read_params
from stages.evaluation.curves import draw_curves
from stages.evaluation.statistics import seed_summary
from stages.tooling.pipeline import check_top_level, day_checkpoint, load_stage_config, run_stage, sie_checkpoint


def run(
    variants: Sequence[str],
    seeds: Sequence[int],
    params_path: str | os.PathLike,
    data_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    artifacts_dir: str | os.PathLike = "artifacts",
    overrides: Mapping[str, Any] | None = None,
    progress: bool = False,
) -> dict:
    """Train and score every (variant, seed); write the table and the curves.

    Args:
        variants: train_night sections of ``params_path`` (e.g. ["steps", "steps_mh"]).
        seeds: engine seeds, each replacing ``engine.seed``.
        params_path: the params file (its train_common + train_night.<variant>, and evaluate).
        data_dir: dataset root in the schema.
        out_dir: this ablation's folder (layout in the module docstring).
        artifacts_dir: where the DAG left train_day and pretrain_sie (one day prior and one
            SIE per seed of its ``seeds``) and train_denoiser.
        overrides: merged over every variant's section (e.g. {"engine": {"max_steps": 50}}).

    Returns:
        {"table": path of table.md, "curves": path of curves.png, "runs": {variant: {seed:
        abs_rel on the first split's first GT kind}}}.

    Raises:
        ConfigError: no variants or seeds, an unknown variant (named), a seed given twice.
        FileNotFoundError: a seed without a day prior or a pretrained SIE in ``artifacts_dir`` (named).
    """
    params = read_params(params_path)
    check_top_level(params, params_path)
    known = sorted(params.get("train_night") or {})
    if not variants or not seeds:
        raise ConfigError(f"ablation: give at least one variant (one of {known}) and one seed")
    unknown = [v for v in variants if v not in known]
    if unknown:
        raise ConfigError(f"ablation: variants {unknown} have no section under train_night in {params_path}; known: {known}")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"ablation: seeds {list(seeds)} list a seed twice")
    out_dir, artifacts = Path(out_dir), Path(artifacts_dir)
    for what, path_of, stage in (("day prior", day_checkpoint, "train_day"), ("pretrained SIE", sie_checkpoint, "pretrain_sie")):
        missing = [int(s) for s in seeds if not Path(path_of(int(s), artifacts)).is_file()]
        if missing:
            raise FileNotFoundError(f"ablation: seeds {missing} have no {what} ({path_of(missing[0], artifacts)}): "
                                    f"every night run starts from the {what} of its seed; add the seeds to params.yaml's "
                                    f"seeds and run `dvc repro {stage}`, or pick seeds the DAG has")
    eval_cfg = load_stage_config("score", params_path)
    runs: dict[str, dict[int, dict]] = {}
    for variant in variants:
        for seed in seeds:
            cfg = load_stage_config("train_night", params_path, overrides, variant=variant, seed=int(seed))
            run_dir = out_dir / variant / f"seed{seed}"
            run_stage("train_night", cfg, data_dir=data_dir, out_dir=run_dir,
                      day_checkpoint=day_checkpoint(int(seed), artifacts),
                      sie_checkpoint=sie_checkpoint(int(seed), artifacts),
                      denoiser_checkpoint=(artifacts / "train_denoiser" / "checkpoints" / "best.pt") if cfg.denoise else None,
                      progress=progress)
            score_dir = out_dir / "scores" / variant / f"seed{seed}"
            run_stage("score", eval_cfg, data_dir=data_dir, checkpoint=run_dir / "checkpoints" / "best.pt",
                      out_dir=score_dir, method=variant, seed=int(seed), progress=progress)
            runs.setdefault(variant, {})[int(seed)] = io.read_json(score_dir / "metrics.json")
    table = out_dir / "table.md"
    io.write_text(table, ablation_table(runs))
    curves = out_dir / "curves.png"
    draw_curves({v: {s: out_dir / v / f"seed{s}" / "dvclive" for s in seeds} for v in variants}, curves)
    first = next(iter(next(iter(runs.values())).values()))
    split = next(k for k, v in first.items() if isinstance(v, Mapping) and k != "skipped")
    kind = next(iter(first[split]))
    return {"table": str(table), "curves": str(curves),
            "runs": {v: {s: r[split][kind]["abs_rel"] for s, r in by_seed.items()} for v, by_seed in runs.items()}}


def ablation_table(runs: Mapping[str, Mapping[int, Mapping[str, Any]]], metrics: Sequence[str] = ("abs_rel", "rmse", "a1")) -> str:
    """Markdown: one row per variant, mean ± sample std over its seeds (ddof 1,
    :func:`~stages.evaluation.statistics.seed_summary`) of ``metrics`` on
    every (split, GT kind) the runs scored; ``runs`` is variant -> seed -> score metrics.json."""
    first = next(iter(next(iter(runs.values())).values()))
    blocks = [(split, kind) for split, v in first.items() if isinstance(v, Mapping) and split != "skipped" for kind in v]
    out = []
    for split, kind in blocks:
        out.append(f"### {split}, {kind} GT\n\n| variant | seeds | " + " | ".join(metrics) + " |\n|---|---|"
                   + "---|" * len(metrics) + "\n")
        for variant, by_seed in runs.items():
            cells = []
            for m in metrics:
                cells.append(seed_summary([r[split][kind][m] for r in by_seed.values()]).format())
            out.append(f"| {variant} | {len(by_seed)} | " + " | ".join(cells) + " |\n")
        out.append("\n")
    return "".join(out)

"""The stage table: every stage of the pipeline declared once.

Two tables, one above the other:

* :data:`RUNNERS`: one entry per stage notebook (``notebooks/<name>.ipynb``): the module and
  entry point it calls, its config dataclass, the params sections merged into that config, and
  its parameters (the paths come from :mod:`stages.tooling.layout`). :mod:`stages.tooling.pipeline`
  loads and runs a stage from it, :mod:`stages.tooling.notebooks` writes the notebook's
  parameters cell from it.
* :data:`DVC_STAGES`: one entry per DVC stage (a runner may back several: ``train_night`` and
  ``train_night_denoised`` both run ``notebooks/train_night.ipynb``): the pipeline file it belongs
  to, its matrix, the deps that are not code, params, outs, metrics and plots.
  ``python -m stages.tooling.dvc_yaml`` writes dvc.yaml and prepare/dvc.yaml from it, with the
  code deps computed from each stage's import closure.

Adding a stage: its module under ``stages/dag/``, a :class:`Runner` and a :class:`DvcStage`
here, its params section; then ``make dvc-yaml notebooks``.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

from stages.tooling import layout
from stages.tooling.layout import Where

PathsFn = Callable[[Where], dict]


@dataclass(frozen=True)
class Runner:
    """One stage notebook and the tested function it calls.

    ``module`` exposes ``function(cfg, **paths)`` and the dataclass named ``config_class``.
    ``sections``: params sections merged in order (later ones override earlier ones); a
    ``{variant}`` placeholder is filled from the ``variant`` argument. ``paths``: the notebook's
    path parameters, ``Where -> {name: path}`` in the order of the parameters cell.
    ``variant``: the default variant of a parameterised stage (a ``variant`` parameter);
    ``seeded``: a ``seed`` parameter that replaces ``engine.seed`` (the DAG's seeds matrix);
    ``scalars``: further parameters ``(name, field of Where)`` after the paths, e.g.
    ``("method", "variant")``."""

    module: str
    config_class: str
    sections: tuple[str, ...]
    paths: PathsFn
    function: str = "run"
    variant: str | None = None
    seeded: bool = False
    scalars: tuple[tuple[str, str], ...] = ()


def _train(section: str, paths: PathsFn, **kw) -> Runner:
    return Runner("stages.dag.train", "TrainStageConfig", ("train_common", section), paths, **kw)


def _prepare(name: str) -> Runner:
    return Runner(f"stages.dag.prepare_{name}", f"Prepare{_camel(name)}Config", (f"prepare_{name}",),
                  lambda w, name=name: {"src_dir": f"/datasets/{name}", "out_dir": f"data/{name}"})


def _camel(name: str) -> str:
    return {"nuscenes": "NuScenes", "robotcar": "RobotCar", "carla_epe": "CarlaEpe"}[name]


def _night_paths(w: Where) -> dict:
    return {"data_dir": w.data_dir, "out_dir": layout.night_run_dir(w.variant, w.seed),
            "day_checkpoint": layout.day_checkpoint(w.seed), "sie_checkpoint": layout.sie_checkpoint(w.seed),
            "denoiser_checkpoint": ""}


def _score_paths(w: Where) -> dict:
    return {"data_dir": w.data_dir, "checkpoint": layout.night_checkpoint(w.variant, w.seed),
            "out_dir": layout.score_dir(w.dataset, w.variant, w.seed)}


RUNNERS: dict[str, Runner] = {
    "generate": Runner("stages.dag.generate", "GenerateConfig", ("generate",),
                       lambda w: {"out_dir": "data/synthnight", "figures_dir": "artifacts/generate"}),
    "prepare_nuscenes": _prepare("nuscenes"),
    "prepare_robotcar": _prepare("robotcar"),
    "prepare_carla_epe": _prepare("carla_epe"),
    "baselines": Runner("stages.dag.baselines", "BaselinesConfig", ("baselines",),
                        lambda w: {"data_dir": w.data_dir, "out_dir": layout.baselines_dir(w.dataset),
                                   # {seed}: one row per seed of `seeds` (the baselines stage fills it)
                                   "sie_checkpoint": layout.sie_checkpoint("{seed}"),
                                   "headline_path": layout.headline_metrics(f"enhancement_{w.dataset}")}),
    "train_day": _train("train_day", lambda w: {"data_dir": w.data_dir, "out_dir": layout.day_run_dir(w.seed)},
                        seeded=True),
    "pretrain_sie": _train("pretrain_sie", lambda w: {"data_dir": w.data_dir, "out_dir": layout.sie_run_dir(w.seed)},
                           seeded=True),
    "train_denoiser": _train("train_denoiser", lambda w: {"data_dir": w.data_dir, "out_dir": layout.denoiser_run_dir()}),
    "train_night": _train("train_night.{variant}", _night_paths, variant="steps", seeded=True),
    "score": Runner("stages.dag.evaluate", "EvaluateConfig", ("evaluate",), _score_paths, function="score",
                    scalars=(("method", "variant"), ("seed", "seed"))),
    "evaluate": Runner("stages.dag.evaluate", "EvaluateConfig", ("evaluate",),
                       lambda w: {"data_dir": w.data_dir, "metrics_dir": layout.metrics_dir(w.dataset),
                                  "predictions_dir": layout.predictions_dir(w.dataset),
                                  "scores_dir": layout.scores_dir(w.dataset),
                                  "headline_path": layout.headline_metrics(w.dataset)}),
    "report": Runner("stages.dag.report", "ReportConfig", ("report",),
                     lambda w: {"metrics_dir": layout.metrics_dir(w.dataset),
                                "baselines_dir": layout.baselines_dir(w.dataset), "data_dir": w.data_dir,
                                "out_dir": "artifacts/report", "predictions_dir": layout.predictions_dir(w.dataset),
                                "runs_dir": layout.ARTIFACTS}),
}


@dataclass(frozen=True)
class Note:
    """A list entry of a DVC stage with a comment above it in dvc.yaml."""

    value: str
    comment: str


@dataclass(frozen=True)
class DvcStage:
    """One stage of a DVC pipeline file, run by ``runner`` (a key of :data:`RUNNERS`).

    ``matrix``: ``(key, values)`` pairs, values as YAML text (``${seeds}``); the matrix key
    ``variant_key`` fills :attr:`Where.variant` and ``seed`` fills :attr:`Where.seed`.
    ``paths``: replaces the runner's paths for this stage (same names). ``deps``: what the stage
    reads besides code (the run's launcher, its notebook and every ``stages/`` file its code
    imports are added by the generator); ``data_deps``: package data no import reaches.
    ``params``: params.yaml keys (``Where`` template strings allowed). ``plots``: DVCLive folders
    (``x: step``, git-tracked). ``comment``: the lines above the stage."""

    runner: str
    pipeline: str = "dvc.yaml"
    comment: str = ""
    matrix: tuple[tuple[str, str], ...] = ()
    variant_key: str = "variant"
    paths: PathsFn | None = None
    deps: Callable[[Where], tuple] = lambda w: ()
    data_deps: tuple[str, ...] = ()
    params: Callable[[Where], tuple] = lambda w: ()
    outs: Callable[[Where], tuple] = lambda w: ()
    metrics: Callable[[Where], tuple] = lambda w: ()
    plots: Callable[[Where], tuple] = lambda w: ()

    def where(self) -> Where:
        """The coordinates of this stage's paths in dvc.yaml (DVC template values)."""
        keys = dict(self.matrix)
        item = layout.dvc_item(self.variant_key)
        return replace(item, variant=item.variant if self.variant_key in keys else "",
                       seed=item.seed if "seed" in keys else "")

    def path_args(self) -> dict:
        """The runner's path parameters, as this stage passes them."""
        return (self.paths or RUNNERS[self.runner].paths)(self.where())

    def executed_notebook(self) -> str:
        """The executed notebook's name: the runner's, ``_<variant>`` and ``_seed<seed>`` for a matrix."""
        w = self.where()
        return self.runner + (f"_{w.variant}" if w.variant else "") + (f"_seed{w.seed}" if w.seed != "" else "")


SEEDS = (("seed", "${seeds}"),)
NIGHT = (("variant", "${night_methods}"), ("seed", "${seeds}"))
DENOISED = (("variant", "${denoised_night_methods}"), ("seed", "${seeds}"))


def _run_outs(run_dir: str, notebook: str) -> tuple:
    return (f"{run_dir}/checkpoints", f"{run_dir}/summary.json", layout.stage_notebook(notebook))


def _train_stage(runner: str, run_dir: Callable[[Where], str], section: Callable[[Where], str],
                 upstream: Callable[[Where], tuple] = lambda w: (), **kw) -> DvcStage:
    stage = DvcStage(runner, **kw)
    return replace(
        stage,
        deps=lambda w: ("${data.dir}", *upstream(w)),
        params=lambda w: ("train_common", section(w)),
        outs=lambda w: _run_outs(run_dir(w), stage.executed_notebook()),
        plots=lambda w: (f"{run_dir(w)}/dvclive/plots/metrics",),
    )


def _night_upstream(w: Where) -> tuple:
    return (layout.day_checkpoint(w.seed), layout.sie_checkpoint(w.seed))


def _score_stage(checkpoint: Callable[[Where], str], **kw) -> DvcStage:
    stage = DvcStage("score", **kw)
    return replace(
        stage,
        paths=lambda w: {**_score_paths(w), "checkpoint": checkpoint(w)},
        deps=lambda w: ("${data.dir}", checkpoint(w)),
        params=lambda w: ("evaluate",),
        outs=lambda w: (layout.score_dir(w.dataset, w.variant, w.seed), layout.stage_notebook(stage.executed_notebook())),
    )


def _prepare_stage(name: str, data_dir: str) -> DvcStage:
    return DvcStage(f"prepare_{name}", pipeline="prepare/dvc.yaml",
                    paths=lambda w: {"src_dir": "${raw.%s}" % name, "out_dir": data_dir},
                    data_deps=("stages/datasets/splits",),
                    params=lambda w: (f"prepare_{name}", f"raw.{name}"),
                    outs=lambda w: (data_dir, layout.stage_notebook(f"prepare_{name}")))


DVC_STAGES: dict[str, DvcStage] = {
    "generate": DvcStage(
        "generate",
        data_deps=("stages/datasets/synthnight/manifest.json",),  # the hashes a default render must match
        params=lambda w: ("generate",),
        outs=lambda w: ("data/synthnight", "artifacts/generate", layout.stage_notebook("generate"))),
    "baselines": DvcStage(
        "baselines",
        deps=lambda w: (Note("artifacts/pretrain_sie",
                             "the enhancement table scores every seed's SIE (rows `sie seed <s>`, their mean `sie`;\n"
                             "the figures are the first seed's): the folder holds pretrain_sie@<seed>'s outputs"),
                        "${data.dir}"),
        params=lambda w: ("baselines", "seeds"),
        outs=lambda w: (*(f"{layout.baselines_dir(w.dataset)}/{f}" for f in (
            "enhancement.png", "sie.png", "illumination.png", "enhancement.md", "enhancement.json")),
            layout.stage_notebook("baselines")),
        metrics=lambda w: (Note(layout.headline_metrics(f"enhancement_{w.dataset}"),
                                "PSNR / SSIM against the day views, dark lift, under-exposed share per enhancer"),)),
    "train_day": _train_stage(
        "train_day", lambda w: layout.day_run_dir(w.seed), lambda w: "train_day", matrix=SEEDS,
        comment="One day prior per seed: train_day@<seed>. The night runs of seed s start from day prior s,\n"
                "so the spread over seeds covers the day prior's too (a seeded chain)."),
    "pretrain_sie": _train_stage(
        "pretrain_sie", lambda w: layout.sie_run_dir(w.seed), lambda w: "pretrain_sie", matrix=SEEDS,
        comment="One pretrained SIE per seed: pretrain_sie@<seed>; the STEPS-family night runs of seed s\n"
                "start from SIE s (sie_init: pretrained), like the day prior."),
    "train_night": _train_stage(
        "train_night", lambda w: layout.night_run_dir(w.variant, w.seed), lambda w: f"train_night.{w.variant}",
        _night_upstream, matrix=NIGHT,
        comment="One stage per (variant, seed): train_night@<variant>-<seed>. The seed replaces engine.seed."),
    "train_denoiser": _train_stage(
        "train_denoiser", lambda w: layout.denoiser_run_dir(), lambda w: "train_denoiser"),
    "train_night_denoised": _train_stage(
        "train_night", lambda w: layout.night_run_dir(w.variant, w.seed), lambda w: f"train_night.{w.variant}",
        lambda w: (*_night_upstream(w), layout.denoiser_checkpoint()), matrix=DENOISED,
        paths=lambda w: {**_night_paths(w), "denoiser_checkpoint": layout.denoiser_checkpoint()},
        comment="The variants with `denoise: true` (none in the default profile): the same training as\n"
                "train_night, on frames passed through the frozen train_denoiser model first."),
    "score": _score_stage(
        lambda w: layout.night_checkpoint(w.variant, w.seed), matrix=NIGHT,
        comment="One night run scored: its best.pt and the data, nothing else (no wall times, no logs)."),
    "score_denoised": _score_stage(lambda w: layout.night_checkpoint(w.variant, w.seed), matrix=DENOISED),
    "score_day": replace(
        _score_stage(lambda w: layout.day_checkpoint(w.seed),
                     matrix=(("row", "[day, oracle_day_views, day_night_bn]"), ("seed", "${seeds}")), variant_key="row",
                     comment="The day prior of each seed, scored on the test frames (row day), on their matched day views\n"
                             "(row oracle_day_views: the ceiling of a night method of this budget) and on the test frames\n"
                             "with BatchNorm statistics re-estimated on the night training frames as md2's night run of\n"
                             "that seed does before each validation (row day_night_bn: the floor, no training)."),
        params=lambda w: ("evaluate", "train_common", "train_night.md2")),
    "evaluate": DvcStage(
        "evaluate",
        comment="The sanity rows, then the day prior's and every variant's runs gathered (mean over seeds);\n"
                "metrics/<dataset>.json is the small headline file git tracks (dvc exp show compares it).",
        deps=lambda w: ("${data.dir}", layout.scores_dir(w.dataset)),
        params=lambda w: ("evaluate", "night_methods", "denoised_night_methods", "seeds"),
        outs=lambda w: (layout.metrics_dir(w.dataset), layout.predictions_dir(w.dataset),
                        layout.stage_notebook("evaluate")),
        metrics=lambda w: (layout.headline_metrics(w.dataset),)),
    "report": DvcStage(
        "report",
        deps=lambda w: (layout.metrics_dir(w.dataset), layout.predictions_dir(w.dataset),
                        f"{layout.baselines_dir(w.dataset)}/enhancement.json",
                        Note(layout.day_runs(),
                             "the learning curves (every seed's day prior and SIE); each night run's curves come\n"
                             "with its checkpoint, whose scores are in artifacts/metrics above"),
                        layout.sie_runs()),
        params=lambda w: ("report",),
        outs=lambda w: ("artifacts/report", layout.stage_notebook("report"))),
    "prepare_nuscenes": _prepare_stage("nuscenes", "data/nuscenes"),
    "prepare_robotcar": _prepare_stage("robotcar", "data/robotcar"),
    "prepare_carla_epe": _prepare_stage("carla_epe", "data/carla_epe"),
}

"""The stage notebooks, written from one specification so that every notebook has the same
shape: a markdown header (purpose, inputs, outputs, params section), a papermill
``parameters`` cell of plain values, ``cfg = load_stage_config(...)``, ``result =
run_stage(...)``, then display-only cells, each one call of a
:mod:`stages.tooling.display` function.

``python -m stages.tooling.notebooks`` rewrites ``notebooks/<stage>.ipynb`` (committed without
outputs); ``python -m stages.tooling.notebooks --check`` fails if a committed notebook differs from
what this file would write. dvc.yaml runs them with papermill, e.g.::

    papermill notebooks/generate.ipynb artifacts/notebooks/generate.ipynb \
        -p params_path params.yaml -p out_dir data/synthnight ...

Papermill injects only the values it is given and does not recompute anything derived in
the parameters cell, so that cell holds scalars and paths only; ``overrides`` (a mapping,
passed with ``-y``) is validated like params.yaml itself.
"""
from __future__ import annotations

import importlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import nbformat

from stages.tooling import generated
from stages.tooling.layout import NOTEBOOK_DEFAULTS
from stages.tooling.stage_table import RUNNERS, Runner

NOTEBOOK_DIR = Path(__file__).resolve().parents[2] / "notebooks"


@dataclass(frozen=True)
class NotebookSpec:
    """The words and display cells of one stage notebook; its parameters (paths, variant, seed,
    further scalars) and params sections come from the stage table
    (:data:`stages.tooling.stage_table.RUNNERS`)."""

    stage: str
    title: str
    purpose: str
    inputs: str
    outputs: str
    display: tuple[Show, ...] = ()  # display-only cells, one function call each
    extra_markdown: str = ""
    prepare: str = ""  # code before the run cell (e.g. building the run's inputs)
    run_kwargs: tuple[str, ...] = ()  # extra keyword arguments of run_stage, as source text

    @property
    def runner(self) -> Runner:
        return RUNNERS[self.stage]

    @property
    def section(self) -> str:
        """The params sections, as the header names them (``train_common + train_night.<variant>``)."""
        return " + ".join(s.replace("{variant}", "<variant>") for s in self.runner.sections)

    @property
    def paths(self) -> dict[str, str]:
        """Path parameter -> its default (dvc.yaml passes the real ones)."""
        return self.runner.paths(NOTEBOOK_DEFAULTS)


@dataclass(frozen=True)
class Show:
    """One display cell: a call of ``module.function`` on ``target`` (a notebook variable: a
    path parameter, or an item of ``result``) and the file-name ``parts`` joined onto it, e.g.
    ``Show("show_image", "figures_dir", ("contact_sheet.png",))`` becomes
    ``show_image(figures_dir, "contact_sheet.png")``. ``module`` is :mod:`stages.tooling.display`
    for files, :mod:`stages.tooling.display_run` for a training run."""

    function: str
    target: str
    parts: tuple[str, ...] = ()
    module: str = "stages.tooling.display"

    def source(self) -> str:
        if not callable(getattr(importlib.import_module(self.module), self.function, None)):
            raise ValueError(f"Show: {self.function!r} is not a function of {self.module}")
        args = ", ".join([self.target] + [json.dumps(part) for part in self.parts])
        return f"from {self.module} import {self.function}\n\n{self.function}({args})"


def _prepare_spec(stage: str, dataset: str, module: str) -> NotebookSpec:
    return NotebookSpec(
        stage=stage,
        title=f"Prepare {dataset}",
        purpose=f"Convert a local copy of {dataset} into the project's dataset schema "
        "(see docs/datasets.md for the expected folder layout), so every later stage runs unchanged.",
        inputs=f"the raw {dataset} folder (`raw.{module}` in params.yaml), section `{stage}`",
        outputs=f"`data/{module}/`",
    )


def _train_spec(stage: str, title: str, purpose: str) -> NotebookSpec:
    sections = " + ".join(f"`{s.replace('{variant}', '<variant>')}`" for s in RUNNERS[stage].sections)
    return NotebookSpec(
        stage=stage,
        title=title,
        purpose=purpose + " Resumes from `checkpoints/last.pt` if a run was interrupted; "
        "`best.pt` is selected on the validation split, never on test.",
        inputs="the dataset (`data.dir`), sections " + sections,
        outputs="`checkpoints/{last,best}.pt`, `dvclive/` (losses, learning rates, val metrics: "
        "`dvc plots show`), `summary.json`",
        display=(Show("show_run", "out_dir", module="stages.tooling.display_run"),),
    )


SPECS: tuple[NotebookSpec, ...] = (
    NotebookSpec(
        stage="generate",
        title="Generate SynthNight",
        purpose="Render the embedded procedural night/day driving benchmark: day and night "
        "sequences with dense and LiDAR-like depth, exposure-region labels, moving-object masks, "
        "poses, and matched day renderings of the night test frames.",
        inputs="params.yaml section `generate`",
        outputs="`data/synthnight/` (the dataset schema), `artifacts/generate/` (contact sheet, realism statistics)",
        display=(
            Show("show_image", "figures_dir", ("contact_sheet.png",)),
            Show("show_markdown", "figures_dir", ("realism.md",)),
        ),
    ),
    _prepare_spec("prepare_nuscenes", "nuScenes (night and day, CAM_FRONT, LiDAR GT)", "nuscenes"),
    _prepare_spec("prepare_robotcar", "Oxford RobotCar (night and day, left stereo camera)", "robotcar"),
    _prepare_spec("prepare_carla_epe", "CARLA-EPE (photoreal night, dense GT)", "carla_epe"),
    NotebookSpec(
        stage="baselines",
        title="Classical enhancement baselines",
        purpose="Global histogram equalisation, CLAHE (OpenCV), RNW's mapping-consistent HE (MCIE), "
        "non-local-means denoising and the pretrained SIE of every seed on the night test frames: PSNR "
        "and SSIM against the matched day rendering, the share of under- and over-exposed pixels before "
        "and after, how many times brighter the dark regions get, and the first seed's illumination. "
        "`sie_checkpoint` with `{seed}` scores one row per seed of params.yaml's `seeds` and their mean "
        "as row `sie`; a plain path scores that one SIE.",
        inputs="the dataset (`data.dir`), the pretrain_sie checkpoints, `seeds`, section `baselines`",
        outputs="`artifacts/baselines/<dataset>/enhancement.{json,md,png}`, `sie.png`, `illumination.png`, "
        "the git-tracked `metrics/enhancement_<dataset>.json`",
        run_kwargs=("params_path=params_path",),
        display=(
            Show("show_markdown", "out_dir", ("enhancement.md",)),
            Show("show_image", "out_dir", ("enhancement.png",)),
            Show("show_image", "out_dir", ("sie.png",)),
            Show("show_image", "out_dir", ("illumination.png",)),
        ),
    ),
    _train_spec(
        "train_day", "Daytime depth prior (Monodepth2 on day frames)",
        "Monodepth2's self-supervised objective on day_train, once per `seed` of the DAG's seeds. "
        "The frozen result is RNW's and STEPS's daytime prior (the discriminator learns what day "
        "disparities look like from it) and the start of every night run of the same seed.",
    ),
    _train_spec(
        "pretrain_sie", "Pretrain the illumination estimator (SIE)",
        "The SCI-style self-supervised illumination estimator alone on night frames (fidelity + "
        "24-neighbour smoothness), once per `seed` of the DAG's seeds. Used by the `steps_separate` "
        "ablation and as the start of STEPS when `sie_init: pretrained`, by the night runs of the same seed.",
    ),
    _train_spec(
        "train_night", "Night training (one method per variant)",
        "One night method per `variant`: `md2` (Monodepth2 on raw night frames), `he` (histogram-"
        "equalised inputs), `rnw` (day prior + PatchGAN + static mask + MCIE), `steps` (joint SIE "
        "enhancement + depth with the bridge mask M_uc), and the ablations `steps_*`.",
    ),
    _train_spec(
        "train_denoiser", "Train the blind-spot denoiser",
        "The self-supervised blind-spot denoiser (AP-BSN style: pixel-shuffle downsampling, "
        "centre-masked convolutions) on night frames, no clean images needed. Variants with "
        "`denoise: true`, listed in `denoised_night_methods`, pass their night frames through it, "
        "frozen, before anything else.",
    ),
    NotebookSpec(
        stage="score",
        title="Score one night run (or one seed's day prior)",
        purpose="One trained night checkpoint (one variant, one seed of the DAG's `seeds` matrix), or "
        "the day prior of one seed as `method` `day` (the frames), `oracle_day_views` (their matched "
        "day views) or `day_night_bn` (the frames, with BatchNorm statistics re-estimated on the night "
        "training frames and no weight changed; stage score_day), under the protocol of section `evaluate`: the 7 standard metrics against dense and sparse "
        "GT, per exposure region, and image by image so that methods pair frame by frame. A variant named "
        "`oracle_*` (trained on the matched day views, `data.train_views: day_matched`, e.g. `oracle_md2`) is scored "
        "on the matched day views too: an oracle row, the ceiling beside the methods, never a method.",
        inputs="the dataset, one `best.pt`, section `evaluate` (row `day_night_bn`: also `train_common` and "
        "`train_night.md2`, for the night runs' calibration batches)",
        outputs="`artifacts/scores/<dataset>/<variant>/seed<seed>/{metrics.json,per_image.json,predictions/}`",
        run_kwargs=("method=method", "seed=seed", "progress=True", "params_path=params_path"),
    ),
    NotebookSpec(
        stage="evaluate",
        title="Evaluate depth",
        purpose="The 7 standard metrics under the protocol named in params (cap, min depth, per-image "
        "median scaling, resize, crop), against dense and sparse LiDAR-like GT, per exposure region, "
        "for the sanity references; then the day prior's `score_day` runs and every night variant's "
        "`score` runs gathered into their means over seeds, and the small headline file `dvc exp show` compares.",
        inputs="the dataset, the `score` and `score_day` outputs, section `evaluate`",
        outputs="`artifacts/metrics/<dataset>/<method>.json` (+ `per_image/`), a few saved predictions "
        "for the report, `metrics/<dataset>.json`",
        run_kwargs=("params_path=params_path", "progress=True"),
    ),
    NotebookSpec(
        stage="report",
        title="Report",
        purpose="The comparison table in the shape of the paper's Table I, dense vs sparse GT, "
        "per-region errors, the enhancement table, and a figure grid per method.",
        inputs="metrics, saved predictions, baselines, the training runs' curves, section `report`",
        outputs="`artifacts/report/results.md`, `artifacts/report/figures/`",
        display=(
            Show("show_markdown", "out_dir", ("results.md",)),
            Show("show_images_in", "out_dir", ("figures",)),
        ),
    ),
)


def _source(text: str) -> list[str]:
    return text.splitlines(keepends=True)


def build_notebook(spec: NotebookSpec) -> nbformat.NotebookNode:
    nb = nbformat.v4.new_notebook()
    nb.metadata = {
        "kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
        "language_info": {"name": "python"},
    }
    header = (
        f"# {spec.title}\n\n{spec.purpose}\n\n"
        f"- **Inputs:** {spec.inputs}\n- **Outputs:** {spec.outputs}\n"
        f"- **Params section:** `{spec.section}`\n\n"
        "Run by `dvc repro` through papermill; run it by hand with different values through the "
        "`parameters` cell or `papermill ... -y 'overrides: {key: value}'`."
        + (f"\n\n{spec.extra_markdown}" if spec.extra_markdown else "")
    )
    params_lines = ['params_path = "params.yaml"', "overrides = {}  # mapping merged over the params section"]
    runner = spec.runner
    if runner.variant is not None:
        params_lines.append(f'variant = "{runner.variant}"')
    if runner.seeded:
        params_lines.append("seed = None  # replaces engine.seed (dvc.yaml passes the seeds matrix's value)")
    params_lines += [f'{name} = "{default}"' for name, default in spec.paths.items()]
    params_lines += [f"{name} = {json.dumps(getattr(NOTEBOOK_DEFAULTS, field))}" for name, field in runner.scalars]
    params_cell = nbformat.v4.new_code_cell("\n".join(params_lines))
    params_cell.metadata["tags"] = ["parameters"]
    variant_arg = (", variant=variant" if runner.variant is not None else "") + (", seed=seed" if runner.seeded else "")
    load_cell = (
        "from stages.config import to_dict\n"
        "from stages.tooling.pipeline import load_stage_config, run_stage\n\n"
        f'cfg = load_stage_config("{spec.stage}", params_path, overrides{variant_arg})\n'
        "to_dict(cfg)"
    )
    kwargs = ", ".join([f"{name}={name}" for name in spec.paths] + list(spec.run_kwargs))
    run_cell = (spec.prepare + "\n" if spec.prepare else "") + f'result = run_stage("{spec.stage}", cfg, {kwargs})\nresult'
    cells = [
        nbformat.v4.new_markdown_cell(header),
        params_cell,
        nbformat.v4.new_code_cell(load_cell),
        nbformat.v4.new_code_cell(run_cell),
    ]
    cells += [nbformat.v4.new_code_cell(show.source()) for show in spec.display]
    nb.cells = cells
    # cell ids are random by default; fixed ids keep the committed files stable
    for i, cell in enumerate(nb.cells):
        cell["id"] = f"{spec.stage}-{i}"
    return nb


def build_ablation_notebook() -> nbformat.NotebookNode:
    """notebooks/ablation.ipynb: papermill parameters name the variants and seeds; the cells
    call :func:`stages.dag.ablation.run` and show its table and curves."""
    nb = nbformat.v4.new_notebook()
    nb.metadata = {"kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
                   "language_info": {"name": "python"}}
    params = nbformat.v4.new_code_cell(
        'variants = ["steps", "steps_nomask", "steps_mh", "steps_separate"]  # sections under train_night\n'
        "seeds = [1024]  # each replaces engine.seed\n"
        'params_path = "params.yaml"\n'
        'data_dir = "data/synthnight"\n'
        'out_dir = "artifacts/ablation"  # outside the DAG\'s outputs\n'
        'artifacts_dir = "artifacts"  # the DAG\'s train_day/seed<seed> / pretrain_sie/seed<seed> / train_denoiser\n'
        "overrides = {}  # merged over every variant's section, e.g. {'engine': {'max_steps': 50}}")
    params.metadata["tags"] = ["parameters"]
    nb.cells = [
        nbformat.v4.new_markdown_cell(
            "# Ablation: a chosen set of night variants\n\n"
            "Trains each variant of `variants` with each seed of `seeds` (the DAG's `train_night` and "
            "`score` functions, from the day prior and the pretrained SIE of the same seed), then shows their table (mean ± "
            "std over seeds) and training curves. Run it with papermill, e.g.\n\n"
            "    bin/run-notebook notebooks/ablation.ipynb artifacts/notebooks/ablation.ipynb \\\n"
            "        -y '{variants: [steps, steps_mh], seeds: [1024, 1]}'\n\n"
            "after `make repro` (it needs the DAG's day prior and SIE). The DVC way to the same "
            "comparison is a sweep of DVC experiments (`make sweep`; README, Profiles and experiments)."),
        params,
        nbformat.v4.new_code_cell(
            "from stages.dag.ablation import run\n\n"
            "result = run(variants, seeds, params_path, data_dir, out_dir, artifacts_dir, overrides, progress=True)\nresult"),
        nbformat.v4.new_code_cell(Show("show_markdown", 'result["table"]').source()),
        nbformat.v4.new_code_cell(Show("show_image", 'result["curves"]').source()),
    ]
    for i, cell in enumerate(nb.cells):
        cell["id"] = f"ablation-{i}"
    return nb


def _dump(nb: nbformat.NotebookNode) -> str:
    return json.dumps(nb, indent=1, sort_keys=True, ensure_ascii=False) + "\n"


def render(spec: NotebookSpec) -> str:
    return _dump(build_notebook(spec))


def rendered_notebooks() -> dict[str, str]:
    """Every generated notebook: name -> file text (the stage notebooks and the ablation one)."""
    out = {spec.stage: render(spec) for spec in SPECS}
    out["ablation"] = _dump(build_ablation_notebook())
    return out


def write_all(out_dir: Path = NOTEBOOK_DIR) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in rendered_notebooks().items():
        path = out_dir / f"{name}.ipynb"
        path.write_text(text)
        written.append(path)
    return written


def stale(out_dir: Path = NOTEBOOK_DIR) -> list[str]:
    """Names of generated notebooks that are missing or differ from their specification."""
    return [name for name, text in rendered_notebooks().items()
            if not (out_dir / f"{name}.ipynb").is_file() or (out_dir / f"{name}.ipynb").read_text() != text]


def main(argv: list[str] | None = None) -> int:
    return generated.main(argv, "notebooks", "notebooks", stale, write_all, prog="python -m stages.tooling.notebooks")


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))

"""Where every stage of the DAG reads and writes: the one place that spells the artifact paths.

The stage table (:mod:`stages.tooling.stage_table`) calls these helpers twice: with DVC's
template values (``seed="${item.seed}"``, ``dataset="${data.name}"``) to write dvc.yaml, and
with :data:`NOTEBOOK_DEFAULTS` for the parameters cell of each stage notebook. The stages that
gather other stages' outputs (evaluate, report, the ablation notebook) call them with real
values, so a folder renamed here is renamed everywhere.

Paths are ``str`` relative to the repository root (``root`` = ``artifacts`` by default).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

ARTIFACTS = "artifacts"
#: the file a training stage's run folder keeps its selected weights in
BEST = "checkpoints/best.pt"


@dataclass(frozen=True)
class Where:
    """The coordinates a stage's paths are built from: the dataset (``data.dir`` and
    ``data.name`` of params.yaml), the night variant (or scored row) and the seed. Values may be
    DVC template strings (:func:`dvc_item`)."""

    data_dir: str
    dataset: str
    variant: str
    seed: int | str


#: the values the stage notebooks' parameters cells show (dvc.yaml passes the real ones)
NOTEBOOK_DEFAULTS = Where(data_dir="data/synthnight", dataset="synthnight", variant="steps", seed=1024)


def dvc_item(variant_key: str = "variant") -> Where:
    """DVC's template values: ``${data.dir}``, ``${data.name}``, ``${item.<variant_key>}``,
    ``${item.seed}`` (a matrix stage's item)."""
    return Where(data_dir="${data.dir}", dataset="${data.name}", variant="${item.%s}" % variant_key,
                 seed="${item.seed}")


def day_runs(root: str | os.PathLike = ARTIFACTS) -> str:
    """The train_day stage's folder: one ``seed<seed>/`` per seed."""
    return str(Path(root) / "train_day")


def day_run_dir(seed: int | str, root: str | os.PathLike = ARTIFACTS) -> str:
    """The train_day stage's folder of one seed. Every seed of ``seeds`` has its own day prior,
    and the night run of seed s starts from day prior s (a seeded chain: the seeds' spread
    includes the day prior's)."""
    return str(Path(day_runs(root)) / f"seed{seed}")


def day_checkpoint(seed: int | str, root: str | os.PathLike = ARTIFACTS) -> str:
    """The day prior of ``seed``: ``<root>/train_day/seed<seed>/checkpoints/best.pt``."""
    return str(Path(day_run_dir(seed, root)) / BEST)


def sie_runs(root: str | os.PathLike = ARTIFACTS) -> str:
    """The pretrain_sie stage's folder: one ``seed<seed>/`` per seed."""
    return str(Path(root) / "pretrain_sie")


def sie_run_dir(seed: int | str, root: str | os.PathLike = ARTIFACTS) -> str:
    """The pretrain_sie stage's folder of one seed. Like the day prior, every seed has its own
    pretrained SIE, and the STEPS-family night runs of seed s start from SIE s, so the spread
    over seeds covers the enhancer's too."""
    return str(Path(sie_runs(root)) / f"seed{seed}")


def sie_checkpoint(seed: int | str, root: str | os.PathLike = ARTIFACTS) -> str:
    """The pretrained SIE of ``seed``: ``<root>/pretrain_sie/seed<seed>/checkpoints/best.pt``."""
    return str(Path(sie_run_dir(seed, root)) / BEST)


def denoiser_run_dir(root: str | os.PathLike = ARTIFACTS) -> str:
    """The train_denoiser stage's folder (one denoiser, whatever the seed)."""
    return str(Path(root) / "train_denoiser")


def denoiser_checkpoint(root: str | os.PathLike = ARTIFACTS) -> str:
    """The trained denoiser: ``<root>/train_denoiser/checkpoints/best.pt``."""
    return str(Path(denoiser_run_dir(root)) / BEST)


def night_run_dir(variant: str, seed: int | str, root: str | os.PathLike = ARTIFACTS) -> str:
    """The train_night stage's folder of one (variant, seed)."""
    return str(Path(root) / "train_night" / variant / f"seed{seed}")


def night_checkpoint(variant: str, seed: int | str, root: str | os.PathLike = ARTIFACTS) -> str:
    """The selected weights of one night run: ``<root>/train_night/<variant>/seed<seed>/checkpoints/best.pt``."""
    return str(Path(night_run_dir(variant, seed, root)) / BEST)


def scores_dir(dataset: str, root: str | os.PathLike = ARTIFACTS) -> str:
    """The score stages' folder of one dataset: one ``<row>/seed<seed>/`` per scored run."""
    return str(Path(root) / "scores" / dataset)


def score_dir(dataset: str, row: str, seed: int | str, root: str | os.PathLike = ARTIFACTS) -> str:
    """One scored run (a night variant or a day-prior row, one seed)."""
    return str(Path(scores_dir(dataset, root)) / row / f"seed{seed}")


def metrics_dir(dataset: str, root: str | os.PathLike = ARTIFACTS) -> str:
    """The evaluate stage's metrics of one dataset (``<method>.json``, ``per_image/``)."""
    return str(Path(root) / "metrics" / dataset)


def predictions_dir(dataset: str, root: str | os.PathLike = ARTIFACTS) -> str:
    """The evaluate stage's saved predictions of one dataset, read by the report's figures."""
    return str(Path(root) / "predictions" / dataset)


def baselines_dir(dataset: str, root: str | os.PathLike = ARTIFACTS) -> str:
    """The baselines stage's folder of one dataset."""
    return str(Path(root) / "baselines" / dataset)


def headline_metrics(name: str) -> str:
    """A git-tracked headline file, ``metrics/<name>.json`` (``dvc exp show`` compares them)."""
    return f"metrics/{name}.json"


def stage_notebook(name: str) -> str:
    """The executed copy of a stage notebook: ``artifacts/notebooks/<name>.ipynb``."""
    return f"{ARTIFACTS}/notebooks/{name}.ipynb"


def prediction_files(folder: str | os.PathLike, method: str, seq: str, frame: str) -> tuple[Path, Path]:
    """(depth ``.npy``: (h, w) float32 metres, enhanced image ``.png``: (h, w, 3) uint8) of one
    saved prediction, as the score and evaluate stages write them and the report reads them:
    ``<folder>/<method>/<seq>__<frame>.npy`` and ``.enhanced.png`` (only methods with an
    enhancer write the image)."""
    stem = Path(folder) / method / f"{seq}__{frame}"
    return stem.with_name(stem.name + ".npy"), stem.with_name(stem.name + ".enhanced.png")

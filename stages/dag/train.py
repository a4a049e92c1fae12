"""The ``train`` stage: one module for every trained stage of the pipeline.

=================  ===================================  =========================================
pipeline stage     params sections (merged in order)    what it trains
=================  ===================================  =========================================
train_day          train_common, train_day              MonoDepth2 on day_train (the day prior)
pretrain_sie       train_common, pretrain_sie           the SIE alone on night frames
train_denoiser     train_common, train_denoiser         the blind-spot denoiser on night frames
train_night        train_common, train_night.<variant>  md2 / he / rnw / steps / sie_md2 / ablations
=================  ===================================  =========================================

``run(cfg, data_dir, out_dir, day_checkpoint=None, sie_checkpoint=None,
denoiser_checkpoint=None)`` builds the method's task (:func:`stages.methods.build_task`), the
triplet datasets, and trains with the shared engine (:class:`stages.training.Trainer`). It
writes under ``out_dir``::

    checkpoints/last.pt   full training state (resumed from when present)
    checkpoints/best.pt   weights at the best validation figure (abs_rel for depth methods,
                          the validation loss for the SIE / denoiser); without a validation
                          split, the final weights
    dvclive/              DVCLive logs (train/*, lr/*, val/* under plots/metrics)
    config.json           the resolved stage config
    summary.json          steps, wall time, samples/s, final and best validation metrics, the
                          day prior / SIE checkpoints it started from

Checkpoint arguments are files or training-stage output folders (``<dir>/checkpoints/best.pt``).
The checkpoint stores the resolved config, so :func:`stages.methods.load_predictor` rebuilds
the model from the file alone.

Validation picks ``best.pt`` on ``data.val_split`` (night_val for night methods; the day model
has no day validation split in the schema and validates on ``day_test``, set in its section),
never on night_test.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from pathlib import Path
from typing import Any

from stages import io
from stages.config import to_dict
from stages.datasets.schema import DatasetReader
from stages.evaluation.metrics import DepthProtocol
from stages.methods.train_stage_config import TrainStageConfig, validation_settings
from stages.methods.factory import build_task
from stages.methods.training_data import build_datasets
from stages.training import TrainConfig, Trainer, load_checkpoint, save_checkpoint, seed_everything

__all__ = ["TrainStageConfig", "engine_config", "run"]

log = logging.getLogger(__name__)
PathLike = str | os.PathLike | None


def engine_config(cfg: TrainStageConfig, num_train: int) -> TrainConfig:
    """The engine's config in steps: with ``unit: epochs``, ``engine.max_steps`` and
    ``engine.step_at`` are epochs and become ``round(epochs * steps_per_epoch)``, one epoch
    being ``ceil(num_train / batch_size)`` steps (single process; with torchrun the global
    batch is larger and an "epoch" of steps covers the data world_size times)."""
    eng = cfg.engine
    if cfg.unit == "steps":
        return eng
    per_epoch = max(1, math.ceil(num_train / eng.batch_size))
    steps = max(1, round(eng.max_steps * per_epoch))
    step_at = tuple(max(1, round(e * per_epoch)) for e in eng.step_at)
    return dataclasses.replace(eng, max_steps=steps, step_at=step_at)


def _write_best_from_last(out_dir: Path) -> None:
    """Without validation, best.pt is the final weights (kind "best", no optimiser state)."""
    last = load_checkpoint(out_dir / "checkpoints" / "last.pt")
    keep = ("format", "step", "modules", "config", "task", "world_size")
    state = {k: last[k] for k in keep if k in last}
    state.update({"kind": "best", "best": None, "metrics": {}})
    save_checkpoint(out_dir / "checkpoints" / "best.pt", state)


def run(cfg: TrainStageConfig, data_dir: str | os.PathLike, out_dir: str | os.PathLike,
        day_checkpoint: PathLike = None, sie_checkpoint: PathLike = None,
        denoiser_checkpoint: PathLike = None, progress: bool = True) -> dict:
    """Train the stage's method; resume from ``out_dir/checkpoints/last.pt`` when present.

    Args:
        cfg: the validated stage config.
        data_dir: dataset root in the schema (e.g. data/synthnight).
        out_dir: stage output folder.
        day_checkpoint: train_day checkpoint (needed by rnw / steps and by ``init: day``).
        sie_checkpoint: pretrain_sie checkpoint (steps with ``sie_init: pretrained``).
        denoiser_checkpoint: train_denoiser checkpoint or weight file (``denoise: true``).
        progress: tqdm bar.

    Returns:
        the summary written to ``out_dir/summary.json``.

    Raises:
        SchemaError: a needed split is missing or empty (naming it and the file).
        CheckpointError: a needed checkpoint is missing or does not fit (naming the file).
    """
    out_dir = Path(out_dir)
    reader = DatasetReader(data_dir)
    seed_everything(cfg.engine.seed)  # network initialisation is part of the seeded run
    train_ds, val_ds = build_datasets(cfg, data_dir)
    eng = engine_config(cfg, len(train_ds))
    protocol = DepthProtocol(cap_m=reader.info.depth_cap_m)
    task = build_task(cfg, day_checkpoint=day_checkpoint, sie_checkpoint=sie_checkpoint,
                      denoiser_checkpoint=denoiser_checkpoint, protocol=protocol)
    io.write_json(out_dir / "config.json", to_dict(cfg))
    trainer = Trainer(task, eng, out_dir, train_ds, val_ds, resume=True, progress=progress,
                      train_name=f"{data_dir}/{cfg.data.train_split}", val_name=f"{data_dir}/{cfg.data.val_split}",
                      val_settings=validation_settings(cfg))
    t0 = time.perf_counter()
    result = trainer.fit()
    wall = time.perf_counter() - t0
    main = result["rank"] == 0  # rank 0 alone validates and writes checkpoints (torchrun)
    if val_ds is None and main:
        _write_best_from_last(out_dir)
    ran = result["steps"] - result["start_step"]
    samples = ran * eng.batch_size * result["world_size"]
    summary: dict[str, Any] = {
        "method": cfg.method,
        "init": cfg.init if cfg.is_depth else None,
        "dataset": reader.info.name,
        "train_split": cfg.data.train_split,
        "val_split": cfg.data.val_split or None,
        "train_samples": len(train_ds),
        "val_images": len(val_ds) if val_ds is not None else 0,
        "steps": result["steps"],
        "steps_this_run": ran,
        "resumed_from": result["resumed_from"],
        "epochs": result["epochs"],
        "batch_size": eng.batch_size,
        "world_size": result["world_size"],
        "device": result["device"],
        "wall_s": wall,
        # includes validation and checkpoint writing: the end-to-end rate of the stage
        "samples_per_s": samples / wall if wall > 0 and ran > 0 else None,
        "bad_steps": result["bad_steps"],
        "final_losses": result["last_losses"],
        "final_val": result["val_metrics"],
        "best": result["best"],
        "last_checkpoint": str(out_dir / "checkpoints" / "last.pt"),
        "best_checkpoint": str(out_dir / "checkpoints" / "best.pt"),
        "protocol": protocol.record() if cfg.is_depth else None,
        # what the run started from (the night run of seed s: the day prior of seed s)
        "day_checkpoint": str(day_checkpoint) if day_checkpoint else None,
        "sie_checkpoint": str(sie_checkpoint) if sie_checkpoint else None,
    }
    if main:  # another rank's summary has no validation of its own
        io.write_json(out_dir / "summary.json", summary)
    return summary

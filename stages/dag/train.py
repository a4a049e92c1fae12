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

import torch
from torch.utils.data import Dataset, Subset

from stages import io
from stages.config import ConfigError, to_dict
from stages.datasets.schema import DatasetReader, SchemaError
from stages.datasets.triplets import TripletDataset
from stages.evaluation.metrics import DepthProtocol
from stages.methods.config import TrainStageConfig, validation_settings
from stages.methods.factory import build_task
from stages.methods.registry import method_class
from stages.training import TrainConfig, Trainer, load_checkpoint, save_checkpoint, seed_everything
from stages.training.data import build_calibration_loader

__all__ = ["TrainStageConfig", "engine_config", "build_datasets", "calibration_inputs", "run"]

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


class FreshDraws(Dataset):
    """A training view of a :class:`TripletDataset` whose random draws (augmentation, the
    unpaired day frame) change at every visit of a sample, restart-proof.

    The triplet dataset draws from (seed, epoch, index) and the engine never calls
    ``set_epoch``; the engine instead seeds the global RNGs from (seed, stream position)
    before each item (stages.training.data). Setting the epoch from one draw of that RNG makes
    each visit of a sample draw anew, as a function of its stream position only.
    """

    def __init__(self, dataset: TripletDataset):
        self.dataset = dataset
        self.name, self.split = str(dataset.root), dataset.split

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict:
        self.dataset.set_epoch(int(torch.randint(0, 2**31 - 1, ())))
        return self.dataset[index]


def _check_split(reader: DatasetReader, split: str, why: str) -> None:
    try:
        entries = reader.split(split)
    except SchemaError as exc:
        raise SchemaError(f"{exc} ({why})") from exc
    if not entries:
        raise SchemaError(f"split {split} of {reader.root} is empty ({why}): {reader.root}/splits/{split}.txt")


def build_datasets(cfg: TrainStageConfig, data_dir: str | os.PathLike) -> tuple[Dataset, Dataset | None]:
    """(training dataset, validation subset or None) for ``cfg``.

    Depth methods train on ``data.frame_ids`` triplets (with unpaired day frames from
    ``data.day_split`` for the GAN prior) and validate on frame 0 of ``data.max_val_images``
    frames spread evenly over ``data.val_split`` (:func:`val_indices`), with GT; the SIE and the denoiser
    use frame 0 only (the SIE all ``frame_ids`` when ``sie.train_frames: all``).
    """
    reader = DatasetReader(data_dir)
    d = cfg.data
    _check_split(reader, d.train_split, f"data.train_split of method {cfg.method}")
    day_split = None
    if cfg.uses_prior:
        if not d.day_split:
            raise ConfigError(f"data.day_split: method {cfg.method} needs unpaired day frames for its GAN prior")
        _check_split(reader, d.day_split, f"data.day_split: unpaired day frames for the {cfg.method} prior")
        day_split = d.day_split
    task_class = method_class(cfg.method)
    frame_ids = task_class.train_frame_ids(cfg)
    common = {"height": d.height, "width": d.width, "num_scales": cfg.model.num_scales, "seed": cfg.engine.seed}
    train = FreshDraws(TripletDataset(data_dir, d.train_split, frame_ids=frame_ids,
                                      with_gt=bool(getattr(task_class, "trains_on_gt", False)),
                                      day_split=day_split, augment=d.augment, views=d.train_views, **common))
    val = None
    if d.val_split:
        _check_split(reader, d.val_split, f"data.val_split of method {cfg.method}")
        # val_views day_matched: the dataset itself reads the matched day renderings (and refuses
        # a split without them, naming it)
        full = TripletDataset(data_dir, d.val_split, frame_ids=(0,), with_gt=cfg.is_depth, augment=False,
                              views=d.val_views, **common)
        val = Subset(full, val_indices(len(full), d.max_val_images))
        val.name, val.split = str(data_dir), d.val_split  # type: ignore[attr-defined]  # for messages
    return train, val


def calibration_inputs(cfg: TrainStageConfig, data_dir: str | os.PathLike) -> list[dict[str, torch.Tensor]]:
    """The inputs over which a run of ``cfg`` re-estimates its networks' BatchNorm statistics
    before each validation (precise BN, ``engine.bn_recalibration_batches``): its task's
    ``batchnorm_inputs`` of the same fixed training batches (the engine's
    :func:`~stages.training.data.build_calibration_loader`), computed in eval mode as the engine
    does. For md2 these are the night training frames as the depth net sees them, e.g.
    ``[{"depth.encoder": (B, 3, H, W) in [0, 1]}, ...]``, one mapping per batch.

    The task is built afresh (``init`` as ``cfg`` says; pass ``init: scratch`` to skip loading a
    day prior), so only methods whose depth-net input needs no trained network qualify: an SIE
    or a denoiser in front of the depth net would enhance with untrained weights here.

    Raises:
        ConfigError: ``engine.bn_recalibration_batches`` is 0, the method names no BatchNorm
            inputs, or its depth net's input passes through a trained SIE / denoiser.
    """
    eng = cfg.engine
    if not eng.bn_recalibration_batches:
        raise ConfigError(f"engine.bn_recalibration_batches of method {cfg.method} is 0: the run re-estimates "
                          "no BatchNorm statistics")
    task_class = method_class(cfg.method)
    enhancers = sorted(set(task_class.inference_modules(cfg)) & {"sie", "denoiser"})
    if enhancers or not hasattr(task_class, "batchnorm_inputs"):
        raise ConfigError(f"calibration inputs of method {cfg.method}: its depth net's input "
                          + (f"passes through a trained {' and '.join(enhancers)}" if enhancers
                             else "is not named (no batchnorm_inputs)") + "; use a method without one (md2)")
    task = build_task(cfg)
    for module in task.modules().values():
        module.eval()
    task.bind(task.modules())
    train, _ = build_datasets(cfg, data_dir)
    with torch.no_grad():
        return [task.batchnorm_inputs(batch)
                for batch in build_calibration_loader(train, eng.bn_recalibration_batches, eng.batch_size, eng.seed)]


def val_indices(n: int, max_images: int) -> list[int]:
    """A fixed validation subset: ``max_images`` indices spread evenly over the split (so every
    sequence is represented), all of them when ``max_images`` is 0 or >= n."""
    if max_images == 0 or max_images >= n:
        return list(range(n))
    return sorted({int(round(i * (n - 1) / (max_images - 1))) for i in range(max_images)}) if max_images > 1 else [0]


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

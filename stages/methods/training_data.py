"""The datasets a trained method reads: its training set and validation subset
(:func:`build_datasets`), and the inputs over which its run re-estimates BatchNorm statistics
(:func:`calibration_inputs`). The train stage (:mod:`stages.dag.train`) trains on them; the
score stage's ``day_night_bn`` row (:mod:`stages.dag.evaluate`) rebuilds the same calibration
inputs.
"""
from __future__ import annotations

import os

import torch
from torch.utils.data import Dataset, Subset

from stages.config import ConfigError
from stages.datasets.schema import DatasetReader, SchemaError
from stages.datasets.triplets import TripletDataset
from stages.methods.train_stage_config import TrainStageConfig
from stages.methods.factory import build_task
from stages.methods.registry import method_class
from stages.training.data import build_calibration_loader

__all__ = ["FreshDraws", "build_datasets", "calibration_inputs", "val_indices"]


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

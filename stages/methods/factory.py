"""Build the engine task of a stage config, loading the checkpoints it needs.

=========  ===========================  ==========================================
method     task                         needs
=========  ===========================  ==========================================
md2        Monodepth2Task               (init: day -> day checkpoint)
rnw        RNWTask                      day checkpoint (prior; init: day)
steps      STEPSTask                    day checkpoint; SIE checkpoint unless sie_init: scratch
sie        SIEStageTask                 -
denoiser   DenoiserStageTask            -
=========  ===========================  ==========================================

``denoise: true`` (any depth method) also needs the denoiser checkpoint (a train_denoiser
checkpoint or a user's weight file). Checkpoint arguments are files or training-stage output
folders (see :func:`~stages.methods.common.resolve_checkpoint`).
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import nn

from stages.depth.nets import DepthNet
from stages.enhance import denoiser as denoiser_mod
from stages.enhance.sie import SIE, SIETask
from stages.evaluation.metrics import DepthProtocol
from stages.methods.common import build_denoiser, build_depth_net, build_pose_net, build_sie, resolve_checkpoint
from stages.methods.config import TrainStageConfig, config_from_hparams, task_hparams
from stages.methods.monodepth2 import Monodepth2Task
from stages.methods.rnw import RNWTask
from stages.methods.steps import STEPSTask
from stages.training import CheckpointError, TaskBase, load_checkpoint, load_weights
from stages.training.checkpoint import FORMAT

PathLike = str | os.PathLike | None


class SIEStageTask(SIETask, TaskBase):
    """:class:`~stages.enhance.sie.SIETask` (pretrain_sie) with the engine's defaults, the
    stage config as hparams (so the checkpoint describes itself) and model selection on the
    validation SIE loss."""

    selection_metric = "loss"
    selection_mode = "min"

    def __init__(self, cfg: TrainStageConfig):
        TaskBase.__init__(self)
        SIETask.__init__(self, cfg.sie)
        self.stage_cfg = cfg

    def hparams(self) -> dict:
        return task_hparams(self.stage_cfg)


class DenoiserStageTask(denoiser_mod.DenoiserTask, TaskBase):
    """:class:`~stages.enhance.denoiser.DenoiserTask` (train_denoiser) with the engine's
    defaults, the stage config as hparams, selection on the validation self-supervised L1."""

    selection_metric = "l1"
    selection_mode = "min"

    def __init__(self, cfg: TrainStageConfig):
        TaskBase.__init__(self)
        denoiser_mod.DenoiserTask.__init__(self, cfg.denoiser)
        self.stage_cfg = cfg

    def hparams(self) -> dict:
        return task_hparams(self.stage_cfg)


def checkpoint_config(state: Mapping[str, Any], path: Path) -> TrainStageConfig:
    """The stage config stored in a checkpoint written by :mod:`stages.train`."""
    hp = state.get("task")
    if not hp or "method" not in hp:
        raise CheckpointError(f"{path}: the checkpoint stores no stage config (task hparams); "
                              "was it written by stages.train?")
    return config_from_hparams(hp, state.get("config"), where=str(path))


def without_weight_files(cfg: TrainStageConfig) -> TrainStageConfig:
    """The config with ImageNet / init weight files removed: rebuilt nets get their weights
    from the checkpoint, and the files need not exist on this machine."""
    model = dataclasses.replace(cfg.model, imagenet_weights="", pose_imagenet_weights="")
    den = dataclasses.replace(cfg.denoiser, init_weights="")
    return dataclasses.replace(cfg, model=model, denoiser=den)


def load_day_prior(path: PathLike) -> tuple[DepthNet, Path, TrainStageConfig]:
    """The trained day depth net (architecture from its checkpoint), its file and config."""
    file = resolve_checkpoint(path, "day checkpoint (stage train_day)")
    state = load_checkpoint(file)
    cfg = without_weight_files(checkpoint_config(state, file))
    if not cfg.is_depth:
        raise CheckpointError(f"{file}: holds a '{cfg.method}' model, not a depth model (expected train_day)")
    net = build_depth_net(cfg.model)
    load_weights(file, {"depth": net})
    return net, file, cfg


def load_sie(path: PathLike, cfg: TrainStageConfig) -> SIE:
    """The pretrained SIE (pretrain_sie checkpoint) built with ``cfg.sie``."""
    file = resolve_checkpoint(path, "SIE checkpoint (stage pretrain_sie)")
    sie = build_sie(cfg.sie)
    load_weights(file, {"sie": sie})
    return sie


def load_denoiser(path: PathLike, cfg: TrainStageConfig) -> nn.Module:
    """The trained denoiser: a train_denoiser checkpoint, or a user's weight file."""
    file = resolve_checkpoint(path, "denoiser checkpoint (stage train_denoiser)")
    model = build_denoiser(without_weight_files(cfg).denoiser)
    try:
        is_ours = torch.load(file, map_location="cpu", weights_only=True).get("format") == FORMAT
    except Exception:  # unreadable files get the denoiser loader's message
        is_ours = False
    if is_ours:
        load_weights(file, {"denoiser": model})
    else:
        denoiser_mod.load_weights(model, file, cfg.denoiser.init_weights_key)
    return model


def build_task(cfg: TrainStageConfig, *, day_checkpoint: PathLike = None, sie_checkpoint: PathLike = None,
               denoiser_checkpoint: PathLike = None, protocol: DepthProtocol | None = None) -> TaskBase:
    """The engine task for ``cfg`` with every checkpoint it needs loaded.

    Raises:
        CheckpointError: a needed checkpoint is not given, missing, or does not fit (the
            message names the file and the stage that writes it).
    """
    if cfg.method == "sie":
        return SIEStageTask(cfg)
    if cfg.method == "denoiser":
        return DenoiserStageTask(cfg)
    if cfg.denoise and (denoiser_checkpoint is None or str(denoiser_checkpoint) == ""):
        raise CheckpointError("denoise: true needs denoiser_checkpoint (the train_denoiser stage's checkpoint "
                              "or a weight file)")
    denoiser = load_denoiser(denoiser_checkpoint, cfg) if cfg.denoise else None
    depth, pose = build_depth_net(cfg.model), build_pose_net(cfg.model)
    if cfg.init == "day":
        if day_checkpoint is None or str(day_checkpoint) == "":
            raise CheckpointError(f"init: day (method {cfg.method!r}) starts from the day model: pass day_checkpoint "
                                  "(the train_day stage's checkpoint), or set init: scratch")
        file = resolve_checkpoint(day_checkpoint, "day checkpoint (stage train_day)")
        try:
            load_weights(file, {"depth": depth, "pose": pose})
        except CheckpointError as exc:
            raise CheckpointError(f"init: day copies the day model's depth and pose nets, so model.* must match "
                                  f"the train_day stage: {exc}") from exc
    kwargs: dict[str, Any] = {"depth": depth, "pose": pose, "denoiser": denoiser, "protocol": protocol}
    if cfg.method == "md2":
        return Monodepth2Task(cfg, **kwargs)
    prior = None
    if cfg.uses_prior:
        if day_checkpoint is None or str(day_checkpoint) == "":
            raise CheckpointError(f"method {cfg.method!r} needs the frozen day depth prior: pass day_checkpoint "
                                  "(the train_day stage's checkpoint), or set loss.gan_weight: 0")
        prior, _, _ = load_day_prior(day_checkpoint)
    if cfg.method == "rnw":
        return RNWTask(cfg, day_prior=prior, **kwargs)
    if cfg.sie_init == "pretrained" and (sie_checkpoint is None or str(sie_checkpoint) == ""):
        raise CheckpointError("method 'steps' with sie_init: pretrained needs sie_checkpoint (the pretrain_sie "
                              "stage's checkpoint), or set sie_init: scratch (joint training only)")
    sie = load_sie(sie_checkpoint, cfg) if cfg.sie_init == "pretrained" else build_sie(cfg.sie)
    return STEPSTask(cfg, day_prior=prior, sie=sie, **kwargs)

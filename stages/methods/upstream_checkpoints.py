"""The checkpoints a method needs from other stages, and their loaders.

A method declares what it needs with ``checkpoint_needs(cfg)`` ({kind: why}); the kinds are
the keys of :data:`CHECKPOINT_STAGES`, each written by one stage and passed to
:func:`stages.dag.train.run` as ``<kind>_checkpoint``. Arguments are files or training-stage
output folders (see :func:`resolve_checkpoint`).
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
from stages.enhance.sie import SIE
from stages.methods.common import build_denoiser, build_depth_net, build_sie
from stages.methods.train_stage_config import TrainStageConfig, config_from_hparams
from stages.training import CheckpointError, load_checkpoint, load_weights
from stages.training.checkpoint import FORMAT

PathLike = str | os.PathLike | None

#: checkpoint kind -> the stage that writes it
CHECKPOINT_STAGES = {"day": "train_day", "sie": "pretrain_sie", "denoiser": "train_denoiser"}


def is_given(path: PathLike) -> bool:
    return path is not None and str(path) != ""


def resolve_checkpoint(path: PathLike, what: str) -> Path:
    """A checkpoint file from ``path``: the file itself, or, for a training stage's output
    folder, ``<path>/checkpoints/best.pt`` (``last.pt`` when no best exists).

    Args:
        path: file or folder; None / "" is an error.
        what: for messages, e.g. "day checkpoint (stage train_day)".

    Raises:
        CheckpointError: naming ``what`` and the path.
    """
    if not is_given(path):
        raise CheckpointError(f"no {what} given")
    p = Path(path)  # type: ignore[arg-type]
    if p.is_dir():
        for name in ("best.pt", "last.pt"):
            if (p / "checkpoints" / name).is_file():
                return p / "checkpoints" / name
        raise CheckpointError(f"{what}: {p} holds neither checkpoints/best.pt nor checkpoints/last.pt")
    if not p.is_file():
        raise CheckpointError(f"{what} not found: {p}")
    return p


def require(files: Mapping[str, PathLike], needs: Mapping[str, str]) -> None:
    """Raise naming the first needed checkpoint that ``files`` lacks.

    Args:
        files: kind -> path (None / "" = not given).
        needs: kind -> why (a method's ``checkpoint_needs``), e.g. "init: day (method 'md2')
            starts from the day model".

    Raises:
        CheckpointError: "<why>: pass <kind>_checkpoint (the <stage> stage's checkpoint)".
    """
    for kind, why in needs.items():
        if kind not in CHECKPOINT_STAGES:
            raise ValueError(f"unknown checkpoint kind {kind!r}; known: {list(CHECKPOINT_STAGES)}")
        if not is_given(files.get(kind)):
            raise CheckpointError(f"{why}: pass {kind}_checkpoint (the {CHECKPOINT_STAGES[kind]} stage's checkpoint)")


def checkpoint_config(state: Mapping[str, Any], path: Path) -> TrainStageConfig:
    """The stage config stored in a checkpoint written by :mod:`stages.dag.train`."""
    hp = state.get("task")
    if not hp or "method" not in hp:
        raise CheckpointError(f"{path}: the checkpoint stores no stage config (task hparams); "
                              "was it written by stages.dag.train?")
    return config_from_hparams(hp, state.get("config"), where=str(path))


def without_weight_files(cfg: TrainStageConfig) -> TrainStageConfig:
    """The config with ImageNet / init / feature-net weight files removed: rebuilt nets get their weights
    from the checkpoint, and the files need not exist on this machine."""
    model = dataclasses.replace(cfg.model, imagenet_weights="", pose_imagenet_weights="")
    den = dataclasses.replace(cfg.denoiser, init_weights="")
    loss = dataclasses.replace(cfg.loss, feature_net_weights="")
    return dataclasses.replace(cfg, model=model, denoiser=den, loss=loss)


def load_day_prior(path: PathLike) -> tuple[DepthNet, Path, TrainStageConfig]:
    """The trained day depth net (architecture from its checkpoint), its file and config."""
    file = resolve_checkpoint(path, "day checkpoint (stage train_day)")
    state = load_checkpoint(file)
    cfg = without_weight_files(checkpoint_config(state, file))
    if not cfg.is_depth:
        raise CheckpointError(f"{file}: holds a '{cfg.method}' model, not a depth model (expected train_day)")
    net = build_depth_net(cfg.model)
    load_weights(file, {"depth": net}, state=state)
    return net, file, cfg


def load_sie(path: PathLike, cfg: TrainStageConfig, state: Mapping[str, Any] | None = None) -> SIE:
    """The pretrained SIE (pretrain_sie checkpoint) built with ``cfg.sie``; ``state``: the
    checkpoint file as already read by :func:`load_checkpoint` (read here when None)."""
    file = resolve_checkpoint(path, "SIE checkpoint (stage pretrain_sie)")
    sie = build_sie(cfg.sie)
    load_weights(file, {"sie": sie}, state=state)
    return sie


def load_pretrained_sie(path: PathLike) -> tuple[SIE, TrainStageConfig]:
    """A pretrain_sie checkpoint on its own: the SIE built from the config the checkpoint
    stores (no params file needed) and that config (its ``data.height`` x ``data.width`` is
    the resolution the SIE trained at)."""
    file = resolve_checkpoint(path, "SIE checkpoint (stage pretrain_sie)")
    state = load_checkpoint(file)
    cfg = without_weight_files(checkpoint_config(state, file))
    if cfg.method != "sie":
        raise CheckpointError(f"{file}: holds a '{cfg.method}' model, not the SIE (expected stage pretrain_sie)")
    return load_sie(file, cfg, state), cfg


def load_denoiser(path: PathLike, cfg: TrainStageConfig) -> nn.Module:
    """The trained denoiser: a train_denoiser checkpoint, or a user's weight file."""
    file = resolve_checkpoint(path, "denoiser checkpoint (stage train_denoiser)")
    model = build_denoiser(without_weight_files(cfg).denoiser)
    try:
        state = torch.load(file, map_location="cpu", weights_only=True)
    except Exception:  # unreadable files get the denoiser loader's message
        state = None
    if isinstance(state, dict) and state.get("format") == FORMAT:
        load_weights(file, {"denoiser": model}, state=state)
    else:
        denoiser_mod.load_weights(model, file, cfg.denoiser.init_weights_key)
    return model


def load_feature_net(path: PathLike, seed: int = 0) -> tuple[nn.Module, Path, TrainStageConfig]:
    """The feature net ("features") of a ``feature_net`` run, or of a depth run trained with the
    feature-metric term, built as that run's config says (its ``model.encoder_layers`` and
    ``model.encoder_width``; the random initialisation it overwrites comes from its own stream,
    :func:`~stages.depth.feature_metric.build_feature_net`), in eval mode; with the file read and
    that run's config.

    Raises:
        CheckpointError: the file is missing or holds no feature net (naming the file).
    """
    from stages.depth.feature_metric import build_feature_net

    file = resolve_checkpoint(path, "loss.feature_net_weights (a feature_net run's checkpoint)")
    state = load_checkpoint(file)
    cfg = checkpoint_config(state, file)
    if "features" not in state.get("modules", {}):
        raise CheckpointError(f"{file}: method {cfg.method!r} with loss.feature_metric {cfg.loss.feature_metric}: no "
                              "feature net in this checkpoint (a feature_net run, or a depth run with feature_metric > 0)")
    net = build_feature_net(cfg.model.encoder_layers, cfg.model.encoder_width, seed)
    load_weights(file, {"features": net}, state=state)
    return net.eval(), file, cfg

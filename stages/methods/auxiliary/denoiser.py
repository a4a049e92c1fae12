"""Denoiser training (the ``train_denoiser`` stage) as a task of the training engine:
``method: denoiser``.

The blind-spot denoiser (:mod:`stages.enhance.denoiser`, after AP-BSN) trained
self-supervised on night frames; depth methods with ``denoise: true`` run it frozen first.
"""
from __future__ import annotations

from typing import Any, Iterable, Mapping

import torch
from torch import Tensor

from stages.config import ConfigError
from stages.enhance.denoiser import (BlindSpotDenoiser, DenoiserConfig, check_image, denoise, load_weights,
                                     noise_sigma, self_supervised_loss)
from stages.evaluation.metrics import DepthProtocol
from stages.imaging import random_crop
from stages.methods.upstream_checkpoints import PathLike
from stages.methods.train_stage_config import TrainStageConfig
from stages.methods.auxiliary.network_training import NetworkTrainingTask
from stages.methods.registry import register


def _target_frames(batch: Mapping[str, Any]) -> Tensor:
    if "color" not in batch:
        raise KeyError(f"DenoiserTask: the batch has no 'color' (keys: {sorted(batch)})")
    color = batch["color"]
    if color.ndim == 5:
        color = color[:, 0]
    check_image(color, "DenoiserTask: batch['color']")
    return color


@register("denoiser")
class DenoiserTask(NetworkTrainingTask):
    """Training-engine task that trains the blind-spot denoiser on night frames (optimiser "G").

    :class:`~stages.methods.auxiliary.network_training.NetworkTrainingTask` with ``modules()`` =
    {"denoiser"}; model selection on the validation self-supervised "l1" (min). Uses the target frame of the triplet batch,
    "color" (B, F, 3, H, W) in [0, 1] (a plain (B, 3, H, W) is accepted too).
    """

    selection_metric = "l1"
    selection_mode = "min"
    module_name = "denoiser"

    def __init__(self, cfg: DenoiserConfig | None = None, model: BlindSpotDenoiser | None = None, *,
                 stage_cfg: TrainStageConfig | None = None):
        cfg = cfg or DenoiserConfig()
        super().__init__(cfg, model if model is not None else BlindSpotDenoiser(cfg), stage_cfg)
        if self.cfg.init_weights:
            load_weights(self.model, self.cfg.init_weights, self.cfg.init_weights_key)

    @classmethod
    def validate_config(cls, cfg: TrainStageConfig, section: str) -> None:
        super().validate_config(cfg, section)
        if cfg.denoise:
            raise ConfigError(f"{section}.denoise: method 'denoiser' trains the denoiser; it cannot also apply one")

    @classmethod
    def build(cls, cfg: TrainStageConfig, files: Mapping[str, PathLike],
              protocol: DepthProtocol | None = None) -> "DenoiserTask":
        """The train_denoiser task of a stage config (selection on the validation
        self-supervised L1; the stage config as hparams)."""
        return cls(cfg.denoiser, stage_cfg=cfg)

    def training_step(self, batch: Mapping[str, Any], step: int) -> dict[str, Tensor]:
        """Returns "G" (self-supervised L1 at the training PD stride) and "l1" (its detached copy)."""
        (noisy,) = random_crop(self.cfg.crop_size, _target_frames(batch))
        # the engine binds DDP wrappers in self.nets; standalone use falls back to the model
        loss = self_supervised_loss(self.nets.get("denoiser", self.model), noisy, self.cfg.train_stride)
        return {"G": loss, "l1": loss.detach()}

    @torch.no_grad()
    def validate(self, batches: Iterable[Mapping[str, Any]]) -> dict[str, float]:
        """Means over images of: "l1" (self-supervised L1 at the training stride, as in training),
        "sigma_in" and "sigma_out" (:func:`noise_sigma` of the input and of the
        :func:`denoise` output, [0, 1] units) and their ratio "sigma_ratio" (< 1 = less noise)."""
        sums = {"l1": 0.0, "sigma_in": 0.0, "sigma_out": 0.0}
        count = 0
        for batch in batches:
            noisy = _target_frames(batch)
            n = noisy.shape[0]
            out = denoise(self.model, noisy, self.cfg.test_stride, self.cfg.refine_steps, self.cfg.refine_prob)
            sums["l1"] += float(self_supervised_loss(self.model, noisy, self.cfg.train_stride)) * n
            sums["sigma_in"] += float(noise_sigma(noisy).sum())
            sums["sigma_out"] += float(noise_sigma(out).sum())
            count += n
        if count == 0:
            raise ValueError("DenoiserTask.validate: no validation batches")
        result = {k: v / count for k, v in sums.items()}
        result["sigma_ratio"] = result["sigma_out"] / max(result["sigma_in"], 1e-12)
        return result

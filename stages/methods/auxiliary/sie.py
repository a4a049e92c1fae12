"""SIE pretraining (the ``pretrain_sie`` stage) as a task of the training engine: ``method: sie``.

The self-supervised illumination estimator (:mod:`stages.enhance.sie`) trained alone on night
frames with its own loss (fidelity + 24-neighbour smoothness over its stages); STEPS and
SIE+MD2 start from this checkpoint (``sie_init: pretrained``).
"""
from __future__ import annotations

from typing import Any, Iterable, Mapping

import torch
from torch import Tensor

from stages.enhance.sie import SIE, SIEConfig, batch_statistics, enhance, sie_loss_from_config
from stages.evaluation.metrics import DepthProtocol
from stages.imaging import random_crop, to_gray
from stages.methods.upstream_checkpoints import PathLike
from stages.methods.train_stage_config import TrainStageConfig
from stages.methods.auxiliary.network_training import NetworkTrainingTask
from stages.methods.registry import register


def _batch_gray(batch: Mapping[str, Any], frames: str) -> tuple[Tensor, Tensor | None]:
    """Grayscale (N, 1, H, W) and matching colour (N, 3, H, W) or None from a triplet batch;
    ``frames`` = "target" takes frame index 0, "all" flattens every frame into the batch."""
    if "gray" in batch:
        gray = batch["gray"]
    elif "color" in batch:
        color = batch["color"]
        gray = to_gray(color.flatten(0, 1)).unflatten(0, color.shape[:2])
    else:
        raise KeyError(f"SIETask: the batch has neither 'gray' nor 'color' (keys: {sorted(batch)})")
    if gray.ndim != 5 or gray.shape[2] != 1:
        raise ValueError(f"SIETask: batch['gray'] must be (B, F, 1, H, W), got {tuple(gray.shape)}")
    color = batch.get("color")
    if frames == "target":
        return gray[:, 0], (color[:, 0] if color is not None else None)
    return gray.flatten(0, 1), (color.flatten(0, 1) if color is not None else None)


@register("sie")
class SIETask(NetworkTrainingTask):
    """Training-engine task that pre-trains the SIE alone on night frames (one optimiser, "G").

    :class:`~stages.methods.auxiliary.network_training.NetworkTrainingTask` with ``modules()`` =
    {"sie"}; model selection on the validation "loss" (min). The batch is the triplet-dataset dict: "gray"
    (B, F, 1, H, W) in [0, 1] (or "color" (B, F, 3, H, W), converted with :func:`to_gray`).
    """

    selection_metric = "loss"
    selection_mode = "min"
    module_name = "sie"

    def __init__(self, cfg: SIEConfig | None = None, model: SIE | None = None, *,
                 stage_cfg: TrainStageConfig | None = None):
        cfg = cfg or SIEConfig()
        super().__init__(cfg, model if model is not None else SIE(cfg), stage_cfg)

    @classmethod
    def train_frame_ids(cls, cfg: TrainStageConfig) -> tuple[int, ...]:
        """Frame 0 only, or the triplet with ``sie.train_frames: all``."""
        return cfg.data.frame_ids if cfg.sie.train_frames == "all" else (0,)

    @classmethod
    def build(cls, cfg: TrainStageConfig, files: Mapping[str, PathLike],
              protocol: DepthProtocol | None = None) -> "SIETask":
        """The pretrain_sie task of a stage config (the SIE from ``cfg.sie``; selection on
        the validation SIE loss; the stage config as hparams, so the checkpoint describes
        itself)."""
        return cls(cfg.sie, stage_cfg=cfg)

    def _losses(self, batch: Mapping[str, Any], crop: int = 0) -> tuple[dict[str, Tensor], Tensor, Tensor, Tensor]:
        gray, color = _batch_gray(batch, self.cfg.train_frames)
        if color is None:
            (gray,) = random_crop(crop, gray)
        else:
            gray, color = random_crop(crop, gray, color)
        # the engine binds DDP wrappers in self.nets; standalone use falls back to the model
        out = self.nets.get("sie", self.model)(gray)
        losses = sie_loss_from_config(out, self.cfg)
        enhanced = enhance(color if color is not None else gray, out.illumination[0])
        return losses, gray, out.illumination[0], enhanced

    def training_step(self, batch: Mapping[str, Any], step: int) -> dict[str, Tensor]:
        """Returns "G" (the loss to minimise) and detached scalar logs: "fidelity", "smooth",
        "illumination_mean" (stage 1) and "enhanced_mean"."""
        losses, _, x, enhanced = self._losses(batch, self.cfg.crop_size)
        return {
            "G": losses["loss"],
            "fidelity": losses["fidelity"].detach(),
            "smooth": losses["smooth"].detach(),
            "illumination_mean": x.detach().mean(),
            "enhanced_mean": enhanced.detach().mean(),
        }

    @torch.no_grad()
    def validate(self, batches: Iterable[Mapping[str, Any]]) -> dict[str, float]:
        """Means over ``batches`` (weighted by images) of: "loss", "fidelity", "smooth",
        "input_mean" (grayscale input brightness, [0, 1]), "enhanced_mean" (stage-1 enhanced
        colour brightness, [0, 1]), "illumination_mean" and "active_share" (Phi_E's first ReLU,
        :meth:`~stages.enhance.sie.IlluminationEstimator.active_share`, stage 1). BatchNorm normalises each batch by
        its own statistics, as in training, and the running statistics are left as they are
        (:func:`~stages.enhance.sie.batch_statistics`: in eval mode the three stages share
        running statistics that fit none of them, and that loss did not follow training)."""
        sums: dict[str, float] = {}
        count = 0
        with batch_statistics(self.model):
            for batch in batches:
                losses, gray, x, enhanced = self._losses(batch)
                n = gray.shape[0]
                values = {
                    "loss": losses["loss"],
                    "fidelity": losses["fidelity"],
                    "smooth": losses["smooth"],
                    "input_mean": gray.mean(),
                    "enhanced_mean": enhanced.mean(),
                    "illumination_mean": x.mean(),
                    "active_share": self.model.illumination_net.active_share(gray),
                }
                for key, value in values.items():
                    sums[key] = sums.get(key, 0.0) + float(value) * n
                count += n
        if count == 0:
            raise ValueError("SIETask.validate: no validation batches")
        return {key: value / count for key, value in sums.items()}

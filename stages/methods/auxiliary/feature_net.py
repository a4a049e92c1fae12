"""Pretraining FeatDepth's feature net alone (``method: feature_net``), for a depth run that uses
it frozen (``loss.feature_net_weights``), as FeatDepth's ``mono_fm`` uses an autoencoder trained
beforehand. Trained on the target frames of the stage's split with the feature net's own
objective (:func:`~stages.depth.feature_metric.feature_net_loss`): reconstruction plus the
discriminative and convergent terms (``loss.feature_dis``, ``loss.feature_cvt``). Not a stage of
the DAG: run it with the day prior's section, e.g.::

    .venv/bin/python -m stages.tooling.pipeline train_day --seed 1024 --set method=feature_net \\
        --set engine.max_steps=2000 --path data_dir=data/synthnight --path out_dir=/tmp/features/seed1024
"""
from __future__ import annotations

from typing import Any, Iterable, Mapping

import torch
from torch import Tensor

from stages.config import ConfigError
from stages.depth.feature_metric import FeatureAutoencoder, feature_net_loss
from stages.evaluation.metrics import DepthProtocol
from stages.methods.upstream_checkpoints import PathLike
from stages.methods.train_stage_config import TrainStageConfig
from stages.methods.auxiliary.network_training import NetworkTrainingTask
from stages.methods.registry import register


def _target_frames(batch: Mapping[str, Any]) -> Tensor:
    """(B, 1, 3, H, W): frame 0 of a triplet batch's "color" (B, F, 3, H, W) in [0, 1]."""
    if "color" not in batch:
        raise KeyError(f"FeatureNetTask: the batch has no 'color' (keys: {sorted(batch)})")
    color = batch["color"]
    if color.dim() != 5:
        raise ValueError(f"FeatureNetTask: batch['color'] must be (B, F, 3, H, W), got {tuple(color.shape)}")
    return color[:, :1]


@register("feature_net")
class FeatureNetTask(NetworkTrainingTask):
    """The feature net (:class:`~stages.depth.feature_metric.FeatureAutoencoder` of
    ``model.encoder_layers`` / ``model.encoder_width``, the depth net's) under the checkpoint
    name "features", trained on frame 0 of the stage's split; one optimiser "G" at the engine's
    learning rate; selection on the validation objective ("loss", min). Not a depth method.
    """

    selection_metric = "loss"
    selection_mode = "min"
    module_name = "features"

    def __init__(self, cfg: TrainStageConfig):
        # The network config of NetworkTrainingTask is the loss section here: the feature net's
        # own settings are its regularisation weights (loss.feature_dis, loss.feature_cvt); it has
        # no lr of its own (param_groups below uses the engine's).
        super().__init__(cfg.loss, FeatureAutoencoder(cfg.model.encoder_layers, cfg.model.encoder_width), cfg)
        self.features = self.model

    @classmethod
    def validate_config(cls, cfg: TrainStageConfig, section: str) -> None:
        super().validate_config(cfg, section)
        cfg.require_defaults(section, ("denoise",))
        if cfg.loss.feature_net_weights:
            raise ConfigError(f"{section}.loss.feature_net_weights: method 'feature_net' trains the feature net; "
                              "it starts from scratch")

    @classmethod
    def build(cls, cfg: TrainStageConfig, files: Mapping[str, PathLike],
              protocol: DepthProtocol | None = None) -> "FeatureNetTask":
        return cls(cfg)

    def param_groups(self) -> dict[str, list[dict]]:
        """The engine's learning rate and weight decay (the feature net has no config of its own)."""
        return {"G": [{"params": list(self.model.parameters()), "name": self.module_name}]}

    def _loss(self, net: Any, frames: Tensor) -> dict[str, Tensor]:
        levels, _, recon = net(frames)
        return feature_net_loss(levels, recon, frames[:, 0], self.cfg.feature_dis, self.cfg.feature_cvt)

    def training_step(self, batch: Mapping[str, Any], step: int) -> dict[str, Tensor]:
        """Returns "G" (:func:`feature_net_loss` of frame 0) and its parts."""
        out = self._loss(self.nets.get("features", self.model), _target_frames(batch))
        return {"G": out["loss"], "reconstruction": out["reconstruction"], "regularisation": out["regularisation"]}

    @torch.no_grad()
    def validate(self, batches: Iterable[Mapping[str, Any]]) -> dict[str, float]:
        """Means over images of the objective ("loss") and its parts, the net in eval mode."""
        sums = {"loss": 0.0, "reconstruction": 0.0, "regularisation": 0.0}
        count = 0
        for batch in batches:
            frames = _target_frames(batch)
            out = self._loss(self.model, frames)
            for key in sums:
                sums[key] += float(out[key]) * frames.shape[0]
            count += frames.shape[0]
        if count == 0:
            raise ValueError("FeatureNetTask.validate: no validation batches")
        return {k: v / count for k, v in sums.items()}

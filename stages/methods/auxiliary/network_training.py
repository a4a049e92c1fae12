"""The shared frame of the stages that train one image network alone (SIE pretraining,
:mod:`stages.methods.auxiliary.sie`, and the denoiser, :mod:`stages.methods.auxiliary.denoiser`,
on night frames; FeatDepth's feature net, :mod:`stages.methods.auxiliary.feature_net`, on the
day prior's): not a method itself (nothing is registered here)."""
from __future__ import annotations

from typing import Any, Mapping

from torch import nn

from stages.config import to_dict
from stages.methods.train_stage_config import TrainStageConfig, task_hparams
from stages.training.task import TaskBase


class NetworkTrainingTask(TaskBase):
    """One network ``model`` under the checkpoint name :attr:`module_name`, one optimiser "G"
    with the network config's ``lr`` and ``weight_decay``, no extra state, frame 0 of the
    triplet batch; not a depth method.

    Args:
        cfg: the network's own config (``SIEConfig`` / ``DenoiserConfig``: ``lr``, ``weight_decay``).
        model: the network.
        stage_cfg: the stage config when built for a pipeline stage (then the checkpoint's
            hparams), else None (the network config is the hparams).
    """

    module_name = ""
    is_depth = False

    def __init__(self, cfg: Any, model: nn.Module, stage_cfg: TrainStageConfig | None = None):
        TaskBase.__init__(self)
        self.cfg, self.model, self.stage_cfg = cfg, model, stage_cfg

    @classmethod
    def validate_config(cls, cfg: TrainStageConfig, section: str) -> None:
        cfg.require_defaults(section, ("input_enhancement", "mask"))

    @classmethod
    def checkpoint_needs(cls, cfg: TrainStageConfig) -> dict[str, str]:
        return {}

    @classmethod
    def uses_day_frames(cls, cfg: TrainStageConfig) -> bool:
        return False

    @classmethod
    def train_frame_ids(cls, cfg: TrainStageConfig) -> tuple[int, ...]:
        """The target frame only."""
        return (0,)

    def modules(self) -> dict[str, nn.Module]:
        return {self.module_name: self.model}

    def param_groups(self) -> dict[str, list[dict]]:
        return {"G": [{"params": list(self.model.parameters()), "lr": self.cfg.lr,
                       "weight_decay": self.cfg.weight_decay, "name": self.module_name}]}

    def hparams(self) -> dict:
        """The stage config (flattened, :func:`~stages.methods.train_stage_config.task_hparams`) when built
        for a stage, else the network config."""
        return task_hparams(self.stage_cfg) if self.stage_cfg is not None else to_dict(self.cfg)

    def extra_state(self) -> dict:
        return {}

    def load_extra_state(self, state: Mapping[str, Any]) -> None:
        if state:
            raise ValueError(f"{type(self).__name__} keeps no extra state, got keys {sorted(state)}")

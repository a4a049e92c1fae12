"""SIE + MonoDepth2 as a task of the training engine: ``method: sie_md2``.

The pretrained SIE (the ``pretrain_sie`` checkpoint) frozen in front of MonoDepth2: every frame
of the triplet (after the optional frozen denoiser and classical enhancement) is enhanced with
the SIE's stage-1 illumination, I' = clamp(I / x, 0, 1) (:func:`~stages.methods.depth.sie_front.sie_enhance_frame`,
the inference STEPS runs), and MonoDepth2's objective trains the depth and pose nets on I'.
No GAN prior, no photometric mask, no SIE loss. Against ``md2`` it measures what the enhancer
alone brings; against ``steps`` how much of STEPS is the enhancer rather than the joint
training, the day prior and M_uc.

Differs from ``steps`` with ``joint: false, mask: none, loss.gan_weight: 0``: there the SIE
stays in STEPS's training path (stages 2-3 on frame 0 for a loss that is not added); here
the frozen SIE runs once per frame in inference mode, as at test time.
"""
from __future__ import annotations

from typing import Any, Callable, Mapping

import torch
from torch import nn

from stages.enhance.sie import SIE
from stages.methods.upstream_checkpoints import PathLike, load_sie
from stages.methods.common import build_sie, frames_of, preprocess
from stages.methods.train_stage_config import TrainStageConfig
from stages.methods.depth.md2 import Monodepth2Task
from stages.methods.registry import register
from stages.methods.depth.sie_front import sie_enhance_frame, sie_frame0


@register("sie_md2")
class SIEMonodepth2Task(Monodepth2Task):
    """Modules: "depth", "pose" (trained), "sie" (frozen), ["denoiser"] (frozen). One
    optimiser "G" (depth + pose).

    Args:
        cfg: the stage config (``method: sie_md2``).
        sie: the pretrained SIE (frozen here).
        **kwargs: see :class:`Monodepth2Task`.
    """

    def __init__(self, cfg: TrainStageConfig, *, sie: SIE, **kwargs: Any):
        super().__init__(cfg, **kwargs)
        self.sie = sie

    @classmethod
    def validate_config(cls, cfg: TrainStageConfig, section: str) -> None:
        """MD2's checks (``mask: none``, ``joint`` unused); the SIE must be the pretrained one."""
        super().validate_config(cfg, section)
        cfg.require_defaults(section, ("sie_init",))

    @classmethod
    def checkpoint_needs(cls, cfg: TrainStageConfig) -> dict[str, str]:
        return {**super().checkpoint_needs(cfg),
                "sie": "method 'sie_md2' puts the pretrained SIE, frozen, in front of MonoDepth2"}

    @classmethod
    def build_parts(cls, cfg: TrainStageConfig, files: Mapping[str, PathLike]) -> dict[str, Any]:
        return {**super().build_parts(cfg, files), "sie": load_sie(files.get("sie"), cfg)}

    @classmethod
    def inference_modules(cls, cfg: TrainStageConfig) -> dict[str, Callable[[], nn.Module]]:
        return {**super().inference_modules(cfg), "sie": lambda: build_sie(cfg.sie)}

    @classmethod
    def frame0(cls, cfg: TrainStageConfig, nets: Mapping[str, Callable], color: torch.Tensor,
               with_mask: bool = False) -> dict[str, torch.Tensor]:
        """MD2's frame-0 pipeline on the SIE-enhanced frame ("illumination", "enhanced" added;
        no mask)."""
        return sie_frame0(cfg, nets, color)

    def modules(self) -> dict[str, nn.Module]:
        return {**super().modules(), "sie": self.sie}

    def frozen_modules(self) -> set[str]:
        return super().frozen_modules() | {"sie"}

    def prepare(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """{"frames": I' (B, F, 3, H, W) in [0, 1], every frame enhanced by the frozen SIE}."""
        raw = preprocess(frames_of(batch), self.cfg, self.nets.get("denoiser", self.denoiser))
        b, f = raw.shape[:2]
        with torch.no_grad():
            out = sie_enhance_frame(self.nets.get("sie", self.sie), raw.reshape(b * f, *raw.shape[2:]))
        return {"frames": out["enhanced"].reshape(raw.shape)}

"""STEPS (Zheng et al., ICRA 2023) as a task of the training engine: ``method: steps``.

RNW's frame (:class:`~stages.methods.depth.rnw.RNWTask`: MonoDepth2 + frozen day prior + PatchGAN)
with the self-supervised illumination estimator (SIE) in front of the depth and pose nets
(docs/method.md sections 1-4):

* every frame of the triplet (after the optional frozen denoiser) goes through the SIE as
  grayscale: illumination x = Phi_E(gray); the enhanced colour triplet
  I' = clamp(I / x_stage1, 0, 1) feeds the depth net, the pose net and the photometric loss
  (the training-only stages 2-3 run on frame 0, whose loss and M_uc use them, unless
  ``sie.train_frames: all``; see :meth:`STEPSTask.illumination`);
* ``joint: true``: I' is not detached, so the depth losses train the SIE too, and the SIE's
  own loss (fidelity + 24-neighbour smoothness over its stages) is added with
  ``loss.sie_weight`` (S_weight, 0.15 nuScenes); the SIE is its own param group (weight
  decay ``sie.weight_decay`` = 3e-4, lr ``sie.lr``) in optimiser G.
  ``joint: false`` ("separate" in the ablation): the SIE is loaded from the pretrain_sie
  checkpoint, frozen (eval mode, no gradient) and its loss is not added;
* ``mask: muc``: the bridge mask M_uc of frame 0's last-stage illumination (before the
  upper clamp, detached) multiplies every per-pixel photometric term (warped and identity)
  before the per-pixel minimum at all scales (mean not renormalised; smoothness not masked);
  ``mask: mh`` the hard band M_h on the enhanced grayscale; ``mask: none`` nothing;
* the GAN prior exactly as RNW (on I'-driven night disparities).
"""
from __future__ import annotations

from typing import Any, Callable, Mapping

import torch
from torch import nn

from stages.config import ConfigError
from stages.enhance.masks import hard_band_mask
from stages.enhance.sie import SIE, enhance, sie_loss_from_config
from stages.imaging import to_gray
from stages.methods.upstream_checkpoints import PathLike, load_sie
from stages.methods.common import build_sie, frames_of, preprocess
from stages.methods.train_stage_config import TrainStageConfig
from stages.methods.registry import register
from stages.methods.depth.rnw import RNWTask
from stages.methods.depth.sie_front import muc, sie_frame0


@register("steps")
class STEPSTask(RNWTask):
    """Modules: "depth", "pose", "sie" (trained when ``joint``, else frozen), "disc",
    "day_prior" (frozen), ["denoiser"] (frozen). Optimisers "G" (depth + pose, and the SIE
    group when joint) then "D".

    Args:
        cfg: the stage config (``method: steps``).
        sie: the SIE to use (default: built from ``cfg.sie``), e.g. pretrained.
        **kwargs: see :class:`RNWTask` (``day_prior``) and :class:`Monodepth2Task`.
    """

    mask_output = True

    def __init__(self, cfg: TrainStageConfig, *, sie: SIE | None = None, **kwargs: Any):
        super().__init__(cfg, **kwargs)
        self.sie = sie if sie is not None else build_sie(cfg.sie)

    @classmethod
    def validate_config(cls, cfg: TrainStageConfig, section: str) -> None:
        """Any ``mask``; ``joint: false`` (separate) freezes the SIE, so it must be pretrained."""
        if not cfg.joint and cfg.sie_init != "pretrained":
            raise ConfigError(f"{section}.joint: false (separate) freezes the SIE, so sie_init must be "
                              f"'pretrained', got {cfg.sie_init!r}")

    @classmethod
    def checkpoint_needs(cls, cfg: TrainStageConfig) -> dict[str, str]:
        needs = super().checkpoint_needs(cfg)
        if cfg.sie_init == "pretrained":
            needs["sie"] = ("method 'steps' with sie_init: pretrained starts from the pretrained SIE (or set "
                            "sie_init: scratch, joint training only)")
        return needs

    @classmethod
    def build_parts(cls, cfg: TrainStageConfig, files: Mapping[str, PathLike]) -> dict[str, Any]:
        """RNW's parts, then the SIE (pretrained, or freshly initialised)."""
        parts = super().build_parts(cfg, files)
        parts["sie"] = load_sie(files.get("sie"), cfg) if cfg.sie_init == "pretrained" else build_sie(cfg.sie)
        return parts

    @classmethod
    def inference_modules(cls, cfg: TrainStageConfig) -> dict[str, Callable[[], nn.Module]]:
        return {**super().inference_modules(cfg), "sie": lambda: build_sie(cfg.sie)}

    @classmethod
    def frame0(cls, cfg: TrainStageConfig, nets: Mapping[str, Callable], color: torch.Tensor,
               with_mask: bool = False) -> dict[str, torch.Tensor]:
        """MD2's frame-0 pipeline with the SIE before the depth net (:func:`sie_frame0`;
        ``with_mask`` runs all its stages for M_uc)."""
        return sie_frame0(cfg, nets, color, cfg.loss if with_mask else None)

    def modules(self) -> dict[str, nn.Module]:
        return {**super().modules(), "sie": self.sie}

    def frozen_modules(self) -> set[str]:
        return super().frozen_modules() | (set() if self.cfg.joint else {"sie"})

    def param_groups(self) -> dict[str, list[dict]]:
        groups = super().param_groups()
        if self.cfg.joint:
            groups["G"].append({"params": list(self.sie.parameters()), "name": "sie",
                                "lr": self.cfg.sie.lr, "weight_decay": self.cfg.sie.weight_decay})
        return groups

    def prepare(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """{"frames": I' (B, F, 3, H, W), "raw": the SIE's input frames, "sie": SIEOutput
        over the B * F frames (frame-major per sample), "mask_illumination": frame 0's
        (B, 1, H, W)}."""
        raw = preprocess(frames_of(batch), self.cfg, self.nets.get("denoiser", self.denoiser))
        b, f = raw.shape[:2]
        with torch.set_grad_enabled(self.cfg.joint and torch.is_grad_enabled()):
            out, x1, mask_x = self.illumination(raw)
        flat = raw.reshape(b * f, *raw.shape[2:])
        enhanced = enhance(flat, x1.reshape(b * f, *x1.shape[2:])).reshape(raw.shape)
        return {"frames": enhanced, "raw": raw, "sie": out, "mask_illumination": mask_x}

    def illumination(self, raw: torch.Tensor):
        """The SIE on the frames (B, F, 3, H, W): (SIEOutput for its loss, stage-1 illumination
        (B, F, 1, H, W) for the enhancement, frame 0's last-stage illumination (B, 1, H, W)
        for M_uc).

        ``sie.train_frames: target`` (default, as in pretrain_sie): all stages on frame 0 only
        (its loss and its stage-3 illumination for M_uc are all the method uses), stage 1 alone
        on the sources (their enhancement), which makes the training-only self-calibration
        three times cheaper. ``all``: all stages on every frame, the SIE loss over all frames.
        The DDP-wrapped SIE is called so that its last call covers every parameter.
        """
        b, f = raw.shape[:2]
        sie = self.nets["sie"]
        gray = to_gray(raw.reshape(b * f, *raw.shape[2:])).reshape(b, f, 1, *raw.shape[-2:])
        if self.cfg.sie.train_frames == "target" and f > 1:
            sources = sie(gray[:, 1:].reshape(b * (f - 1), *gray.shape[2:]), stages=1).illumination[0]
            out = sie(gray[:, 0])
            x1 = torch.cat([out.illumination[0][:, None], sources.reshape(b, f - 1, *sources.shape[1:])], dim=1)
            return out, x1, out.mask_illumination
        out = sie(gray.reshape(b * f, *gray.shape[2:]))
        per_frame = out.mask_illumination.reshape(b, f, *out.mask_illumination.shape[1:])
        return out, out.illumination[0].reshape(b, f, *out.illumination[0].shape[1:]), per_frame[:, 0]

    def pixel_weight(self, prep: Mapping[str, Any]) -> torch.Tensor | None:
        """``mask: muc``: M_uc of frame 0's last-stage illumination; ``mh``: the hard band M_h
        on the enhanced target's grayscale (0..255 levels ``loss.mh_low``..``mh_high``);
        ``none``: None."""
        if self.cfg.mask == "muc":
            return muc(prep["mask_illumination"], self.cfg.loss)
        if self.cfg.mask == "mh":
            return hard_band_mask(to_gray(prep["frames"][:, 0]), self.cfg.loss.mh_low, self.cfg.loss.mh_high)
        return super().pixel_weight(prep)

    def extra_generator_loss(self, prep: Mapping[str, Any], batch: Mapping[str, Any]) -> tuple[torch.Tensor | None, dict]:
        out = prep["sie"]
        logs = {"illumination_mean": out.illumination[0].detach().mean(),
                "enhanced_mean": prep["frames"].detach().mean()}
        if self.cfg.mask == "muc":
            logs["bridge_mask_mean"] = self.pixel_weight(prep).mean()  # type: ignore[union-attr]
        if not self.cfg.joint:
            return None, logs
        terms = sie_loss_from_config(out, self.cfg.sie)
        logs["sie_loss"] = terms["loss"].detach()
        return self.cfg.loss.sie_weight * terms["loss"], logs

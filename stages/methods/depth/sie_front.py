"""The SIE in front of a depth net, as the methods that put it there share it (STEPS,
:mod:`stages.methods.depth.steps`, and SIE+MD2, :mod:`stages.methods.depth.sie_md2`): the
enhancement of one frame batch, the bridge mask M_uc of its illumination, and the frame-0
inference (enhance, then the depth net on I').
"""
from __future__ import annotations

from typing import Callable, Mapping

import torch

from stages.enhance.masks import bridge_mask
from stages.enhance.sie import enhance
from stages.imaging import to_gray
from stages.methods.common import depth_prediction, frame0_input
from stages.methods.train_stage_config import LossConfig, TrainStageConfig


def muc(mask_illumination: torch.Tensor, loss: LossConfig) -> torch.Tensor:
    """The bridge mask M_uc (B, 1, H, W) in (0, 1] of the last-stage illumination, with the
    band and fall-off settings of ``loss`` (``mask_a``, ``mask_b``, ``mask_p``, ``mask_q``,
    ``mask_lb_floor``)."""
    return bridge_mask(mask_illumination, loss.mask_a, loss.mask_b, loss.mask_p, loss.mask_q, loss.mask_lb_floor)


def sie_enhance_frame(sie: Callable, frame: torch.Tensor, mask_loss: LossConfig | None = None) -> dict[str, torch.Tensor]:
    """The SIE's inference on one frame batch: illumination x (stage 1) and I' = clamp(I / x, 0, 1).

    Args:
        sie: the SIE (in its current mode; eval for inference).
        frame: (B, 3, H, W) RGB in [0, 1], after the common preprocessing.
        mask_loss: when given, run every stage (not just stage 1) and also return the bridge
            mask M_uc with these settings.

    Returns:
        "illumination" (B, 1, H, W) in [1e-4, 1], "enhanced" (B, 3, H, W) in [0, 1]; with
        ``mask_loss`` also "mask_illumination" (B, 1, H, W) and "bridge_mask" (B, 1, H, W).
    """
    gray = to_gray(frame)
    out: dict[str, torch.Tensor] = {}
    if mask_loss is not None:
        so = sie(gray)
        x = so.illumination[0]
        out["mask_illumination"] = so.mask_illumination
        out["bridge_mask"] = muc(so.mask_illumination, mask_loss)
    else:
        x = sie.estimate_illumination(gray)
    out["illumination"] = x
    out["enhanced"] = enhance(frame, x)
    return out


def sie_frame0(cfg: TrainStageConfig, nets: Mapping[str, Callable], color: torch.Tensor,
               mask_loss: LossConfig | None = None) -> dict[str, torch.Tensor]:
    """The frame-0 inference of a method with the SIE in front of its depth net (STEPS,
    SIE+MD2): :func:`~stages.methods.common.frame0_input`, :func:`sie_enhance_frame` (with
    ``mask_loss``: every stage and M_uc), the depth net on I'. See
    :meth:`~stages.methods.depth.md2.Monodepth2Task.frame0` for the arguments and outputs."""
    out = sie_enhance_frame(nets["sie"], frame0_input(color, cfg, nets.get("denoiser")), mask_loss)
    out.update(depth_prediction(out["enhanced"], cfg, nets["depth"]))
    return out

"""Pieces every method shares: network builders, the input preprocessing (denoiser, classical
enhancement) and the two halves of every depth method's frame-0 inference
(:func:`frame0_input`, :func:`depth_prediction`); each method's ``frame0`` puts its own step
(STEPS: the SIE) between them.

Preprocessing order, the same in training, validation and prediction::

    night RGB (B, F, 3, H, W) in [0, 1]
      -> denoiser (frozen, when ``denoise``)            stages.enhance.denoiser.denoise
      -> classical enhancement (``input_enhancement``)  he | clahe | mcie (stages.enhance.classical)
      -> the method's own step (STEPS, SIE+MD2: x = Phi_E(gray), I' = clamp(I / x, 0, 1))
      -> depth / pose nets and the photometric loss

The photometric loss compares the *enhanced* frames (the HE+MonoDepth2 row trains on
HE-equalised images, RNW on MCIE-equalised ones, STEPS on I').
"""
from __future__ import annotations

from typing import Any, Callable, Mapping

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from stages.depth.nets import POSE_SCALE, DepthNet, PoseNet, disp_to_depth, init_disparity_heads
from stages.depth.resnet import load_imagenet_weights
from stages.enhance import classical
from stages.enhance import denoiser as denoiser_mod
from stages.enhance.sie import SIE, SIEConfig
from stages.methods.train_stage_config import EnhancementConfig, ModelConfig, TrainStageConfig


# ----------------------------------------------------------------------------- networks

def build_depth_net(model: ModelConfig) -> DepthNet:
    """The depth net of ``model`` (ImageNet weights loaded when a file is named)."""
    net = DepthNet(model.encoder_layers, model.encoder_width, model.num_scales)
    if model.init_depth is not None:
        init_disparity_heads(net.decoder, model.init_depth, model.min_depth, model.max_depth)
    if model.imagenet_weights:
        load_imagenet_weights(net.encoder, model.imagenet_weights)
    return net


def build_pose_net(model: ModelConfig) -> PoseNet:
    """The pose net of ``model`` (ImageNet weights loaded when a file is named).

    ``model.pose_init_translation`` t0 goes into the bias of the pose head's last conv, so the
    untrained net predicts the motion t0 between consecutive frames (time order, earlier ->
    later camera). With t0 = (0, 0, -0.01) the net starts from "the camera moves forward"
    instead of "no motion": trained from scratch (no ImageNet weights) within a few hundred
    steps, MonoDepth2's pose net otherwise settles on a sideways motion (see the train
    stage's profile notes); the depth scale follows whichever motion it starts from.
    """
    net = PoseNet(model.pose_layers, model.pose_width)
    if model.pose_imagenet_weights:
        load_imagenet_weights(net.encoder, model.pose_imagenet_weights)
    if any(model.pose_init_translation):
        with torch.no_grad():
            # v = mean(out(f)) * POSE_SCALE, translation = v[:, 3:]
            net.out.bias[3:] += torch.tensor(model.pose_init_translation) / POSE_SCALE
    return net


def build_sie(cfg: SIEConfig) -> SIE:
    return SIE(cfg)


def build_denoiser(cfg: denoiser_mod.DenoiserConfig) -> denoiser_mod.BlindSpotDenoiser:
    return denoiser_mod.BlindSpotDenoiser(cfg)


# ----------------------------------------------------------------------------- preprocessing

def _as_uint8_frames(frames: torch.Tensor) -> np.ndarray:
    """(N, 3, H, W) float [0, 1] -> (N, H, W, 3) uint8, round(255 x)."""
    x = (frames.detach().clamp(0, 1) * 255.0).round().to(torch.uint8)
    return x.permute(0, 2, 3, 1).cpu().numpy()


def _from_uint8_frames(images: list[np.ndarray], like: torch.Tensor) -> torch.Tensor:
    x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2)
    return x.to(device=like.device, dtype=torch.float32).div_(255.0)


def enhance_inputs(color: torch.Tensor, mode: str, cfg: EnhancementConfig = EnhancementConfig()) -> torch.Tensor:
    """Classical enhancement of a batch of frame stacks (no gradient: a fixed preprocessing).

    Args:
        color: (B, F, 3, H, W) RGB in [0, 1]; index 0 along F is the target frame.
        mode: "none" (returned as is), "he" (global HE of every frame on its own, OpenCV),
            "clahe" (OpenCV CLAHE of every frame), "mcie" (RNW's mapping-consistent HE: frame
            0's clipped per-channel LUT applied to all F frames).
        cfg: the HE / CLAHE / MCIE settings.

    Returns:
        (B, F, 3, H, W) float32 in [0, 1] (values k / 255 unless mode is "none").
    """
    if color.ndim != 5 or color.shape[2] != 3:
        raise ValueError(f"enhance_inputs: expected (B, F, 3, H, W), got {tuple(color.shape)}")
    if mode == "none":
        return color
    if mode == "mcie":
        return classical.mcie_torch(color, cfg.mcie_clip_ratio)
    if mode == "he":
        fn: Callable[[np.ndarray], np.ndarray] = lambda im: classical.equalize_hist(im, cfg.he_mode)  # noqa: E731
    elif mode == "clahe":
        fn = lambda im: classical.clahe(im, cfg.clahe_clip_limit, cfg.clahe_grid, cfg.he_mode)  # noqa: E731
    else:
        raise ValueError(f"enhance_inputs: mode {mode!r} is not one of ['none', 'he', 'clahe', 'mcie']")
    b, f = color.shape[:2]
    images = _as_uint8_frames(color.reshape(b * f, *color.shape[2:]))
    out = _from_uint8_frames([fn(im) for im in images], color)
    return out.reshape(color.shape)


def denoise_frames(model: nn.Module, color: torch.Tensor, cfg: denoiser_mod.DenoiserConfig) -> torch.Tensor:
    """The frozen denoiser on every frame with the inference settings of ``cfg`` (PD stride
    ``test_stride``, optional R3): (B, F, 3, H, W) -> same, in [0, 1], no gradient."""
    b, f = color.shape[:2]
    with torch.no_grad():
        out = denoiser_mod.denoise_with_config(model, color.reshape(b * f, *color.shape[2:]), cfg)
    return out.reshape(color.shape)


def preprocess(color: torch.Tensor, cfg: TrainStageConfig, denoiser: nn.Module | None = None) -> torch.Tensor:
    """Denoiser (when ``cfg.denoise``) then classical enhancement: (B, F, 3, H, W) -> same."""
    if cfg.denoise:
        if denoiser is None:
            raise ValueError("preprocess: cfg.denoise is true but no denoiser was given")
        color = denoise_frames(denoiser, color, cfg.denoiser)
    return enhance_inputs(color, cfg.input_enhancement, cfg.enhancement)


def frames_of(batch: Mapping[str, Any] | torch.Tensor) -> torch.Tensor:
    """``batch["color"]`` as (B, F, 3, H, W); a (B, 3, H, W) tensor counts as F = 1."""
    color = batch["color"] if isinstance(batch, Mapping) else batch
    if color.ndim == 4:
        color = color[:, None]
    if color.ndim != 5 or color.shape[2] != 3:
        raise ValueError(f"expected colour frames (B, F, 3, H, W) or (B, 3, H, W), got {tuple(color.shape)}")
    return color


def resize_to(images: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(N, C, h, w) -> (N, C, height, width) by area averaging (antialiased like the triplet
    dataset's OpenCV INTER_AREA); unchanged when the size already matches."""
    if images.shape[-2:] == (height, width):
        return images
    return F.interpolate(images, size=(height, width), mode="area")


# ----------------------------------------------------------------------------- inference

def frame0_input(color: torch.Tensor, cfg: TrainStageConfig, denoiser: nn.Module | None = None) -> torch.Tensor:
    """The target frame as every depth method's networks see it before the method's own step.

    Args:
        color: (B, F, 3, h, w) or (B, 3, h, w) RGB in [0, 1]; only frame 0 is used, resized
            to ``cfg.data.height x cfg.data.width`` when it has another size.
        cfg: the stage config the networks were trained with.
        denoiser: the frozen denoiser when ``cfg.denoise``.

    Returns:
        (B, 3, H, W) in [0, 1]: resized, denoised (``denoise``), classically enhanced
        (``input_enhancement``).
    """
    frame = frames_of(color)[:, :1]
    h, w = cfg.data.height, cfg.data.width
    frame = resize_to(frame[:, 0], h, w)[:, None]
    return preprocess(frame, cfg, denoiser)[:, 0]


def depth_prediction(frame: torch.Tensor, cfg: TrainStageConfig,
                     depth_fn: Callable[[torch.Tensor], list]) -> dict[str, torch.Tensor]:
    """The depth net on the frame it is fed.

    Args:
        frame: (B, 3, H, W) in [0, 1], the depth net's input.
        cfg: the stage config (``model.min_depth`` / ``max_depth``).
        depth_fn: maps (B, 3, H, W) to a list whose first item is the scale-0 disparity.

    Returns:
        "input" (the frame), "disp" (B, 1, H, W) in [0, 1], "depth" (B, 1, H, W) metres (up
        to scale).
    """
    disp = depth_fn(frame)[0]
    return {"input": frame, "disp": disp, "depth": disp_to_depth(disp, cfg.model.min_depth, cfg.model.max_depth)}

"""Self-supervised illumination estimator (SIE, after SCI), the enhancer that STEPS trains
jointly with depth (paper Sec. III-B; docs/method.md sections 2 and 4).

Retinex view: a night image I is the reflectance (the enhanced image I') times an illumination
map x, so I' = I / x. The SIE predicts x from the *grayscale* image with a tiny network Phi_E
and, during training only, refines its own input over 3 weight-shared stages with a
self-calibration network Phi_C:

    stage input  I^1 = I
    x^t          = clamp(Phi_E(I^t), 1e-4, 1)              Phi_E(v) = sigmoid(f(v)) + v
    r^t          = clamp(I / x^t, 0, 1)
    I^{t+1}      = I + (r^t - s(r^t))                       s = sigmoid output of Phi_C

so I^1 lies in [0, 1] and every later stage input in (-1, 2) (r^t - s(r^t) is in (-1, 1)).

Conventions: images are float32 in [0, 1]; grayscale (B, 1, H, W), colour (B, 3, H, W) in RGB
order. Grayscale is ITU-R BT.601 luma (0.299 R + 0.587 G + 0.114 B, :func:`stages.imaging.to_gray`).

Decisions (documented because the release is silent or quirky here):

* **Which illumination the bridge mask M_uc reads.** :attr:`SIEOutput.mask_illumination` is
  the *last computed stage's* Phi_E output clamped only from below at 1e-4 (no upper clamp),
  so its range is [1e-4, 2) at stage 1 and [1e-4, 3) at later stages (Phi_E(v) lies in
  (v, v + 1) and their inputs in (-1, 2)): the release takes stage 3's unclamped sum sigmoid + input and
  applies ``clamp(min=1e-4)`` before fitting the bridge; we do the same. With 3 stages (the
  training default) that is stage 3; in the stage-1 inference mode it is stage 1.
* **Enhancement uses stage 1** (:func:`enhance`), as released, and is not detached, so depth
  losses reach Phi_E.
* **Smoothness weights.** The weight exp(-diff^2 / (2 sigma^2)) is computed on the stage
  input multiplied by ``value_scale``. With the released sigma = 10 and ``value_scale = 1``
  (the default: SCI and the release both feed [0, 1] images, the release through a YCbCr
  conversion that, on a 1-channel input, scrambles neighbouring pixels) every weight lies in
  [exp(-1/200), 1] = [0.995, 1] at stage 1 and above exp(-9/200) = 0.956 at later stages
  (inputs in (-1, 2)): the released smoothness is in effect an unweighted 24-neighbour total
  variation. ``value_scale = 255`` makes it genuinely
  edge-aware on 8-bit units (a 10-level step gets weight exp(-0.5)); that is an ablation, not
  the release.
* The calibration network is not evaluated after the last stage (the release computes it
  and discards the result; only BatchNorm running statistics differed).
"""
from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Iterator

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from stages.config import ConfigError

#: the lower clamp of the illumination map (keeps I / x finite)
ILLUMINATION_MIN = 1e-4

#: (dy, dx) of the 24 neighbours of the smoothness loss: the 5x5 window minus its centre.
NEIGHBOUR_OFFSETS: tuple[tuple[int, int], ...] = tuple(
    (dy, dx) for dy in range(-2, 3) for dx in range(-2, 3) if (dy, dx) != (0, 0)
)

# One offset of each +-pair: a pair (i, i+d) and its mirror (i+d, i) give the same |difference|
# and the same weight, and the two regions have equal size, so the 24-term sum is exactly
# twice the sum over these 12 (half the slicing work).
_HALF_OFFSETS: tuple[tuple[int, int], ...] = tuple(
    (dy, dx) for dy, dx in NEIGHBOUR_OFFSETS if dy > 0 or (dy == 0 and dx > 0)
)


# ----------------------------------------------------------------------------- config


@dataclass(frozen=True)
class SIEConfig:
    """Network, loss and optimiser settings of the SIE (released values as defaults)."""

    stages: int = field(default=3, metadata={"min": 1, "max": 8, "help": "weight-shared stages in training (released: 3)"})
    illumination_channels: int = field(
        default=1, metadata={"min": 1, "help": "feature width of Phi_E (released grayscale model: 1; SCI: 3)"}
    )
    calibration_channels: int = field(default=16, metadata={"min": 1, "help": "feature width of Phi_C (released: 16)"})
    calibration_blocks: int = field(
        default=3, metadata={"min": 1, "help": "applications of Phi_C's one weight-shared residual block (released: 3)"}
    )
    fidelity_weight: float = field(default=0.5, metadata={"min": 0, "help": "weight of MSE(x_t, I_t) per stage (released: 0.5)"})
    smooth_weight: float = field(default=1.0, metadata={"min": 0, "help": "weight of the 24-neighbour smoothness per stage (released: 1)"})
    smooth_sigma: float = field(default=10.0, metadata={"gt": 0, "help": "sigma of the smoothness weight exp(-d^2/(2 sigma^2))"})
    smooth_value_scale: float = field(
        default=1.0,
        metadata={"gt": 0, "help": "units of d: stage input times this (1 = as released, weights ~1; 255 = edge-aware)"},
    )
    lr: float = field(default=1e-4, metadata={"gt": 0, "help": "lr of the SIE param group, overrides engine.lr (released: 1e-4)"})
    weight_decay: float = field(default=3e-4, metadata={"min": 0, "help": "weight decay of the SIE group (released: 3e-4)"})
    train_frames: str = field(
        default="target",
        metadata={"choices": ("target", "all"), "help": "target: all stages and the SIE loss on frame 0, stage 1 only on the sources (STEPS); all: every frame"},
    )
    crop_size: int = field(
        default=0, metadata={"min": 0, "help": "random square crop per SIE training step (0 = whole frame; 3-stage SIE is costly)"}
    )
    init_offset: float = field(
        default=0.5,
        metadata={"gt": 0, "max": 0.99, "help": "untrained Phi_E(I) = I + init_offset (the sigmoid's start; released: "
                                               "sigmoid(0) = 0.5, a gentle 2x gain of dark pixels)"},
    )

    def validate(self, section: str) -> None:
        if self.fidelity_weight == 0 and self.smooth_weight == 0:
            raise ConfigError(f"{section}.fidelity_weight and {section}.smooth_weight: both are 0, the SIE loss would be empty")


# ----------------------------------------------------------------------------- functions


def enhance(rgb: Tensor, illumination: Tensor) -> Tensor:
    """Retinex enhancement I' = clamp(I / x, 0, 1), one illumination for all channels.

    Not detached: gradients reach the illumination (the joint training relies on it).

    Args:
        rgb: (B, C, H, W) in [0, 1] (C = 3 for colour, 1 for grayscale).
        illumination: (B, 1, H, W) in [1e-4, 1], normally ``SIEOutput.illumination[0]``.

    Returns:
        (B, C, H, W) in [0, 1].
    """
    if rgb.ndim != 4 or illumination.ndim != 4 or illumination.shape[1] != 1:
        raise ValueError(
            f"enhance: expected image (B, C, H, W) and illumination (B, 1, H, W), "
            f"got {tuple(rgb.shape)} and {tuple(illumination.shape)}"
        )
    if rgb.shape[0] != illumination.shape[0] or rgb.shape[-2:] != illumination.shape[-2:]:
        raise ValueError(
            f"enhance: image {tuple(rgb.shape)} and illumination {tuple(illumination.shape)} differ in batch or size"
        )
    return torch.clamp(rgb / illumination, 0.0, 1.0)


def fidelity_loss(illumination: Tensor, stage_input: Tensor) -> Tensor:
    """L_f of one stage: mean squared difference between x^t and the stage input I^t.

    Args:
        illumination: (B, 1, H, W), x^t.
        stage_input: (B, 1, H, W), I^t.

    Returns:
        scalar tensor (mean over all elements).
    """
    if illumination.shape != stage_input.shape:
        raise ValueError(
            f"fidelity_loss: illumination {tuple(illumination.shape)} and stage input {tuple(stage_input.shape)} differ"
        )
    return F.mse_loss(illumination, stage_input)


def _pair_slices(height: int, width: int, dy: int, dx: int) -> tuple[tuple[slice, slice], tuple[slice, slice]]:
    """Slices selecting every pixel i whose neighbour i + (dy, dx) lies inside the image, and
    those neighbours."""
    rows_i = slice(max(0, -dy), height - max(0, dy))
    cols_i = slice(max(0, -dx), width - max(0, dx))
    rows_j = slice(max(0, dy), height + min(0, dy))
    cols_j = slice(max(0, dx), width + min(0, dx))
    return (rows_i, cols_i), (rows_j, cols_j)


def smoothness_loss(illumination: Tensor, guide: Tensor, sigma: float = 10.0, value_scale: float = 1.0) -> Tensor:
    """L_es of one stage: edge-weighted L1 differences of x over 24 neighbours.

    For each offset d in :data:`NEIGHBOUR_OFFSETS` (the 5x5 window minus the centre), the term
    is the mean, over the pixels i for which i + d is inside the image, of

        exp(-||value_scale * (g_i - g_{i+d})||^2 / (2 sigma^2)) * ||x_i - x_{i+d}||_1

    (norms over channels); the loss is the sum of the 24 means. Each +-pair of offsets gives
    the same mean, so this equals twice the sum over 12 offsets (as SCI and the release count).

    Args:
        illumination: (B, C, H, W), x^t.
        guide: (B, Cg, H, W), the image the weights come from (the stage input I^t: [0, 1] at
            stage 1, (-1, 2) later).
        sigma: Gaussian width of the weight, in the units of ``value_scale * guide``.
        value_scale: multiplier of the guide before differencing (1 = [0, 1] units, as released).

    Returns:
        scalar tensor.
    """
    if illumination.ndim != 4 or guide.ndim != 4:
        raise ValueError(
            f"smoothness_loss: expected (B, C, H, W) tensors, got {tuple(illumination.shape)} and {tuple(guide.shape)}"
        )
    if illumination.shape[0] != guide.shape[0] or illumination.shape[-2:] != guide.shape[-2:]:
        raise ValueError(
            f"smoothness_loss: illumination {tuple(illumination.shape)} and guide {tuple(guide.shape)} differ in batch or size"
        )
    height, width = illumination.shape[-2:]
    if height < 3 or width < 3:
        raise ValueError(f"smoothness_loss: image must be at least 3x3 for 2-pixel offsets, got {height}x{width}")
    if sigma <= 0:
        raise ValueError(f"smoothness_loss: sigma must be > 0, got {sigma}")
    g = guide * value_scale
    inv_two_sigma2 = 1.0 / (2.0 * sigma * sigma)
    total = illumination.new_zeros(())
    for dy, dx in _HALF_OFFSETS:
        (ri, ci), (rj, cj) = _pair_slices(height, width, dy, dx)
        weight = torch.exp(-(g[:, :, ri, ci] - g[:, :, rj, cj]).pow(2).sum(dim=1) * inv_two_sigma2)
        diff = (illumination[:, :, ri, ci] - illumination[:, :, rj, cj]).abs().sum(dim=1)
        total = total + (weight * diff).mean()
    return 2.0 * total


# ----------------------------------------------------------------------------- network


class IlluminationEstimator(nn.Module):
    """Phi_E: conv3x3 + ReLU, one residual conv3x3 + BN + ReLU block, conv3x3 + sigmoid, plus
    the input. Returns the *unclamped* sum in (0, 2): (B, 1, H, W) -> (B, 1, H, W)."""

    def __init__(self, channels: int = 1):
        super().__init__()
        self.in_conv = nn.Conv2d(1, channels, 3, padding=1)
        self.block = nn.Sequential(nn.Conv2d(channels, channels, 3, padding=1), nn.BatchNorm2d(channels), nn.ReLU())
        self.out_conv = nn.Conv2d(channels, 1, 3, padding=1)

    def forward(self, stage_input: Tensor) -> Tensor:
        features = F.relu(self.in_conv(stage_input))
        features = features + self.block(features)
        return torch.sigmoid(self.out_conv(features)) + stage_input

    def active_share(self, stage_input: Tensor) -> Tensor:
        """Share of pixels, in [0, 1], at which at least one channel of the first ReLU is open.

        Every spatially varying path from the input to ``sigmoid(...)`` runs through that ReLU
        (the residual block after it adds BN(conv(0)) = a constant where it is closed), so where
        it is closed Phi_E(I) = I + const: the illumination copies the input, noise included,
        and I / x is a flat gain. A share near 0 is a dead Phi_E (docs/findings.md#the-sie: one ReLU unit, as released, died in one of the DAG's three seeds and in
        three of eight 250-step pretraining runs; three units in none of eight).

        Args:
            stage_input: (B, 1, H, W), a stage input I^t ([0, 1] at stage 1, (-1, 2) later).

        Returns:
            scalar tensor.
        """
        return (self.in_conv(stage_input) > 0).any(dim=1).float().mean()


class SelfCalibration(nn.Module):
    """Phi_C: conv3x3 + BN + ReLU to ``channels``, one residual block (2 x conv3x3 + BN + ReLU)
    applied ``blocks`` times with shared weights, conv3x3 + sigmoid -> s. Returns the residual
    r - s: (B, 1, H, W) -> (B, 1, H, W) in (-1, 1)."""

    def __init__(self, channels: int = 16, blocks: int = 3):
        super().__init__()
        self.blocks = blocks
        self.in_conv = nn.Sequential(nn.Conv2d(1, channels, 3, padding=1), nn.BatchNorm2d(channels), nn.ReLU())
        self.block = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1),
            nn.BatchNorm2d(channels),
            nn.ReLU(),
            nn.Conv2d(channels, channels, 3, padding=1),
            nn.BatchNorm2d(channels),
            nn.ReLU(),
        )
        self.out_conv = nn.Conv2d(channels, 1, 3, padding=1)

    def forward(self, reflectance: Tensor) -> Tensor:
        features = self.in_conv(reflectance)
        for _ in range(self.blocks):
            features = features + self.block(features)
        return reflectance - torch.sigmoid(self.out_conv(features))


@dataclass
class SIEOutput:
    """What :meth:`SIE.forward` returns (all tensors (B, 1, H, W)).

    Attributes:
        illumination: x^t per stage, clamped to [1e-4, 1]; ``illumination[0]`` is the one that
            enhances (:func:`enhance`).
        inputs: I^t per stage; ``inputs[0]`` is the grayscale input itself.
        mask_illumination: the last stage's Phi_E output clamped below at 1e-4 only, in
            [1e-4, 2) when that is stage 1, [1e-4, 3) for a later stage: the x that the bridge
            mask M_uc is fitted to (detach it there).
    """

    illumination: list[Tensor]
    inputs: list[Tensor]
    mask_illumination: Tensor


def _init_weights(module: nn.Module) -> None:
    # The release's init: small normal conv weights, zero biases, BN scale near 1. It starts
    # Phi_E at sigmoid(0) = 0.5 + I, a gentle 2x brightening of dark pixels.
    if isinstance(module, nn.Conv2d):
        nn.init.normal_(module.weight, 0.0, 0.02)
        nn.init.zeros_(module.bias)
    elif isinstance(module, nn.BatchNorm2d):
        nn.init.normal_(module.weight, 1.0, 0.02)
        nn.init.zeros_(module.bias)


class SIE(nn.Module):
    """The self-supervised illumination estimator (Phi_E and Phi_C, weights shared across stages).

    Example:
        >>> sie = SIE(SIEConfig())
        >>> out = sie(torch.rand(2, 1, 32, 48) * 0.2)        # 3 training stages
        >>> enhanced = enhance(torch.rand(2, 3, 32, 48) * 0.2, out.illumination[0])
        >>> x = sie.estimate_illumination(torch.rand(2, 1, 32, 48))   # stage 1 only
    """

    def __init__(self, cfg: SIEConfig | None = None):
        super().__init__()
        cfg = cfg or SIEConfig()
        self.stages = cfg.stages
        self.illumination_net = IlluminationEstimator(cfg.illumination_channels)
        self.calibration_net = SelfCalibration(cfg.calibration_channels, cfg.calibration_blocks)
        self.apply(_init_weights)
        if cfg.init_offset != 0.5:
            # Why: with the released 0.5 every pixel brighter than 0.5 starts above the clamp at 1,
            # where no loss has a gradient, and the smoothness term spreads that flat x = 1 to the
            # dark pixels: within a few hundred steps the SIE stops enhancing (docs/findings.md#the-sie).
            # A small offset starts x near the input, the fidelity optimum.
            with torch.no_grad():
                self.illumination_net.out_conv.bias.fill_(math.log(cfg.init_offset / (1.0 - cfg.init_offset)))
        # Channels-last weights make every convolution run channels-last (the suggested layout
        # follows the weight), which oneDNN computes faster for these 16-channel full-resolution
        # maps: the SIE's forward + backward took 0.84x the time on CPU (measured on
        # 2026-12-18). Inputs and outputs have one channel, for which both layouts are the same
        # memory, so callers see no difference; load_state_dict copies into these tensors.
        self.to(memory_format=torch.channels_last)

    @staticmethod
    def _check(gray: Tensor) -> None:
        if gray.ndim != 4 or gray.shape[1] != 1:
            raise ValueError(f"SIE: expected a grayscale batch (B, 1, H, W), got shape {tuple(gray.shape)}")

    def forward(self, gray: Tensor, stages: int | None = None) -> SIEOutput:
        """Run ``stages`` stages (default: the configured number, 3 as released).

        Args:
            gray: (B, 1, H, W) in [0, 1], I.
            stages: number of stages; 1 skips the self-calibration entirely.

        Returns:
            :class:`SIEOutput`.
        """
        self._check(gray)
        stages = self.stages if stages is None else stages
        if stages < 1:
            raise ValueError(f"SIE: stages must be >= 1, got {stages}")
        inputs: list[Tensor] = []
        illumination: list[Tensor] = []
        stage_input = gray
        raw = gray
        for t in range(stages):
            inputs.append(stage_input)
            raw = self.illumination_net(stage_input)
            x = torch.clamp(raw, ILLUMINATION_MIN, 1.0)
            illumination.append(x)
            if t + 1 < stages:
                reflectance = torch.clamp(gray / x, 0.0, 1.0)
                stage_input = gray + self.calibration_net(reflectance)
        return SIEOutput(illumination, inputs, torch.clamp(raw, min=ILLUMINATION_MIN))

    def estimate_illumination(self, gray: Tensor) -> Tensor:
        """Inference mode: stage-1 illumination only (Phi_C is training-only).

        Args:
            gray: (B, 1, H, W) in [0, 1].

        Returns:
            (B, 1, H, W) in [1e-4, 1].
        """
        self._check(gray)
        return torch.clamp(self.illumination_net(gray), ILLUMINATION_MIN, 1.0)


@contextmanager
def batch_statistics(module: nn.Module) -> Iterator[nn.Module]:
    """Run ``module`` with every BatchNorm normalising by the current batch's statistics (as in
    training) while its running statistics stay untouched; the previous mode is restored.

    Why the SIE's validation needs it: Phi_E is shared by the three stages, whose inputs differ
    (the raw frame, then the calibrated ones), so in training its BatchNorm running statistics
    average over the three distributions. In eval mode every stage is then normalised with that
    blend, which is no stage's own: the three-stage loss in eval mode rose while the training loss
    fell (docs/findings.md#the-day-prior-and-its-bounds), and selecting on it picked early checkpoints. Stage 1
    alone (the inference path) moves much less.
    """
    modes = [(m, m.training) for m in module.modules()]
    norms = [(m, m.track_running_stats) for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    module.train()
    for m, _ in norms:
        # untracked in training mode: F.batch_norm gets no running buffers, so it uses and
        # updates nothing but the batch's own mean and variance
        m.track_running_stats = False
    try:
        yield module
    finally:
        for m, tracked in norms:
            m.track_running_stats = tracked
        for m, training in modes:
            m.training = training


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def sie_loss(
    output: SIEOutput,
    fidelity_weight: float = 0.5,
    smooth_weight: float = 1.0,
    sigma: float = 10.0,
    value_scale: float = 1.0,
) -> dict[str, Tensor]:
    """The SIE loss summed over stages: per stage fidelity_weight * MSE(x_t, I_t) +
    smooth_weight * smoothness(x_t; weights from I_t). Stage inputs are not detached (the
    fidelity of stages 2-3 is what trains Phi_C).

    Args:
        output: an :class:`SIEOutput`.

    Returns:
        dict with scalar tensors ``loss`` (weighted total), ``fidelity`` and ``smooth``
        (unweighted sums over stages).
    """
    fidelity = output.illumination[0].new_zeros(())
    smooth = output.illumination[0].new_zeros(())
    for x, stage_input in zip(output.illumination, output.inputs):
        fidelity = fidelity + fidelity_loss(x, stage_input)
        smooth = smooth + smoothness_loss(x, stage_input, sigma, value_scale)
    return {"loss": fidelity_weight * fidelity + smooth_weight * smooth, "fidelity": fidelity, "smooth": smooth}


def sie_loss_from_config(output: SIEOutput, cfg: SIEConfig) -> dict[str, Tensor]:
    """:func:`sie_loss` with the weights of ``cfg``."""
    return sie_loss(output, cfg.fidelity_weight, cfg.smooth_weight, cfg.smooth_sigma, cfg.smooth_value_scale)

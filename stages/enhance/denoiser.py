"""Self-supervised blind-spot denoiser for night frames (after AP-BSN; docs/method.md sections 2, 8).

STEPS denoised nuScenes frames offline with AP-BSN pretrained on SIDD, which cannot be
downloaded here. AP-BSN needs no clean images, so we train a compact one on the night frames
themselves:

* a **blind-spot network** (BSN): the output at pixel p is a function of the pixels around p
  but never of p itself, so L1(BSN(I), I) cannot be minimised by copying the input and the best
  a BSN can do is predict the noise-free value from the neighbours (noise assumed zero-mean and
  independent of the neighbours);
* **pixel-shuffle downsampling** (PD, stride f): real sensor noise is spatially correlated
  (demosaicing, ISP), which breaks that independence; PD rearranges the image into f x f
  sub-images of every f-th pixel, laid out as one mosaic of the original size, so neighbours
  in the mosaic are f pixels apart in the image and their noise is nearly independent. AP-BSN
  trains with f = 5 and denoises with f = 2 (asymmetric PD);
* optional **random-replacing refinement** (R3): average ``refine_steps`` BSN passes *without*
  PD over copies of the PD-denoised image in which a random ``refine_prob`` share of pixels is
  put back to the noisy input (AP-BSN: 8 passes, 0.16). It costs ``refine_steps`` full-size
  passes, so it is off by default on CPU.

Network (:class:`BlindSpotNet`, AP-BSN's DBSNl in miniature): a 1x1 head; two branches, one
starting with a centre-masked 3x3 convolution followed by 3x3 convolutions of dilation 2, the
other a centre-masked 5x5 followed by dilation 3, each with 1x1 layers and residual dilated
blocks; a 1x1 tail over both. The centre stays blind: a masked 3x3 tap has a component of
magnitude 1, dilation-2 taps add only even offsets, so no combination returns to the centre
(likewise taps of magnitude 1..2 against multiples of 3); 1x1 layers do not move anything. No
normalisation layer is used (batch statistics would leak the centre pixel). Departures from
AP-BSN, for a network this small trained from scratch on CPU: LeakyReLU(0.1) instead of ReLU,
and the input is centred on 0.5 (output + 0.5), so a fresh network starts from a grey image.

Weight files: :func:`load_weights` reads a local file written for *this* architecture (e.g. by
a previous ``train_denoiser`` run). AP-BSN's released SIDD checkpoint has a different layout and
width and does not load (no converter is provided).

Conventions: images (B, C, H, W) float in [0, 1], RGB. PD pads the bottom/right with **zeros**
(not reflection, which would copy pixel p into its own receptive field) up to a multiple of
the stride and the inverse crops them away.
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from stages.datasets.realism import image_statistics
from stages.imaging import to_gray
from stages.io import load_torch


# ----------------------------------------------------------------------------- config


@dataclass(frozen=True)
class DenoiserConfig:
    """Network, training and inference settings of the blind-spot denoiser."""

    channels: int = field(default=3, metadata={"min": 1, "help": "image channels (3 = RGB)"})
    width: int = field(default=16, metadata={"min": 2, "help": "feature width (AP-BSN: 128; small for CPU)"})
    num_blocks: int = field(default=2, metadata={"min": 1, "help": "dilated residual blocks per branch (AP-BSN: 9)"})
    train_stride: int = field(default=5, metadata={"min": 1, "help": "PD stride while training (AP-BSN: 5)"})
    test_stride: int = field(default=2, metadata={"min": 1, "help": "PD stride when denoising (AP-BSN: 2)"})
    refine_steps: int = field(default=0, metadata={"min": 0, "help": "R3 passes at inference, 0 = off (AP-BSN: 8)"})
    refine_prob: float = field(default=0.16, metadata={"min": 0, "max": 1, "help": "R3 share of pixels put back to the noisy input"})
    crop_size: int = field(default=0, metadata={"min": 0, "help": "random square crop per training step (0 = whole frame)"})
    lr: float = field(default=1e-3, metadata={"gt": 0, "help": "lr of the denoiser's param group (overrides engine.lr)"})
    weight_decay: float = field(default=0.0, metadata={"min": 0, "help": "weight decay of that group"})
    init_weights: str = field(default="", metadata={"help": "local weight file to start from ('' = from scratch)"})
    init_weights_key: str = field(
        default="", metadata={"help": "dotted key of the state dict inside that file ('' = detect)"}
    )


# ----------------------------------------------------------------------------- pixel shuffle


def check_image(x: Tensor, where: str) -> None:
    if x.ndim != 4:
        raise ValueError(f"{where}: expected (B, C, H, W), got shape {tuple(x.shape)}")


def pixel_shuffle_down(x: Tensor, stride: int) -> Tensor:
    """PD: rearrange an image into a mosaic of stride x stride sub-images.

    Sub-image (a, b) holds the pixels (a + stride * i, b + stride * j) and occupies mosaic block
    (a, b) of size (H' / stride, W' / stride), where H', W' are H, W zero-padded (bottom, right)
    up to a multiple of ``stride``.

    Args:
        x: (B, C, H, W).
        stride: >= 1; 1 returns ``x`` unchanged.

    Returns:
        (B, C, H', W').
    """
    check_image(x, "pixel_shuffle_down")
    if stride < 1:
        raise ValueError(f"pixel_shuffle_down: stride must be >= 1, got {stride}")
    if stride == 1:
        return x
    b, c, h, w = x.shape
    pad_h, pad_w = (-h) % stride, (-w) % stride
    x = F.pad(x, (0, pad_w, 0, pad_h))
    hs, ws = (h + pad_h) // stride, (w + pad_w) // stride
    # (B, C, hs, a, ws, b) -> (B, C, a, hs, b, ws): pixel (a + s*i, b + s*j) goes to block (a, b)
    return x.reshape(b, c, hs, stride, ws, stride).permute(0, 1, 3, 2, 5, 4).reshape(b, c, h + pad_h, w + pad_w)


def pixel_shuffle_up(mosaic: Tensor, stride: int, size: tuple[int, int]) -> Tensor:
    """Inverse of :func:`pixel_shuffle_down`: mosaic (B, C, H', W') -> image (B, C, H, W),
    with ``size`` = (H, W) the original size (the zero padding is cropped)."""
    check_image(mosaic, "pixel_shuffle_up")
    if stride < 1:
        raise ValueError(f"pixel_shuffle_up: stride must be >= 1, got {stride}")
    h, w = size
    if stride == 1:
        return mosaic[..., :h, :w]
    b, c, hp, wp = mosaic.shape
    if hp % stride or wp % stride or hp < h or wp < w or hp - h >= stride or wp - w >= stride:
        raise ValueError(f"pixel_shuffle_up: mosaic {hp}x{wp} does not come from a {h}x{w} image at stride {stride}")
    hs, ws = hp // stride, wp // stride
    image = mosaic.reshape(b, c, stride, hs, stride, ws).permute(0, 1, 3, 2, 5, 4).reshape(b, c, hp, wp)
    return image[..., :h, :w]


# ----------------------------------------------------------------------------- network


class CentreMaskedConv2d(nn.Conv2d):
    """k x k convolution whose centre tap is held at zero (the blind spot), zero padding k // 2."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int):
        if kernel_size % 2 != 1:
            raise ValueError(f"CentreMaskedConv2d: kernel_size must be odd, got {kernel_size}")
        super().__init__(in_channels, out_channels, kernel_size, padding=kernel_size // 2)
        mask = torch.ones(1, 1, kernel_size, kernel_size)
        mask[..., kernel_size // 2, kernel_size // 2] = 0
        # not saved: it is a constant of the architecture, and masking in forward (rather than
        # zeroing the weight once) keeps the centre blind whatever the optimiser does to it
        self.register_buffer("mask", mask, persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        return self._conv_forward(x, self.weight * self.mask, self.bias)


# AP-BSN uses ReLU; at our small widths leaky units avoid dead channels and reached 1-3 dB more
# in the same number of steps on the synthetic test image. Pointwise, so the blind spot holds.
_SLOPE = 0.1


def _act() -> nn.Module:
    return nn.LeakyReLU(_SLOPE)


class _DilatedBlock(nn.Module):
    """x + conv1x1(LeakyReLU(conv3x3 dilated(x)))."""

    def __init__(self, width: int, dilation: int):
        super().__init__()
        self.conv = nn.Conv2d(width, width, 3, padding=dilation, dilation=dilation)
        self.mix = nn.Conv2d(width, width, 1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.mix(F.leaky_relu(self.conv(x), _SLOPE))


class _Branch(nn.Sequential):
    def __init__(self, width: int, kernel_size: int, dilation: int, num_blocks: int):
        layers: list[nn.Module] = [
            CentreMaskedConv2d(width, width, kernel_size),
            _act(),
            nn.Conv2d(width, width, 1),
            _act(),
        ]
        layers += [_DilatedBlock(width, dilation) for _ in range(num_blocks)]
        layers += [nn.Conv2d(width, width, 1), _act()]
        super().__init__(*layers)


class BlindSpotNet(nn.Module):
    """The BSN: (B, C, H, W) -> (B, C, H, W); output pixel p never depends on input pixel p."""

    def __init__(self, channels: int = 3, width: int = 16, num_blocks: int = 2):
        super().__init__()
        self.head = nn.Sequential(nn.Conv2d(channels, width, 1), _act())
        self.branch3 = _Branch(width, 3, 2, num_blocks)
        self.branch5 = _Branch(width, 5, 3, num_blocks)
        half = max(width // 2, 1)
        self.tail = nn.Sequential(
            nn.Conv2d(2 * width, width, 1), _act(), nn.Conv2d(width, half, 1), _act(), nn.Conv2d(half, channels, 1)
        )

    def forward(self, x: Tensor) -> Tensor:
        # centred on mid-grey so that a fresh network's output (near 0) starts as a grey image,
        # not black: training then starts from a small L1 and converges in far fewer steps
        features = self.head(x - 0.5)
        return self.tail(torch.cat([self.branch3(features), self.branch5(features)], dim=1)) + 0.5


class BlindSpotDenoiser(nn.Module):
    """A BSN wrapped in pixel-shuffle downsampling: ``forward(x, stride)`` -> same shape.

    Not clamped (the L1 training loss compares raw outputs); :func:`denoise` clamps.
    """

    def __init__(self, cfg: DenoiserConfig | None = None):
        super().__init__()
        cfg = cfg or DenoiserConfig()
        self.bsn = BlindSpotNet(cfg.channels, cfg.width, cfg.num_blocks)

    def forward(self, x: Tensor, stride: int = 1) -> Tensor:
        """Args: x (B, C, H, W) in [0, 1]; stride: PD stride (1 = no PD).
        Returns: (B, C, H, W)."""
        check_image(x, "BlindSpotDenoiser")
        mosaic = pixel_shuffle_down(x, stride)
        return pixel_shuffle_up(self.bsn(mosaic), stride, (x.shape[-2], x.shape[-1]))


def self_supervised_loss(model: nn.Module, noisy: Tensor, stride: int) -> Tensor:
    """Mean absolute difference between the PD-BSN output and the noisy input itself.

    Args:
        noisy: (B, C, H, W) in [0, 1].

    Returns:
        scalar tensor.
    """
    return (model(noisy, stride) - noisy).abs().mean()


@torch.no_grad()
def denoise(
    model: BlindSpotDenoiser,
    rgb: Tensor,
    stride: int = 2,
    refine_steps: int = 0,
    refine_prob: float = 0.16,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Denoise with PD at ``stride`` and optionally R3 refinement (see the module docstring).

    Args:
        rgb: (B, C, H, W) in [0, 1].
        stride: PD stride at inference (AP-BSN: 2).
        refine_steps: R3 passes (0 = off).
        refine_prob: share of pixels (all channels together) put back to the noisy value in
            each R3 pass.
        generator: random source of the R3 masks (for reproducible output).

    Returns:
        (B, C, H, W) in [0, 1].
    """
    check_image(rgb, "denoise")
    if refine_steps < 0 or not 0.0 <= refine_prob <= 1.0:
        raise ValueError(f"denoise: refine_steps must be >= 0 and refine_prob in [0, 1], got {refine_steps}, {refine_prob}")
    estimate = model(rgb, stride)
    if refine_steps:
        b, _, h, w = rgb.shape
        total = torch.zeros_like(estimate)
        for _ in range(refine_steps):
            # drawn where the generator lives (a CPU generator can serve a CUDA image)
            draw_on = generator.device if generator is not None else rgb.device
            keep_noisy = (torch.rand((b, 1, h, w), generator=generator, device=draw_on) < refine_prob).to(rgb.device)
            total += model(torch.where(keep_noisy, rgb, estimate), 1)
        estimate = total / refine_steps
    return estimate.clamp(0.0, 1.0)


def noise_sigma(images: Tensor) -> Tensor:
    """No-reference noise level per image, the ``noise`` statistic docs/synthnight.md lists for
    real night frames (:func:`stages.datasets.realism.image_statistics`): the robust standard
    deviation (1.4826 x median absolute deviation) of the grayscale image minus its 5x5
    Gaussian blur (sigma 1).

    Args:
        images: (B, 3, H, W) RGB or (B, 1, H, W) grayscale, in [0, 1].

    Returns:
        (B,) float32, in the units of the images.
    """
    check_image(images, "noise_sigma")
    if images.shape[1] not in (1, 3):
        raise ValueError(f"noise_sigma: expected 1 or 3 channels, got {images.shape[1]}")
    gray = to_gray(images) if images.shape[1] == 3 else images
    array = gray.detach().to("cpu", torch.float64).numpy()[:, 0]
    return torch.tensor([image_statistics(im)["noise"] for im in array], dtype=torch.float32)


# ----------------------------------------------------------------------------- weight files


def _find_state_dict(obj: Any, path: Path, key: str) -> Mapping[str, Tensor]:
    if key:
        node = obj
        for part in key.split("."):
            if not isinstance(node, Mapping) or part not in node:
                available = sorted(node) if isinstance(node, Mapping) else type(node).__name__
                raise ValueError(f"{path}: no entry {key!r} (missing {part!r}; found {available})")
            node = node[part]
        obj = node
    elif isinstance(obj, Mapping) and obj and not all(isinstance(v, Tensor) for v in obj.values()):
        # common wrappers: {"state_dict": sd}, {"model": sd}, {"modules": {"denoiser": sd}}
        for wrapper in ("state_dict", "model_state_dict", "model"):
            if isinstance(obj.get(wrapper), Mapping):
                return _find_state_dict(obj[wrapper], path, "")
        modules = obj.get("modules")
        if isinstance(modules, Mapping) and len(modules) == 1:
            return _find_state_dict(next(iter(modules.values())), path, "")
        raise ValueError(
            f"{path}: not a plain state dict and no known wrapper; top-level keys {sorted(map(str, obj))}. "
            "Name the entry with key='a.b'"
        )
    if not isinstance(obj, Mapping) or not all(isinstance(v, Tensor) for v in obj.values()):
        raise ValueError(f"{path}: expected a state dict (names -> tensors), got {type(obj).__name__}")
    return obj


def load_weights(model: nn.Module, path: str | os.PathLike, key: str = "") -> nn.Module:
    """Load a local weight file into ``model`` (strict), with errors that name the file.

    Accepts a plain state dict, one wrapped as ``{"state_dict" | "model_state_dict" | "model":
    sd}`` or ``{"modules": {name: sd}}`` (one module), or any nested entry named by the dotted
    ``key``. A ``module.`` prefix (DataParallel) is stripped. Read with
    ``torch.load(weights_only=True)``: files that need arbitrary unpickling are refused.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: unreadable, not a state dict, or names/shapes that do not fit ``model``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weight file not found: {path}")
    obj = load_torch(path, ValueError)
    state = dict(_find_state_dict(obj, path, key))
    if state and all(k.startswith("module.") for k in state):
        state = {k[len("module."):]: v for k, v in state.items()}
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise ValueError(
            f"{path}: weights do not fit {type(model).__name__}: missing {missing[:8]}"
            f"{' ...' if len(missing) > 8 else ''}, unexpected {unexpected[:8]}{' ...' if len(unexpected) > 8 else ''}"
        )
    wrong = [f"{k}: file {tuple(state[k].shape)} vs model {tuple(v.shape)}" for k, v in expected.items() if state[k].shape != v.shape]
    if wrong:
        raise ValueError(f"{path}: shape mismatch (check width/num_blocks): {'; '.join(wrong[:4])}")
    model.load_state_dict(state, strict=True)
    return model


def denoise_with_config(model: BlindSpotDenoiser, rgb: Tensor, cfg: DenoiserConfig, generator: torch.Generator | None = None) -> Tensor:
    """:func:`denoise` with the inference settings of ``cfg``."""
    return denoise(model, rgb, cfg.test_stride, cfg.refine_steps, cfg.refine_prob, generator)

"""ResNet encoders for the depth and pose networks, written in the project (torchvision is not
a dependency), shaped as the STEPS/RNW release uses them.

Differences from the ImageNet ResNet, all as released:

* no stem max-pool: ``layer1`` is strided instead, so the five feature maps sit at 1/2, 1/4,
  1/8, 1/16 and 1/32 of the input, exactly as with the pool;
* the blocks use LeakyReLU (slope 0.01) in the depth encoder, ReLU in the pose encoder; the
  stem keeps ReLU in both;
* the input, an RGB image (or a stack of them) in [0, 1], is normalised inside the model as
  ``(x - 0.45) / 0.225``;
* a width multiplier scales every channel count (1.0 is the exact network; 0.5 is the CPU
  profile's half-width network).

Module and parameter names follow torchvision's (``conv1``, ``bn1``, ``layer1.0.conv1``,
``layer1.0.downsample.0`` ...) so a torchvision-format ImageNet state dict loads by name
(:func:`load_imagenet_weights`).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

import torch
from torch import nn

from stages.config import InputError
from stages.io import load_torch

Activation = Literal["leaky_relu", "relu"]

# (block type, blocks per stage) for each supported depth.
RESNET_SPECS: dict[int, tuple[str, tuple[int, int, int, int]]] = {
    18: ("basic", (2, 2, 2, 2)),
    34: ("basic", (3, 4, 6, 3)),
    50: ("bottleneck", (3, 4, 6, 3)),
}

# The release normalises inputs with these (a grey-level mean/std, not ImageNet's per-channel).
INPUT_MEAN = 0.45
INPUT_STD = 0.225


def _act(kind: Activation) -> nn.Module:
    if kind == "leaky_relu":
        return nn.LeakyReLU(0.01, inplace=True)
    if kind == "relu":
        return nn.ReLU(inplace=True)
    raise ValueError(f"activation must be 'leaky_relu' or 'relu', got {kind!r}")


def scaled(channels: int, width: float) -> int:
    """``channels * width`` rounded, at least 1: the channel count at a width multiplier."""
    return max(1, int(round(channels * width)))


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with an identity (or 1x1-projected) shortcut.

    Input (B, inplanes, H, W) -> output (B, planes, ceil(H/stride), ceil(W/stride)).
    """

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1,
                 downsample: nn.Module | None = None, activation: Activation = "leaky_relu"):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.act = _act(activation)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.act(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.act(out + identity)


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3 (strided, the "ResNet v1.5" placement torchvision uses), 1x1 expand x4.

    Input (B, inplanes, H, W) -> output (B, 4 * planes, ceil(H/stride), ceil(W/stride)).
    """

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1,
                 downsample: nn.Module | None = None, activation: Activation = "leaky_relu"):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * self.expansion, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.act = _act(activation)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.act(self.bn1(self.conv1(x)))
        out = self.act(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.act(out + identity)


class ResNetEncoder(nn.Module):
    """ResNet-18/34/50 feature extractor without the stem max-pool.

    Args:
        num_layers: 18, 34 or 50.
        width: channel multiplier (> 0); 1.0 is the standard network.
        in_channels: 3 for a single RGB image (depth), 6 for a pair of frames (pose).
        activation: non-linearity inside the blocks, ``"leaky_relu"`` (depth, as released) or
            ``"relu"`` (pose, as released). The stem always uses ReLU.

    Forward:
        x: (B, in_channels, H, W) in [0, 1] (RGB, frames stacked along channels).
        returns five features, shallow to deep, at strides 2, 4, 8, 16, 32:
        ``[(B, num_ch_enc[i], ceil(H / 2^(i+1)), ceil(W / 2^(i+1))) for i in range(5)]``.

    Example:
        >>> enc = ResNetEncoder(18, width=0.5)
        >>> [f.shape[1] for f in enc(torch.rand(1, 3, 64, 96))]
        [32, 32, 64, 128, 256]
    """

    def __init__(self, num_layers: int = 18, width: float = 1.0, in_channels: int = 3,
                 activation: Activation = "leaky_relu"):
        super().__init__()
        if num_layers not in RESNET_SPECS:
            raise ValueError(f"num_layers must be one of {sorted(RESNET_SPECS)}, got {num_layers!r}")
        if not width > 0:
            raise ValueError(f"width must be > 0, got {width!r}")
        if in_channels < 1:
            raise ValueError(f"in_channels must be >= 1, got {in_channels!r}")
        _act(activation)  # fail early on an unknown name
        kind, blocks = RESNET_SPECS[num_layers]
        block = BasicBlock if kind == "basic" else Bottleneck
        self.num_layers = num_layers
        self.width = width
        self.in_channels = in_channels
        self.activation = activation

        stem = scaled(64, width)
        self.conv1 = nn.Conv2d(in_channels, stem, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(stem)
        self.relu = nn.ReLU(inplace=True)
        self._inplanes = stem
        planes = [scaled(p, width) for p in (64, 128, 256, 512)]
        self.layer1 = self._make_layer(block, planes[0], blocks[0], activation)
        self.layer2 = self._make_layer(block, planes[1], blocks[1], activation)
        self.layer3 = self._make_layer(block, planes[2], blocks[2], activation)
        self.layer4 = self._make_layer(block, planes[3], blocks[3], activation)
        self.num_ch_enc: tuple[int, ...] = (stem, *(p * block.expansion for p in planes))

        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _make_layer(self, block: type[nn.Module], planes: int, count: int,
                    activation: Activation) -> nn.Sequential:
        # Every stage strides by 2 (layer1 included: it replaces the stem pool), so every
        # first block needs a projected shortcut.
        out = planes * block.expansion
        downsample = nn.Sequential(
            nn.Conv2d(self._inplanes, out, 1, 2, bias=False), nn.BatchNorm2d(out)
        )
        layers = [block(self._inplanes, planes, 2, downsample, activation)]
        self._inplanes = out
        layers += [block(out, planes, 1, None, activation) for _ in range(count - 1)]
        return nn.Sequential(*layers)

    def stem(self, x: torch.Tensor) -> torch.Tensor:
        """The first feature map alone: (B, in_channels, H, W) in [0, 1] ->
        (B, num_ch_enc[0], ceil(H / 2), ceil(W / 2)), the stride-2 7x7 convolution, BatchNorm and
        ReLU of :meth:`forward`'s first output (the feature-metric loss warps only this level)."""
        return self.relu(self.bn1(self.conv1((x - INPUT_MEAN) / INPUT_STD)))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(
                f"ResNetEncoder expects (B, {self.in_channels}, H, W), got {tuple(x.shape)}"
            )
        f0 = self.stem(x)
        f1 = self.layer1(f0)
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        return [f0, f1, f2, f3, f4]


class WeightLoadError(InputError, ValueError):
    """A weight file is missing, unreadable or does not fit the model; the message names the
    file and the key."""


def load_imagenet_weights(encoder: ResNetEncoder, path: str | os.PathLike) -> dict:
    """Load a user's local torchvision-format ImageNet ResNet state dict into ``encoder``.

    The file holds a plain state dict (``torch.save(model.state_dict())``) with torchvision's
    key names (``conv1.weight``, ``layer1.0.bn1.running_mean`` ...); ``fc.*`` is ignored.
    For ``in_channels = 3k`` (k frames stacked, e.g. the 6-channel pose input) the 3-channel
    stem weights are repeated k times and divided by k, as Monodepth2 does, so the stem's
    response to k identical frames equals the ImageNet response to one.

    Because ``layer1`` is strided here, ResNet-18/34 have a ``layer1.0.downsample`` projection
    that the ImageNet networks lack; it keeps its initialisation and is listed under
    ``"kept_init"``. Any other missing key, an unexpected key, or a shape mismatch (e.g. a
    width other than 1) raises.

    Args:
        encoder: the encoder to fill in place.
        path: the ``.pth`` file.

    Returns:
        ``{"file", "loaded", "ignored", "kept_init"}``: the file, counts of loaded tensors,
        and the lists of ignored file keys and of model keys left at their initialisation.

    Raises:
        WeightLoadError: naming the file and the offending key.
    """
    path = Path(path)
    if not path.is_file():
        raise WeightLoadError(f"ImageNet weight file not found: {path}")
    state = load_torch(path, WeightLoadError)
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightLoadError(f"{path}: expected a plain state dict of tensors (torchvision format)")

    own = encoder.state_dict()
    ignored = sorted(k for k in state if k.startswith("fc."))
    unexpected = sorted(k for k in state if k not in own and not k.startswith("fc."))
    if unexpected:
        raise WeightLoadError(
            f"{path}: key '{unexpected[0]}' has no counterpart in ResNet-{encoder.num_layers} "
            f"({len(unexpected)} unexpected keys; is this a ResNet-{encoder.num_layers} file?)"
        )
    optional_missing = ("layer1.0.downsample.",) if encoder.num_layers in (18, 34) else ()
    kept_init = []
    for key in own:
        if key not in state:
            if key.startswith(optional_missing):
                kept_init.append(key)
                continue
            raise WeightLoadError(
                f"{path}: key '{key}' is missing (is this a ResNet-{encoder.num_layers} file?)"
            )

    new_state = {}
    for key, value in state.items():
        if key not in own:
            continue
        target = own[key]
        if key == "conv1.weight" and value.shape[1] == 3 and target.shape[1] != 3:
            if target.shape[1] % 3:
                raise WeightLoadError(
                    f"{path}: key 'conv1.weight' has 3 input channels; cannot spread them over "
                    f"{target.shape[1]} (not a multiple of 3)"
                )
            k = target.shape[1] // 3
            value = torch.cat([value] * k, dim=1) / k
        if value.shape != target.shape:
            raise WeightLoadError(
                f"{path}: key '{key}' has shape {tuple(value.shape)} but the encoder expects "
                f"{tuple(target.shape)} (width {encoder.width}; ImageNet weights need width 1.0)"
            )
        new_state[key] = value.to(target.dtype)
    encoder.load_state_dict(new_state, strict=False)
    return {"file": str(path), "loaded": len(new_state), "ignored": ignored, "kept_init": kept_init}

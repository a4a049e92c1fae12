"""Depth and pose networks as the STEPS/RNW release builds them, plus a CPU inference path.

* :class:`DepthNet`: :class:`~stages.depth.resnet.ResNetEncoder` (no stem pool, LeakyReLU
  blocks) and :class:`DepthDecoder` (1x1 reduce on each skip, 3x3 reflect-padded convs,
  LeakyReLU, nearest x2 upsampling, sigmoid disparity at up to 5 scales).
  ``DepthNet(x)[s]`` is the disparity at scale s, (B, 1, H / 2^s, W / 2^s) in [0, 1];
  :func:`disp_to_depth` turns it into metres (0.1-100 m).
* :class:`PoseNet`: ResNet on a 6-channel frame pair, head 1x1 -> 256, two 3x3, 1x1 -> 6,
  spatial mean, x 0.01 -> axis-angle and translation; :meth:`PoseNet.pose` returns
  ``T_target_to_source`` under the project's convention for any frame id.
* :meth:`DepthNet.fuse_for_inference` -> :class:`InferenceDepthNet`: the same function,
  cheaper: BatchNorm folded into the convolutions, channels-last memory, only the requested
  scales computed, each "nearest x2 upsample then 3x3 conv" evaluated at the low resolution
  as four interleaved 2x2 convolutions, i.e. one stride-2 transposed convolution (16 instead
  of 36 multiply-adds per low-resolution pixel and channel pair; exact, see
  :func:`subpixel_kernel`; training uses the same form by default), and on CPU oneDNN
  convolutions with prepacked weights and fused bias/add/activation (:class:`FusedConv`).

Example:
    >>> net = DepthNet(18, width=0.25).eval()
    >>> x = torch.rand(1, 3, 64, 96)
    >>> fast = net.fuse_for_inference()
    >>> with torch.no_grad():
    ...     ok = torch.allclose(fast(x)[0], net(x)[0], atol=1e-5)
    >>> ok
    True
"""
from __future__ import annotations

import copy
import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from stages.depth.geometry import pose_from_axis_angle
from stages.depth.resnet import (
    INPUT_MEAN,
    INPUT_STD,
    Activation,
    BasicBlock,
    Bottleneck,
    ResNetEncoder,
    scaled,
)

MAX_SCALES = 5
# Decoder channels per level (index = output scale), as released for every encoder depth.
RELEASE_DECODER_CHANNELS = (64, 64, 128, 256, 512)
MIN_DEPTH_M = 0.1
MAX_DEPTH_M = 100.0
# The release scales the pose head's outputs so that initial motions are small.
POSE_SCALE = 0.01


def disp_to_depth(disp: torch.Tensor, min_depth: float = MIN_DEPTH_M, max_depth: float = MAX_DEPTH_M) -> torch.Tensor:
    """Sigmoid disparity to depth: ``1 / (1/max + (1/min - 1/max) * disp)``.

    Args:
        disp: any shape, in [0, 1].
        min_depth, max_depth: metres, 0 < min < max; disp = 1 gives min_depth, 0 max_depth.

    Returns:
        depth in metres, same shape, in [min_depth, max_depth].
    """
    if not 0 < min_depth < max_depth:
        raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth!r}, {max_depth!r}")
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    return 1.0 / (min_disp + (max_disp - min_disp) * disp)


def depth_to_disp(depth: float | torch.Tensor, min_depth: float = MIN_DEPTH_M,
                  max_depth: float = MAX_DEPTH_M) -> float | torch.Tensor:
    """The sigmoid disparity that :func:`disp_to_depth` maps to ``depth`` (its inverse).

    Args:
        depth: metres, a float or a tensor of any shape, every value in [min_depth, max_depth].
        min_depth, max_depth: metres, 0 < min < max.

    Returns:
        disparity of the same type and shape, in [0, 1] (1 at min_depth, 0 at max_depth).

    Raises:
        ValueError: a bad range, or a depth outside it (a tensor is checked as a whole).
    """
    if not 0 < min_depth < max_depth:
        raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth!r}, {max_depth!r}")
    if isinstance(depth, torch.Tensor):
        inside = bool(((depth >= min_depth) & (depth <= max_depth)).all())
        shown = f"values in [{float(depth.min())!r}, {float(depth.max())!r}]" if depth.numel() else "no values"
    else:
        inside, shown = min_depth <= depth <= max_depth, repr(depth)
    if not inside:
        raise ValueError(f"depth must lie in [min_depth, max_depth] = [{min_depth!r}, {max_depth!r}], got {shown}")
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    return (1.0 / depth - min_disp) / (max_disp - min_disp)


def init_disparity_heads(decoder: "DepthDecoder", depth: float, min_depth: float = MIN_DEPTH_M,
                         max_depth: float = MAX_DEPTH_M) -> None:
    """Set the bias of every disparity head so that the untrained net predicts about
    ``depth`` metres everywhere (its conv weights are small at initialisation).

    Why: with the release's zero bias the untrained net predicts sigmoid(0) = 0.5, i.e. about
    0.2 m for the 0.1-100 m range. If the pose the photometric loss is warped with is much
    larger than that depth can explain (a pose net started at "the camera moves forward" by
    ``pose_init_translation``, or a true pose), every pixel's gradient says "farther"; the
    disparities overshoot into the saturated end of the sigmoid (depth = max_depth, where the
    gradient vanishes) and stay there. Starting at a depth consistent with the initial motion
    avoids that collapse (measured on SynthNight: docs/findings.md#the-day-prior-and-its-bounds).
    """
    if not min_depth < depth < max_depth:  # the ends are sigmoid(+-inf)
        raise ValueError(f"need min_depth < depth < max_depth, got {min_depth!r}, {depth!r}, {max_depth!r}")
    sigma = depth_to_disp(depth, min_depth, max_depth)
    bias = math.log(sigma / (1.0 - sigma))
    with torch.no_grad():
        for head in decoder.dispconv:
            head.bias.fill_(bias)


#: the smallest input side: the decoder's reflect padding needs 2 pixels at 1/32 of it
MIN_INPUT_SIZE = 64


def check_input_size(height: int, width: int, what: str = "DepthNet") -> None:
    """Raise ValueError unless both sizes are multiples of 32 (the encoder's total stride) and at
    least :data:`MIN_INPUT_SIZE` (below it the decoder's reflect padding fails at 1/32 with a
    padding error that names no size)."""
    if height % 32 or width % 32 or min(height, width) < MIN_INPUT_SIZE:
        def nearest(n: int) -> int:
            return max(MIN_INPUT_SIZE, round(n / 32) * 32)
        raise ValueError(
            f"{what}: input height and width must be multiples of 32 and at least {MIN_INPUT_SIZE}, got "
            f"{height}x{width} (e.g. use {nearest(height)}x{nearest(width)})"
        )


def _reflect_conv3x3(cin: int, cout: int) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, padding=1, padding_mode="reflect")


# _SUBPIXEL_ROWS[k, y]: the 3x3 kernel rows (offsets -1, 0, +1) that land on row k of the
# equivalent 4x4 transposed-conv kernel (see subpixel_kernel).
_SUBPIXEL_ROWS = torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 1.0], [1.0, 1.0, 0.0], [1.0, 0.0, 0.0]])


def subpixel_kernel(weight: torch.Tensor) -> torch.Tensor:
    """The transposed-convolution kernel equivalent to "nearest x2 upsample, then a 3x3 conv".

    After nearest x2 upsampling, the 3x3 window around output pixel (2i + a, 2j + b) covers
    only the low-resolution rows {i - 1 + a, i + a} (and likewise columns); the 3x3 taps that
    land on the same low-resolution pixel add up. For output parity a = 0 the taps
    (w[-1]) and (w[0] + w[+1]) act on rows i - 1 and i; for a = 1, (w[-1] + w[0]) and (w[+1])
    on rows i and i + 1. A stride-2 transposed conv with padding 3 on the input padded by 1
    places these at kernel rows 3, 1 (a = 0) and 2, 0 (a = 1), so::

        conv3x3(upsample2x(x)) == conv_transpose2d(pad(x, 1), subpixel_kernel(w), stride=2, padding=3)

    with 16 instead of 36 multiply-adds per low-resolution pixel and channel pair. Padding:
    reflect padding of the upsampled image equals *replicate* padding of x (upsampled row -1
    reflects to row 1, a copy of low-res row 0); zero padding stays zero padding.

    Args:
        weight: (Cout, Cin, 3, 3) conv weight (differentiable: gradients flow back to it).

    Returns:
        (Cin, Cout, 4, 4) ``conv_transpose2d`` weight.
    """
    if weight.dim() != 4 or tuple(weight.shape[-2:]) != (3, 3):
        raise ValueError(f"subpixel_kernel expects a (Cout, Cin, 3, 3) weight, got {tuple(weight.shape)}")
    rows = _SUBPIXEL_ROWS.to(weight)
    return torch.einsum("ky,ocyx,lx->cokl", rows, weight, rows)


class UpConv(nn.Module):
    """Nearest x2 upsampling, 3x3 reflect-padded conv, LeakyReLU: (B, Cin, h, w) -> (B, Cout, 2h, 2w).

    Args:
        cin, cout: channels.
        subpixel: compute it in the exact low-resolution form (:func:`subpixel_kernel`:
            replicate pad + stride-2 transposed conv), 2.25x fewer multiply-adds, forward and
            backward; False computes it literally (upsample, then conv), as released. The
            parameters (``conv.weight``, ``conv.bias``) are the same either way.
    """

    def __init__(self, cin: int, cout: int, subpixel: bool = True):
        super().__init__()
        self.conv = _reflect_conv3x3(cin, cout)
        self.subpixel = subpixel

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.subpixel:
            y = F.conv_transpose2d(F.pad(x, (1, 1, 1, 1), mode="replicate"),
                                   subpixel_kernel(self.conv.weight), self.conv.bias, stride=2, padding=3)
        else:
            y = self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))
        return F.leaky_relu(y, 0.01)

    def to_transposed(self) -> nn.ConvTranspose2d:
        """A frozen ``nn.ConvTranspose2d`` (stride 2, padding 3) computing this layer's conv
        from the replicate-padded (by 1) low-resolution input (activation not included)."""
        cin, cout = self.conv.in_channels, self.conv.out_channels
        deconv = nn.ConvTranspose2d(cin, cout, 4, stride=2, padding=3, bias=True)
        with torch.no_grad():
            deconv.weight.copy_(subpixel_kernel(self.conv.weight.detach()))
            deconv.bias.copy_(self.conv.bias.detach())
        return deconv


class DepthDecoder(nn.Module):
    """The release's disparity decoder.

    Level i = 4 ... 0 (features f_i at 1/2^(i+1) of the input):
    ``a = conv_i(x_{i+1})`` (level 4: ``conv_4(reduce_4(f_4))``), concatenated with
    ``reduce_i(f_i)`` (1x1, no bias) for i < 4, LeakyReLU, then :class:`UpConv` to
    ``x_i`` at 1/2^i; ``disp_i = sigmoid(conv3x3(x_i))``.

    Args:
        num_ch_enc: the encoder's five channel counts.
        num_scales: output scales 0 .. num_scales - 1 (1 to 5).
        channels: decoder channels per level (index = scale).
        subpixel: evaluate the up-convolutions in their exact low-resolution form (:class:`UpConv`).

    Forward:
        features: the encoder's five maps.
        returns ``[disp_0, ..., disp_{num_scales-1}]``, disp_s (B, 1, H / 2^s, W / 2^s) in [0, 1].
    """

    def __init__(self, num_ch_enc: Sequence[int], num_scales: int = MAX_SCALES,
                 channels: Sequence[int] = RELEASE_DECODER_CHANNELS, subpixel: bool = True):
        super().__init__()
        if not 1 <= num_scales <= MAX_SCALES:
            raise ValueError(f"num_scales must be in 1..{MAX_SCALES}, got {num_scales!r}")
        if len(num_ch_enc) != 5 or len(channels) != 5:
            raise ValueError(f"need 5 encoder and 5 decoder channel counts, got {num_ch_enc!r}, {channels!r}")
        self.num_scales = num_scales
        self.channels = tuple(int(c) for c in channels)
        dec = self.channels
        self.reduce = nn.ModuleList(nn.Conv2d(num_ch_enc[i], dec[i], 1, bias=False) for i in range(5))
        self.conv = nn.ModuleList(
            _reflect_conv3x3(dec[4] if i == 4 else dec[i + 1], dec[i]) for i in range(5)
        )
        self.upconv = nn.ModuleList(
            UpConv(dec[i] if i == 4 else 2 * dec[i], dec[i], subpixel) for i in range(5))
        self.dispconv = nn.ModuleList(_reflect_conv3x3(dec[s], 1) for s in range(num_scales))

    def forward(self, features: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        disps: list[torch.Tensor | None] = [None] * self.num_scales
        x = None
        for i in range(4, -1, -1):
            if i == 4:
                a = self.conv[4](self.reduce[4](features[4]))
            else:
                a = torch.cat([self.conv[i](x), self.reduce[i](features[i])], dim=1)
            x = self.upconv[i](F.leaky_relu(a, 0.01))
            if i < self.num_scales:
                disps[i] = torch.sigmoid(self.dispconv[i](x))
        return disps  # type: ignore[return-value]


class DepthNet(nn.Module):
    """Monocular disparity network (encoder + decoder).

    Args:
        num_layers: encoder depth, 18, 34 or 50 (the release: 50).
        width: channel multiplier of the encoder *and*, unless ``decoder_channels`` is given,
            of the release's decoder channels (64, 64, 128, 256, 512); 1.0 is the release.
        num_scales: disparity scales returned (1 to 5; the release: 5).
        decoder_channels: explicit decoder channels per level (index = scale).
        subpixel_upconv: compute each decoder "upsample + 3x3 conv" in its exact
            low-resolution form (same parameters, same function to float rounding, 2.25x
            fewer multiply-adds there); False runs it literally, as released.

    Forward:
        x: (B, 3, H, W) RGB in [0, 1], H and W multiples of 32, at least 64.
        returns ``[disp_s for s in range(num_scales)]``, disp_s (B, 1, H / 2^s, W / 2^s) in [0, 1].

    Example:
        >>> net = DepthNet(18, width=0.25, num_scales=4)
        >>> [tuple(d.shape) for d in net(torch.rand(1, 3, 64, 96))]
        [(1, 1, 64, 96), (1, 1, 32, 48), (1, 1, 16, 24), (1, 1, 8, 12)]
    """

    def __init__(self, num_layers: int = 50, width: float = 1.0, num_scales: int = MAX_SCALES,
                 decoder_channels: Sequence[int] | None = None, subpixel_upconv: bool = True):
        super().__init__()
        self.encoder = ResNetEncoder(num_layers, width, in_channels=3, activation="leaky_relu")
        if decoder_channels is None:
            decoder_channels = tuple(scaled(c, width) for c in RELEASE_DECODER_CHANNELS)
        self.decoder = DepthDecoder(self.encoder.num_ch_enc, num_scales, decoder_channels, subpixel_upconv)
        self.num_scales = num_scales

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        if x.dim() != 4 or x.shape[1] != 3:
            raise ValueError(f"DepthNet expects (B, 3, H, W) RGB, got {tuple(x.shape)}")
        check_input_size(x.shape[-2], x.shape[-1])
        return self.decoder(self.encoder(x))

    def fuse_for_inference(self, scales: Sequence[int] = (0,), channels_last: bool = True,
                           prepack: bool = True, dtype: torch.dtype = torch.float32) -> "InferenceDepthNet":
        """A separate, frozen copy for fast inference (this network is left untouched).

        Args:
            scales: output scales to compute, each < num_scales.
            channels_last: run activations channels-last, which oneDNN convolutions on CPU
                run faster.
            prepack: on CPU float32, use oneDNN convolutions with weights reordered once and
                fused bias/add/activation (see :class:`FusedConv`).
            dtype: torch.float32 (the default), or torch.bfloat16 on a GPU or a CPU with native
                bfloat16 (see :class:`InferenceDepthNet`).
        """
        return InferenceDepthNet(self, scales, channels_last, prepack, dtype)


def _fold(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    return fuse_conv_bn_eval(conv.eval(), bn.eval())


def fold_batchnorm(encoder: ResNetEncoder) -> ResNetEncoder:
    """In place: fold every BatchNorm of ``encoder`` (eval statistics) into the preceding conv
    and replace the BatchNorm by Identity. Only valid for inference."""
    encoder.conv1 = _fold(encoder.conv1, encoder.bn1)
    encoder.bn1 = nn.Identity()
    for layer in (encoder.layer1, encoder.layer2, encoder.layer3, encoder.layer4):
        for block in layer:
            pairs = [("conv1", "bn1"), ("conv2", "bn2")]
            if isinstance(block, Bottleneck):
                pairs.append(("conv3", "bn3"))
            elif not isinstance(block, BasicBlock):
                raise TypeError(f"fold_batchnorm: unexpected block {type(block).__name__}")
            for c, b in pairs:
                setattr(block, c, _fold(getattr(block, c), getattr(block, b)))
                setattr(block, b, nn.Identity())
            if block.downsample is not None:
                block.downsample = nn.Sequential(_fold(block.downsample[0], block.downsample[1]))
    return encoder


def _prepacked_ops_available() -> bool:
    ops = torch.ops.mkldnn
    try:
        return torch.backends.mkldnn.is_available() and all(
            hasattr(ops, name) for name in (
                "_convolution_pointwise", "_reorder_convolution_weight",
                "_convolution_transpose_pointwise", "_reorder_convolution_transpose_weight",
            )
        )
    except (AttributeError, RuntimeError):
        return False


# oneDNN convolutions with weights reordered once ("prepacked") and the bias, the residual add
# and the activation applied inside the kernel. These are the (private) ops torch.compile's
# CPU backend emits; InferenceDepthNet falls back to F.conv2d when they are missing.
PREPACKED_OPS = _prepacked_ops_available()
_LEAKY_SLOPE = 0.01


def bf16_supported() -> bool:
    """Whether this CPU runs oneDNN's bfloat16 convolutions natively (AVX512-BF16 or AMX; e.g.
    AMD Zen 4 and later, Intel Sapphire Rapids and later). Elsewhere bfloat16 is emulated and
    slower than float32, so :class:`InferenceDepthNet` refuses it on the CPU."""
    try:
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


BF16_PREPACKED = PREPACKED_OPS and bf16_supported()
#: the dtypes :class:`InferenceDepthNet` computes in; bfloat16 rounds each activation to 8 bits
#: of mantissa (disparities within about 0.5% of float32's, tests/test_depth_nets.py)
INFERENCE_DTYPES = (torch.float32, torch.bfloat16)


class FusedConv(nn.Module):
    """Inference convolution (or stride-s transposed convolution): explicit padding, conv with
    bias, optional residual add, optional activation, in one oneDNN call where available.

    Args:
        conv: the (BatchNorm-folded) ``nn.Conv2d`` or ``nn.ConvTranspose2d`` to copy.
        act: None, "relu" or "leaky_relu" (slope 0.01), applied after the residual add.
        pre_pad: (left, right, top, bottom) padding applied with ``pre_pad_mode`` before the
            convolution; a non-zero ``padding_mode`` of ``conv`` is turned into this.
        prepack: use the prepacked oneDNN path on CPU float32 inputs when available (and on
            bfloat16 inputs with bfloat16 weights where :func:`bf16_supported`).

    Forward:
        x: (B, Cin, H, W); residual: None or a tensor of the output's shape.
    """

    def __init__(self, conv: nn.Conv2d | nn.ConvTranspose2d, act: str | None = None,
                 pre_pad: tuple[int, int, int, int] | None = None, pre_pad_mode: str = "replicate",
                 prepack: bool = True):
        super().__init__()
        if act not in (None, "relu", "leaky_relu"):
            raise ValueError(f"FusedConv: act must be None, 'relu' or 'leaky_relu', got {act!r}")
        if conv.groups != 1 or tuple(conv.dilation) != (1, 1):
            raise ValueError("FusedConv supports groups=1, dilation=1 only")
        self.transposed = isinstance(conv, nn.ConvTranspose2d)
        padding = tuple(conv.padding)
        if not self.transposed and conv.padding_mode != "zeros":
            pre_pad = (padding[1], padding[1], padding[0], padding[0])
            pre_pad_mode = conv.padding_mode
            padding = (0, 0)
        self.pre_pad, self.pre_pad_mode = pre_pad, pre_pad_mode
        self.padding, self.stride = list(padding), list(conv.stride)
        self.output_padding = list(getattr(conv, "output_padding", (0, 0)))
        self.act = act
        self.prepack = prepack
        weight = conv.weight.detach().clone()
        bias = conv.bias.detach().clone() if conv.bias is not None else torch.zeros(
            weight.shape[1] if self.transposed else weight.shape[0], dtype=weight.dtype)
        self.register_buffer("weight", weight)
        self.register_buffer("bias", bias)
        self._packed: dict[tuple, torch.Tensor] = {}  # oneDNN weights per input shape, built lazily

    def _packed_weight(self, x: torch.Tensor) -> torch.Tensor:
        # oneDNN picks the weight layout for a given input shape; a layout packed without
        # the shape can be ~50x slower for 1x1 convolutions, so pack per input shape.
        key = (self.weight.device, self.weight.dtype, self.weight.data_ptr(), tuple(x.shape))
        packed = self._packed.get(key)
        if packed is None:
            ops = torch.ops.mkldnn
            w = self.weight.contiguous(memory_format=torch.channels_last)
            if self.transposed:
                packed = ops._reorder_convolution_transpose_weight(
                    w, self.padding, self.output_padding, self.stride, [1, 1], 1, list(x.shape))
            else:
                packed = ops._reorder_convolution_weight(w, self.padding, self.stride, [1, 1], 1, list(x.shape))
            if len(self._packed) >= 8:  # a few input sizes at most; keep memory bounded
                self._packed.clear()
            self._packed[key] = packed
        return packed

    def forward(self, x: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
        if self.pre_pad is not None:
            x = F.pad(x, self.pre_pad, mode=self.pre_pad_mode)
        if (self.prepack and PREPACKED_OPS and x.device.type == "cpu" and x.dtype == self.weight.dtype
                and (x.dtype == torch.float32 or (x.dtype == torch.bfloat16 and BF16_PREPACKED))):
            return self._forward_prepacked(x, residual)
        if self.transposed:
            y = F.conv_transpose2d(x, self.weight, self.bias, self.stride, self.padding, self.output_padding)
        else:
            y = F.conv2d(x, self.weight, self.bias, self.stride, self.padding)
        if residual is not None:
            y = y + residual
        if self.act == "relu":
            return F.relu(y, inplace=True)
        if self.act == "leaky_relu":
            return F.leaky_relu(y, _LEAKY_SLOPE, inplace=True)
        return y

    def _forward_prepacked(self, x: torch.Tensor, residual: torch.Tensor | None) -> torch.Tensor:
        ops = torch.ops.mkldnn
        w = self._packed_weight(x)
        if residual is None:
            attr, scalars = {None: ("none", []), "relu": ("relu", []),
                             "leaky_relu": ("leaky_relu", [_LEAKY_SLOPE])}[self.act]
            if self.transposed:
                return ops._convolution_transpose_pointwise(
                    x, w, self.bias, self.padding, self.output_padding, self.stride, [1, 1], 1,
                    attr, scalars, "")
            return ops._convolution_pointwise(x, w, self.bias, self.padding, self.stride, [1, 1], 1,
                                              attr, scalars, "")
        if self.transposed:
            raise ValueError("FusedConv: residual add is supported for convolutions only")
        # oneDNN fuses add + ReLU but not add + LeakyReLU: that one runs in place afterwards.
        unary = "relu" if self.act == "relu" else None
        y = ops._convolution_pointwise.binary(x, residual, w, self.bias, self.padding, self.stride,
                                              [1, 1], 1, "add", None, unary, [], "")
        if self.act == "leaky_relu":
            y = F.leaky_relu(y, _LEAKY_SLOPE, inplace=True)
        return y


class DispHead(nn.Module):
    """Inference form of a disparity head: 3x3 reflect-padded conv to 1 channel, sigmoid.

    A convolution with one output channel runs far below peak in oneDNN (nothing to
    vectorise over outputs). Here the Cin-channel reduction is one matmul producing the 9
    per-tap partial sums at every pixel, those 9 channels are padded, and a tiny 9 -> 1 conv
    with a one-hot kernel adds the 9 shifted taps: the same sum, about 2x faster on CPU.

    Forward: (B, Cin, H, W) -> (B, 1, H, W) in [0, 1].
    """

    def __init__(self, conv: nn.Conv2d):
        super().__init__()
        if conv.out_channels != 1 or tuple(conv.kernel_size) != (3, 3) or tuple(conv.padding) != (1, 1) \
                or tuple(conv.stride) != (1, 1):
            raise ValueError("DispHead expects a 3x3, stride-1, padding-1 conv with one output channel")
        self.padding_mode = "constant" if conv.padding_mode == "zeros" else conv.padding_mode
        self.register_buffer("taps", conv.weight.detach().reshape(conv.in_channels, 9).clone())
        onehot = torch.zeros(1, 9, 3, 3, dtype=conv.weight.dtype)
        for k in range(9):
            onehot[0, k, k // 3, k % 3] = 1.0
        self.register_buffer("onehot", onehot)
        self.register_buffer("bias", conv.bias.detach().clone() if conv.bias is not None
                             else torch.zeros(1, dtype=conv.weight.dtype))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        partial = torch.matmul(x.permute(0, 2, 3, 1), self.taps).permute(0, 3, 1, 2)  # (B, 9, H, W)
        # The per-pixel matmul commutes with padding: pad its 9 channels, not the Cin inputs.
        partial = F.pad(partial, (1, 1, 1, 1), mode=self.padding_mode)
        return torch.sigmoid(F.conv2d(partial, self.onehot, self.bias))


class _FusedBlock(nn.Module):
    """A BatchNorm-folded residual block as FusedConv calls (activation after the add)."""

    def __init__(self, block: BasicBlock | Bottleneck, act: str, prepack: bool):
        super().__init__()
        names = ("conv1", "conv2", "conv3") if isinstance(block, Bottleneck) else ("conv1", "conv2")
        self.convs = nn.ModuleList(FusedConv(getattr(block, n), act, prepack=prepack) for n in names)
        self.downsample = (FusedConv(block.downsample[0], None, prepack=prepack)
                           if block.downsample is not None else None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = x
        for conv in self.convs[:-1]:
            out = conv(out)
        return self.convs[-1](out, residual=identity)


def _activation_name(module: nn.Module) -> str:
    return "leaky_relu" if isinstance(module, nn.LeakyReLU) else "relu"


class InferenceDepthNet(nn.Module):
    """Inference copy of a :class:`DepthNet`: same outputs (to float rounding), less work.

    Built by :meth:`DepthNet.fuse_for_inference`. Always in eval mode, no gradients. What it
    changes, none of which alters the function:

    * BatchNorm folded into the convolutions (eval statistics);
    * each decoder "nearest x2 upsample + 3x3 conv" as one stride-2 transposed conv on the
      low-resolution input (:func:`subpixel_kernel`, 16/36 of the multiply-adds);
    * LeakyReLU after a concatenation applied to each part inside its producing conv;
    * on CPU float32, oneDNN convolutions with weights reordered once and bias, residual add
      and activation fused into the kernel (:class:`FusedConv`); channels-last activations;
    * the one-channel disparity heads as a matmul plus a 9-tap sum (:class:`DispHead`);
    * only the requested scales' disparity heads (and no decoder level below them) computed.

    With ``dtype=torch.bfloat16`` the weights and activations are bfloat16 (the one change that
    does alter the function, by rounding: disparities within about 0.5% of float32's); on a CPU
    with native bfloat16 (:func:`bf16_supported`) oneDNN then runs it about 1.5x faster
    (docs/performance.md#against-the-authors-release). The input may be float32 and the outputs are float32.

    Forward:
        x: (B, 3, H, W) RGB in [0, 1], H and W multiples of 32, at least 64.
        returns ``[disp_s for s in scales]`` in the order given at construction, each
        (B, 1, H / 2^s, W / 2^s) float32 in [0, 1] (contiguous, channels-first).
    """

    def __init__(self, net: DepthNet, scales: Sequence[int] = (0,), channels_last: bool = True,
                 prepack: bool = True, dtype: torch.dtype = torch.float32):
        super().__init__()
        scales = tuple(int(s) for s in scales)
        if not scales or any(not 0 <= s < net.num_scales for s in scales):
            raise ValueError(f"scales must be a non-empty subset of 0..{net.num_scales - 1}, got {scales!r}")
        if dtype not in INFERENCE_DTYPES:
            raise ValueError(f"InferenceDepthNet: dtype must be one of {INFERENCE_DTYPES}, got {dtype}")
        if dtype == torch.bfloat16 and next(net.parameters()).device.type == "cpu" and not bf16_supported():
            # emulated bfloat16 runs several times slower than float32: refuse rather than crawl
            raise ValueError("InferenceDepthNet: this CPU has no native bfloat16 (AVX512-BF16 or AMX): "
                             "use float32 (precision fp32)")
        src = copy.deepcopy(net).eval()
        enc = fold_batchnorm(src.encoder)
        act = _activation_name(enc.layer1[0].act)
        self.stem = FusedConv(enc.conv1, "relu", prepack=prepack)
        self.layers = nn.ModuleList(
            nn.Sequential(*(_FusedBlock(b, act, prepack) for b in layer))
            for layer in (enc.layer1, enc.layer2, enc.layer3, enc.layer4)
        )
        dec = src.decoder
        self.lowest = min(scales)
        self.scales = scales
        levels = range(self.lowest, 5)
        # Level 4 feeds reduce_4 straight into conv_4 (activation after conv_4); below, the
        # LeakyReLU that follows the concatenation is applied inside both producers.
        self.reduce = nn.ModuleList(
            FusedConv(dec.reduce[i], None if i == 4 else "leaky_relu", prepack=prepack) for i in levels)
        self.conv = nn.ModuleList(FusedConv(dec.conv[i], "leaky_relu", prepack=prepack) for i in levels)
        self.upconv = nn.ModuleList(
            FusedConv(dec.upconv[i].to_transposed(), "leaky_relu", pre_pad=(1, 1, 1, 1),
                      pre_pad_mode="replicate", prepack=prepack)
            for i in levels)
        self.dispconv = nn.ModuleDict({str(s): DispHead(dec.dispconv[s]) for s in scales})
        self.channels_last = channels_last
        self.dtype = dtype
        self.to(dtype)
        self.eval()

    def train(self, mode: bool = True) -> "InferenceDepthNet":
        # BatchNorm is folded: training mode would silently mean nothing.
        return super().train(False)

    @torch.inference_mode()
    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        if x.dim() != 4 or x.shape[1] != 3:
            raise ValueError(f"InferenceDepthNet expects (B, 3, H, W) RGB, got {tuple(x.shape)}")
        check_input_size(x.shape[-2], x.shape[-1], "InferenceDepthNet")
        x = x.to(self.dtype)  # the same tensor in float32
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        f = [self.stem((x - INPUT_MEAN) / INPUT_STD)]
        for layer in self.layers:
            f.append(layer(f[-1]))
        out: dict[int, torch.Tensor] = {}
        x = None
        for i in range(4, self.lowest - 1, -1):
            k = i - self.lowest
            if i == 4:
                a = self.conv[k](self.reduce[k](f[4]))
            else:
                a = torch.cat([self.conv[k](x), self.reduce[k](f[i])], dim=1)
            x = self.upconv[k](a)
            if str(i) in self.dispconv:
                out[i] = self.dispconv[str(i)](x).contiguous().to(torch.float32)
        return [out[s] for s in self.scales]


class PoseNet(nn.Module):
    """Relative camera motion from a pair of frames.

    Args:
        num_layers: encoder depth (18 as released).
        width: channel multiplier of the encoder and of the 256-channel head.
        activation: encoder block non-linearity ("relu" as released for pose).

    Forward:
        pair: (B, 6, H, W), two RGB frames in [0, 1] stacked in *time order* [earlier, later].
        returns ``(axisangle, translation)``, each (B, 3) (radians, metres up to the
        monocular scale), describing M with ``p_later = M @ p_earlier``: M maps points from
        the earlier camera's frame to the later camera's frame.

    Use :meth:`pose` to get ``T_target_to_source`` for a frame id directly.
    """

    def __init__(self, num_layers: int = 18, width: float = 1.0, activation: Activation = "relu"):
        super().__init__()
        self.encoder = ResNetEncoder(num_layers, width, in_channels=6, activation=activation)
        c = scaled(256, width)
        self.reduce = nn.Conv2d(self.encoder.num_ch_enc[-1], c, 1)
        self.conv1 = nn.Conv2d(c, c, 3, 1, 1)
        self.conv2 = nn.Conv2d(c, c, 3, 1, 1)
        self.out = nn.Conv2d(c, 6, 1)

    def forward(self, pair: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if pair.dim() != 4 or pair.shape[1] != 6:
            raise ValueError(f"PoseNet expects (B, 6, H, W) (two RGB frames), got {tuple(pair.shape)}")
        f = self.encoder(pair)[-1]
        f = F.relu(self.reduce(f))
        f = F.relu(self.conv1(f))
        f = F.relu(self.conv2(f))
        v = self.out(f).mean(dim=(2, 3)) * POSE_SCALE
        return v[:, :3], v[:, 3:]

    def pose(self, target: torch.Tensor, source: torch.Tensor, frame_id: int) -> torch.Tensor:
        """``T_target_to_source`` (B, 4, 4) for source frame ``frame_id`` relative to the target.

        The pair is fed in time order, as released: [source, target] for negative ids
        ([I_-1, I_0]) and [target, source] for positive ids ([I_0, I_+1]). The network's M
        maps earlier -> later, so for a positive id M is already target -> source, and for a
        negative id (source earlier) it is source -> target and is inverted.

        Args:
            target: (B, 3, H, W) frame 0 in [0, 1].
            source: (B, 3, H, W) frame ``frame_id`` in [0, 1].
            frame_id: non-zero temporal offset of the source.
        """
        if frame_id == 0:
            raise ValueError("PoseNet.pose: frame_id must be non-zero (frame 0 is the target)")
        pair = torch.cat([source, target] if frame_id < 0 else [target, source], dim=1)
        axisangle, translation = self(pair)
        return pose_from_axis_angle(axisangle, translation, invert_pose=frame_id < 0)

"""The CPU inference path of :class:`stages.depth.nets.DepthNet`:
:meth:`~stages.depth.nets.DepthNet.fuse_for_inference` builds an :class:`InferenceDepthNet`,
the same function computed with less work (BatchNorm folded into the convolutions, oneDNN
convolutions with prepacked weights and fused bias/add/activation, :class:`FusedConv`, the
decoder's up-convolutions in their low-resolution form). Nothing here trains.
"""
from __future__ import annotations

import copy
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from stages.depth.nets import DepthNet, check_input_size
from stages.depth.resnet import INPUT_MEAN, INPUT_STD, BasicBlock, Bottleneck, ResNetEncoder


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
    (docs/performance.md). The input may be float32 and the outputs are float32.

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

"""Depth and pose networks as the STEPS/RNW release builds them; their CPU inference path is
:mod:`stages.depth.fused_inference`.

* :class:`DepthNet`: :class:`~stages.depth.resnet.ResNetEncoder` (no stem pool, LeakyReLU
  blocks) and :class:`DepthDecoder` (1x1 reduce on each skip, 3x3 reflect-padded convs,
  LeakyReLU, nearest x2 upsampling, sigmoid disparity at up to 5 scales).
  ``DepthNet(x)[s]`` is the disparity at scale s, (B, 1, H / 2^s, W / 2^s) in [0, 1];
  :func:`disp_to_depth` turns it into metres (0.1-100 m).
* :class:`PoseNet`: ResNet on a 6-channel frame pair, head 1x1 -> 256, two 3x3, 1x1 -> 6,
  spatial mean, x 0.01 -> axis-angle and translation; :meth:`PoseNet.pose` returns
  ``T_target_to_source`` under the project's convention for any frame id.
* :meth:`DepthNet.fuse_for_inference` -> :class:`~stages.depth.fused_inference.InferenceDepthNet`: the same function,
  cheaper: BatchNorm folded into the convolutions, channels-last memory, only the requested
  scales computed, each "nearest x2 upsample then 3x3 conv" evaluated at the low resolution
  as four interleaved 2x2 convolutions, i.e. one stride-2 transposed convolution (16 instead
  of 36 multiply-adds per low-resolution pixel and channel pair; exact, see
  :func:`subpixel_kernel`; training uses the same form by default), and on CPU oneDNN
  convolutions with prepacked weights and fused bias/add/activation
  (:class:`~stages.depth.fused_inference.FusedConv`).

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

import math
from typing import TYPE_CHECKING, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from stages.depth.geometry import pose_from_axis_angle
from stages.depth.resnet import (
    Activation,
    ResNetEncoder,
    scaled,
)

if TYPE_CHECKING:
    from stages.depth.fused_inference import InferenceDepthNet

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
        from stages.depth.fused_inference import InferenceDepthNet

        return InferenceDepthNet(self, scales, channels_last, prepack, dtype)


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

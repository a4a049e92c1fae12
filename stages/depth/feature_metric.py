"""The feature-metric loss of FeatDepth (Shu et al., ECCV 2020), for the day prior's objective.

Why: the photometric loss is flat on textureless surfaces, so there the depth is decided by the
smoothness term, not by the geometry (docs/findings.md#the-day-prior-and-its-bounds: trained with md2's
objective from a GT-trained depth, the net drifts from 0.10 to 0.15 AbsRel on its own training
frames while the loss falls). FeatDepth compares learned *features* instead of colours: a
feature net is trained to reconstruct the image (so its features keep the image's content),
with a *discriminative* term that rewards large feature gradients where the image is smooth
(so a textureless wall still has a slope to descend) and a *convergent* term that penalises
their second derivatives (so the slope is wide and smooth, a basin rather than a spike).

What is kept from FeatDepth (facts of the method and of its public code):

* the feature net: a ResNet encoder and a decoder that reconstructs the image from the deepest
  features alone (no skip connections); the loss warps the first feature level (stride 2);
* the regularisation on each of the five levels i, divided by 2^i and by 5:
  ``-dis * first-order + cvt * second-order`` edge-aware feature gradients, the edge weights
  ``exp(-|d I|)`` of the image resized to the level (``dis = cvt = 1e-3``);
* the feature-metric error: robust L1 of the target's features against each source's, warped
  with scale 0's depth and the predicted pose; its per-pixel minimum over the sources (no
  identity term), averaged over pixels.

What differs, and why (docs/method.md, deviations):

* By default the feature net trains *beside* the depth net, on its own loss, on the frames the
  depth net sees, detached (FeatDepth's ``mono_fm_joint`` trains it in the same step; its
  ``mono_fm`` uses one pretrained beforehand, which ``method: feature_net`` and
  ``loss.feature_net_weights`` reproduce): a pretraining stage would be another stage of the DAG
  for each seed. The depth and pose nets (and a joint SIE) see the features as fixed maps
  (detached): the feature-metric term moves the depth through the sampling coordinates only, as
  it does with a frozen feature net, and cannot flatten the features to lower itself.
* The features entering the feature-metric error are divided by each channel's mean absolute
  value over the batch (detached), so every channel counts at unit scale and the weight of the
  term does not depend on how large the discriminative term has grown the features (FeatDepth's
  weight 1e-3 presumes the scale its 30-epoch pretraining reached, which is not known).
* The first feature map is on the net's stride grid (output pixel u over input pixel 2u), so it
  is warped with :func:`~stages.depth.geometry.stride_grid_intrinsics` and the scale-0
  disparity box-filtered onto that grid; the image is reconstructed at full size only.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from stages.depth.geometry import stride_grid_downsample, stride_grid_intrinsics, warp
from stages.depth.losses import photometric_error, robust_l1
from stages.depth.nets import check_input_size, disp_to_depth
from stages.depth.resnet import ResNetEncoder, scaled

#: FeatDepth's weights of the discriminative and convergent terms (its public configs)
FEATDEPTH_DIS = 1e-3
FEATDEPTH_CVT = 1e-3
#: decoder channels per level (index = level) at width 1, as the depth decoder's
FEATURE_DECODER_CHANNELS = (16, 32, 64, 128, 256)
#: floor of a feature channel's mean absolute value in the normalisation (a dead channel)
CHANNEL_SCALE_EPS = 1e-3
#: added to the engine seed for the feature net's initialisation, drawn from its own stream
FEATURE_NET_SEED_OFFSET = 7919


def build_feature_net(num_layers: int, width: float, seed: int) -> "FeatureAutoencoder":
    """A :class:`FeatureAutoencoder` initialised from its own random stream (``seed`` +
    :data:`FEATURE_NET_SEED_OFFSET`), leaving the global one untouched: every other net of a run
    draws the same initialisation with and without the feature-metric term."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed + FEATURE_NET_SEED_OFFSET)
        return FeatureAutoencoder(num_layers, width)


def unit_scale(features: torch.Tensor, target: torch.Tensor | None = None) -> torch.Tensor:
    """``features`` (..., C, h, w) divided per channel by the mean absolute value of ``target``
    (B, C, h, w; default ``features``) over its batch and pixels, floored at
    :data:`CHANNEL_SCALE_EPS`: every channel at unit scale, as the feature-metric term sees it."""
    ref = features if target is None else target
    scale = ref.abs().mean(dim=(0, 2, 3)).clamp(min=CHANNEL_SCALE_EPS)  # (C,)
    return features / scale.view(-1, 1, 1)


class FeatureAutoencoder(nn.Module):
    """FeatDepth's feature net: a ResNet encoder (ReLU, as torchvision's) and a decoder from its
    deepest features back to the image, without skip connections.

    Args:
        num_layers, width: the encoder's ResNet depth (18, 34, 50) and channel multiplier.

    Forward:
        frames: (B, F, 3, H, W) RGB in [0, 1], frame 0 the target; H, W multiples of 32 and at
            least 64 (the deepest level, at 1/32, needs 2 pixels for the decoder's reflect padding).
        returns ``(levels, stems, reconstruction)``: the encoder's five maps of frame 0 (as
        :class:`~stages.depth.resnet.ResNetEncoder`), the first map of every frame
        (B, F, C0, H / 2, W / 2), and frame 0 reconstructed, (B, 3, H, W) in [0, 1]. The first
        maps of all frames go through BatchNorm in one batch, so they share its statistics.
    """

    def __init__(self, num_layers: int = 18, width: float = 1.0):
        super().__init__()
        self.encoder = ResNetEncoder(num_layers, width, in_channels=3, activation="relu")
        ch = self.encoder.num_ch_enc
        dec = [scaled(c, width) for c in FEATURE_DECODER_CHANNELS]
        # level i = 4 .. 0: conv3x3 + ELU on the map at stride 2^(i+1), then x2 upsampling
        self.convs = nn.ModuleList(
            nn.Conv2d(ch[4] if i == 4 else dec[i + 1], dec[i], 3, padding=1, padding_mode="reflect")
            for i in range(5))
        self.out = nn.Conv2d(dec[0], 3, 3, padding=1, padding_mode="reflect")

    def stems(self, frames: torch.Tensor) -> torch.Tensor:
        """The first feature map of every frame alone: (B, F, 3, H, W) -> (B, F, C0, H / 2, W / 2),
        all frames through BatchNorm in one batch (what a frozen feature net needs)."""
        if frames.dim() != 5 or frames.shape[2] != 3:
            raise ValueError(f"FeatureAutoencoder expects (B, F, 3, H, W) frames, got {tuple(frames.shape)}")
        check_input_size(frames.shape[-2], frames.shape[-1], "FeatureAutoencoder")
        b, n = frames.shape[:2]
        stems = self.encoder.stem(frames.transpose(0, 1).reshape(n * b, *frames.shape[2:]))  # frame-major
        return stems.view(n, b, *stems.shape[1:]).transpose(0, 1)

    def forward(self, frames: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor]:
        stems = self.stems(frames)
        enc = self.encoder
        levels = [stems[:, 0]]
        for layer in (enc.layer1, enc.layer2, enc.layer3, enc.layer4):
            levels.append(layer(levels[-1]))
        x = levels[4]
        for i in range(4, -1, -1):
            x = F.interpolate(F.elu(self.convs[i](x)), scale_factor=2, mode="nearest")
        return levels, stems, torch.sigmoid(self.out(x))


def _diffs(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed neighbour differences (x(u+1) - x(u), x(v+1) - x(v)): (B, C, H, W-1), (B, C, H-1, W)."""
    return x[..., :, 1:] - x[..., :, :-1], x[..., 1:, :] - x[..., :-1, :]


def feature_regularisation(feature: torch.Tensor, image: torch.Tensor, dis: float = FEATDEPTH_DIS,
                           cvt: float = FEATDEPTH_CVT) -> torch.Tensor:
    """FeatDepth's discriminative and convergent terms of one feature map.

    ``-dis * (mean|d_x f| e^{-|d_x I|} + mean|d_y f| e^{-|d_y I|})
    + cvt * (mean|d_xx f| e^{-|d_xx I|} + mean|d_xy f| e^{-|d_xy I|} + mean|d_yx f| e^{-|d_yx I|}
    + mean|d_yy f| e^{-|d_yy I|})``, the image gradients averaged over its channels, the means
    over every element (channels included).

    Args:
        feature: (B, C, h, w) feature map, h, w >= 2 (a second difference along a side of 2
            pixels is empty and left out: the deepest level at 64 x 192 is 2 x 6).
        image: (B, 3, H, W) in [0, 1]; area-resized to (h, w).
        dis, cvt: weights (>= 0) of the first-order reward and the second-order penalty.

    Returns:
        scalar; lower for features with large first and small second derivatives where the
        image is smooth.
    """
    if feature.dim() != 4 or image.dim() != 4 or feature.shape[0] != image.shape[0] or min(feature.shape[-2:]) < 2:
        raise ValueError(f"feature_regularisation: feature (B, C, h, w) with h, w >= 2 and image (B, 3, H, W) "
                         f"of the same B; got {tuple(feature.shape)} and {tuple(image.shape)}")
    img = F.interpolate(image, size=feature.shape[-2:], mode="area")
    fx, fy = _diffs(feature)
    ix, iy = _diffs(img)
    first = (fx.abs() * torch.exp(-ix.abs().mean(1, keepdim=True))).mean() + \
        (fy.abs() * torch.exp(-iy.abs().mean(1, keepdim=True))).mean()
    second = feature.new_zeros(())
    for f1, i1 in ((fx, ix), (fy, iy)):
        for f2, i2 in zip(_diffs(f1), _diffs(i1)):
            if f2.numel() == 0:
                continue
            second = second + (f2.abs() * torch.exp(-i2.abs().mean(1, keepdim=True))).mean()
    return -dis * first + cvt * second


def feature_net_loss(levels: Sequence[torch.Tensor], recon: torch.Tensor, target: torch.Tensor,
                     dis: float = FEATDEPTH_DIS, cvt: float = FEATDEPTH_CVT) -> dict[str, torch.Tensor]:
    """The feature net's own objective: the reconstruction's photometric error (0.85 SSIM +
    0.15 robust L1, averaged over pixels) plus :func:`feature_regularisation` of level i
    divided by 2^i and by the number of levels.

    Args:
        levels: the five maps of :class:`FeatureAutoencoder` for ``target``.
        recon, target: (B, 3, H, W) in [0, 1].

    Returns:
        "loss" (scalar), "reconstruction" and "regularisation" (detached parts).
    """
    rec = photometric_error(recon, target).mean()
    reg = sum(feature_regularisation(f, target, dis, cvt) / (2 ** i) for i, f in enumerate(levels)) / len(levels)
    return {"loss": rec + reg, "reconstruction": rec.detach(), "regularisation": reg.detach()}


def feature_metric_loss(stems: torch.Tensor, disp0: torch.Tensor, poses: Sequence[torch.Tensor], K0: torch.Tensor,
                        min_depth: float, max_depth: float) -> torch.Tensor:
    """The feature-metric error of the target's first feature map against the warped sources'.

    Args:
        stems: (B, F, C, H / 2, W / 2) first feature maps of :class:`FeatureAutoencoder`, frame
            0 the target; detached here (the depth moves through the warp's coordinates only)
            and divided per channel by the target's mean absolute value over the batch.
        disp0: (B, 1, H, W) scale-0 disparity in [0, 1]; box-filtered onto the stride grid.
        poses: F - 1 poses (B, 4, 4) ``T_target_to_source`` of frames 1 ...
        K0: (B, 3, 3) intrinsics at (H, W), pixels.
        min_depth, max_depth: the disparity-to-depth range, metres.

    Returns:
        scalar: the per-pixel minimum over the sources of the channel-mean robust L1, averaged
        over pixels (about 1.1 between unrelated unit-scale features, 1e-3 at a perfect match).
    """
    b, n_frames = stems.shape[:2]
    if len(poses) != n_frames - 1 or n_frames < 2:
        raise ValueError(f"feature_metric_loss: {n_frames} frames need {n_frames - 1} poses, got {len(poses)}")
    h, w = stems.shape[-2:]
    if tuple(disp0.shape[-2:]) != (2 * h, 2 * w):
        raise ValueError(f"feature_metric_loss: disparity {tuple(disp0.shape)} is not twice the features' "
                         f"{(h, w)}")
    feats = stems.detach()
    feats = unit_scale(feats, feats[:, 0])
    depth = disp_to_depth(stride_grid_downsample(disp0, 2, "box"), min_depth, max_depth)
    n = n_frames - 1
    K = stride_grid_intrinsics(K0, 2)
    src = feats[:, 1:].transpose(0, 1).reshape(n * b, *feats.shape[2:])  # source-major
    warped, _ = warp(src, depth.repeat(n, 1, 1, 1), torch.cat(list(poses)), K.repeat(n, 1, 1), padding="border")
    err = robust_l1(warped.view(n, b, *feats.shape[2:]), feats[:, 0].unsqueeze(0)).mean(2)  # (N, B, h, w)
    return err.min(dim=0).values.mean()

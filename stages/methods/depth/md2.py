"""Monodepth2 (``md2``) as a task of the training engine, and the multi-scale photometric
objective that every depth method (MD2, HE+MD2, RNW, STEPS) is built on.

The objective (Monodepth2 as the STEPS/RNW release uses it, docs/method.md section 4), per
output scale s = 0 .. S-1:

1. the disparity disp_s (B, 1, H/2^s, W/2^s) is upsampled bilinearly to the full input
   size (``loss.photometric_resolution: full``; the per-scale modes instead downsample the
   frames to disp_s, :func:`multiscale_photometric_loss`) and turned into depth with :func:`~stages.depth.nets.disp_to_depth` (0.1-100 m);
2. each source frame (ids -1, +1) is warped into frame 0 with that depth, the predicted pose
   ``T_target_to_source`` and the full-resolution K (bilinear, border padding);
3. per-pixel photometric errors pe = 0.85 SSIM-dissimilarity + 0.15 robust L1 of the warped
   sources and of the un-warped sources (identity, automasking), optionally times a pixel
   weight (STEPS's M_uc / M_h, *before* the minimum) and with RNW's static mask on the
   identity terms; the per-pixel minimum, averaged over pixels (not renormalised);
4. plus ``smoothness / 2^s`` times the edge-aware smoothness of the mean-normalised disp_s
   against frame 0 resized to scale s (never masked).

The loss is the mean over scales. Frames are whatever the method feeds its nets: raw for
MD2, HE/CLAHE/MCIE-enhanced for the HE row and RNW, I' for STEPS (:mod:`stages.methods.common`).
"""
from __future__ import annotations

from typing import Any, Callable, Iterable, Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from stages.depth.feature_metric import build_feature_net, feature_metric_loss, feature_net_loss
from stages.depth.geometry import (batched_matrix, full_size_intrinsics, pose_from_axis_angle, stride_grid_downsample,
                                   stride_grid_factor, stride_grid_intrinsics, warp)
from stages.depth.losses import (StaticMask, edge_aware_second_order_smoothness, edge_aware_smoothness,
                                 min_reprojection_loss, photometric_error)
from stages.config import ConfigError
from stages.depth.nets import DepthNet, PoseNet, disp_to_depth
from stages.evaluation.metrics import METRIC_NAMES, DepthProtocol, EvaluationError, aggregate, evaluate_image
from stages.methods.upstream_checkpoints import PathLike, load_denoiser, load_feature_net, resolve_checkpoint
from stages.methods.common import (build_denoiser, build_depth_net, build_pose_net, depth_prediction, frame0_input,
                                   frames_of, preprocess)
from stages.methods.train_stage_config import PHOTOMETRIC_RESOLUTIONS, SMOOTHNESS_ORDERS, TrainStageConfig, task_hparams
from stages.methods.registry import register
from stages.training import CheckpointError, TaskBase, load_weights


#: The photometric error given to a warped term that samples outside its source image when
#: ``loss.mask_out_of_view`` is on: above any photometric error (those are <= 1 + 1e-3 for
#: frames in [0, 1]) and any identity term, so such a term loses every per-pixel minimum it is
#: not alone in. Where every term of a pixel is out of view (automask off), the pixel adds
#: this constant to the loss without a gradient.
OUT_OF_VIEW_ERROR = 2.0


def pose_pairs(target: torch.Tensor, sources: Sequence[torch.Tensor], frame_ids: Sequence[int]) -> torch.Tensor:
    """The pose net's inputs for all sources in one batch, in time order as released (the
    same order as :meth:`PoseNet.pose`): [source, target] for negative ids, [target, source]
    for positive ones.

    Args:
        target: (B, 3, H, W) frame 0.
        sources: N frames (B, 3, H, W).
        frame_ids: their N non-zero ids.

    Returns:
        (N * B, 6, H, W), source-major.
    """
    if len(sources) != len(frame_ids) or any(i == 0 for i in frame_ids):
        raise ValueError(f"pose_pairs: need one non-zero frame id per source, got {list(frame_ids)}")
    return torch.cat([torch.cat([s, target] if i < 0 else [target, s], dim=1)
                      for s, i in zip(sources, frame_ids)], dim=0)


def poses_from_output(axisangle: torch.Tensor, translation: torch.Tensor,
                      frame_ids: Sequence[int]) -> list[torch.Tensor]:
    """Split the pose net's (N * B, 3) outputs for :func:`pose_pairs` into N (B, 4, 4)
    ``T_target_to_source``: the net maps earlier -> later, so negative ids are inverted."""
    n = len(frame_ids)
    aa, tr = axisangle.chunk(n, dim=0), translation.chunk(n, dim=0)
    return [pose_from_axis_angle(a, t, invert_pose=i < 0) for a, t, i in zip(aa, tr, frame_ids)]


def _photometric_terms(target: torch.Tensor, src: torch.Tensor, depth: torch.Tensor, T: torch.Tensor,
                       K: torch.Tensor, n: int, alpha: float, automask: bool, mask_out_of_view: bool = False
                       ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The per-pixel errors of G depth maps at the target's size, in one warp and one
    :func:`photometric_error` call: on a CPU the step is bound by per-op overhead on small
    tensors, not by FLOPs (docs/performance.md), and G x N calls of a dozen ops each were its
    largest cost.

    Args:
        target: (B, 3, h, w) frame 0; src: (N*B, 3, h, w) the N sources, source-major.
        depth: (G*B, 1, h, w) metres, G maps stacked scale-major.
        T: (N*B, 4, 4) ``T_target_to_source``; K: (B, 3, 3) intrinsics at (h, w), pixels.
        mask_out_of_view: a warped term whose point lands outside the source image (or behind
            its camera) becomes :data:`OUT_OF_VIEW_ERROR`, larger than any photometric error, so
            it never wins the per-pixel minimum over another term and carries no gradient
            (otherwise it compares the border pixels that grid_sample repeats).

    Returns:
        reprojection (G*B, N, h, w) and identity (G*B, N, h, w), the latter None without
        automasking (the identity terms are computed once and shared by the G maps).
    """
    b, h, w = target.shape[0], *target.shape[-2:]
    g = depth.shape[0] // b
    inv_K = torch.linalg.inv(K.float()).to(target.dtype)
    # stacking order on the batch dim: map (scale), then source, then batch item
    depth = depth.view(g, 1, b, 1, h, w).expand(g, n, b, 1, h, w).reshape(g * n * b, 1, h, w)
    warped, valid = warp(src.repeat(g, 1, 1, 1), depth, T.repeat(g, 1, 1), K.repeat(n * g, 1, 1),
                         padding="border", inv_K=inv_K.repeat(n * g, 1, 1))
    pred = torch.cat([warped, src]) if automask else warped  # identity terms last, once
    groups = g + 1 if automask else g
    pe = photometric_error(pred, target, alpha).view(groups, n, b, h, w).transpose(1, 2)  # (groups, B, N, h, w)
    reprojection = pe[:g].reshape(g * b, n, h, w)
    if mask_out_of_view:
        inside = valid.view(g, n, b, h, w).transpose(1, 2).reshape(g * b, n, h, w) > 0
        reprojection = torch.where(inside, reprojection, reprojection.new_tensor(OUT_OF_VIEW_ERROR))
    identity = pe[g:].expand(g, b, n, h, w).reshape(g * b, n, h, w) if automask else None
    return reprojection, identity


def multiscale_photometric_loss(
    target: torch.Tensor,
    sources: Sequence[torch.Tensor],
    disps: Sequence[torch.Tensor],
    poses: Sequence[torch.Tensor],
    K: torch.Tensor,
    *,
    alpha: float = 0.85,
    smoothness: float = 1e-3,
    automask: bool = True,
    min_depth: float = 0.1,
    max_depth: float = 100.0,
    pixel_weight: torch.Tensor | None = None,
    identity_mask: torch.Tensor | None = None,
    resolution: str = "full",
    smoothness_order: int = 1,
    mask_out_of_view: bool = False,
) -> dict[str, torch.Tensor]:
    """Monodepth2's self-supervised objective over all scales (see the module docstring).

    Args:
        target: (B, 3, H, W) frame 0 in [0, 1].
        sources: N source frames (B, 3, H, W) in [0, 1].
        disps: S disparities, disps[s] (B, 1, H/2^s, W/2^s) in [0, 1].
        poses: N poses (B, 4, 4) ``T_target_to_source``.
        K: intrinsics in pixels: (B, 3, 3) at full resolution (H, W), or (B, S', 3, 3) per
            scale (scale s at the size of disps[s], the triplet dataset's "K"), S' >= S;
            ``per_scale`` needs the latter, the others read scale 0.
        alpha: SSIM weight of the photometric error (0.85).
        smoothness: smoothness weight at scale 0 (1e-3), divided by 2^s at scale s.
        automask: include the identity (un-warped) errors in the per-pixel minimum.
        min_depth, max_depth: disparity-to-depth range, metres.
        pixel_weight: (B, 1, H, W) in [0, 1] multiplying every photometric term (warped and
            identity) before the minimum (STEPS's M_uc or M_h), or None.
        identity_mask: (B, N or 1, H, W) in {0, 1}, RNW's static mask on the identity terms.
        resolution: where the photometric terms of scale s are computed:
            ``full`` (Monodepth2 and the release): every disparity upsampled to (H, W), the
            frames at full size; ``per_scale``: the frames area-downsampled to the
            disparity's size, with that scale's pixel-centre K from ``K`` (consistent with
            the frames, offset from the net's stride grid);
            ``per_scale_grid``: the frames downsampled onto the net's stride grid (coarse
            pixel u over full pixel 2^s u, :func:`stride_grid_downsample`) with K0 scaled to
            that grid; ``per_scale_sfm`` (SfMLearner's and Monodepth's convention): the frames
            area-downsampled, K0 with its first two rows divided by 2^s, so the principal
            point follows the stride grid while the frames do not (they disagree by
            (2^s - 1) / 2 full pixels). In the per-scale modes the pixel weight is
            downsampled like the frames and the static mask by picking pixels.
            docs/findings.md#the-day-prior-and-its-bounds compares the four.
        smoothness_order: 1, Monodepth2's first-order edge-aware smoothness; 2, its second-order
            form (:func:`~stages.depth.losses.edge_aware_second_order_smoothness`, 0 on planes).
        mask_out_of_view: warped terms that sample outside their source lose the per-pixel
            minimum (:func:`_photometric_terms`); False (Monodepth2, the release) compares them
            with the repeated border pixels.

    Returns:
        "loss" (scalar, the mean over scales of photometric + weighted smoothness),
        "photometric" and "smoothness" (their means over scales, the latter weighted), and
        "automask" (share of pixels at scale 0 learned from a warped source).
    """
    if len(sources) != len(poses) or not sources:
        raise ValueError(f"multiscale_photometric_loss: {len(sources)} sources but {len(poses)} poses")
    if not disps:
        raise ValueError("multiscale_photometric_loss: no disparities")
    if not automask and identity_mask is not None:
        raise ValueError("multiscale_photometric_loss: identity_mask (static mask) needs automask=True")
    if resolution not in PHOTOMETRIC_RESOLUTIONS:
        raise ValueError(f"multiscale_photometric_loss: resolution {resolution!r} is not one of {PHOTOMETRIC_RESOLUTIONS}")
    b, h, w = target.shape[0], *target.shape[-2:]
    n, n_scales = len(sources), len(disps)
    if K.dim() == 4 and K.shape[1] < n_scales:
        raise ValueError(f"multiscale_photometric_loss: K has {K.shape[1]} scales for {n_scales} disparities")
    if resolution == "per_scale" and K.dim() != 4:
        raise ValueError("multiscale_photometric_loss: resolution per_scale needs K per scale, (B, S, 3, 3)")
    T = torch.cat([batched_matrix(p, b, (4, 4), f"poses[{i}]") for i, p in enumerate(poses)])  # (N*B, 4, 4)
    src = torch.cat(list(sources))  # (N*B, 3, H, W)
    if smoothness_order not in SMOOTHNESS_ORDERS:
        raise ValueError(f"multiscale_photometric_loss: smoothness_order must be one of {SMOOTHNESS_ORDERS}, "
                         f"got {smoothness_order!r}")
    smooth = edge_aware_smoothness if smoothness_order == 1 else edge_aware_second_order_smoothness
    terms = dict(n=n, alpha=alpha, automask=automask, min_depth=min_depth, max_depth=max_depth,
                 pixel_weight=pixel_weight, identity_mask=identity_mask, mask_out_of_view=mask_out_of_view)
    K0 = batched_matrix(full_size_intrinsics(K), b, (3, 3), "K")  # (B, 3, 3) at (H, W)
    if resolution == "full":
        photo, auto = _full_size_photometric(target, src, disps, T, K0, **terms)
    else:
        photo, auto = _per_scale_photometric(target, src, disps, T, K, K0, resolution, **terms)
    smooth_sum = target.new_zeros(())
    for s, disp in enumerate(disps):
        down = _downsampler(resolution, (h, w), disp.shape[-2:])
        smooth_sum = smooth_sum + smoothness / (2 ** s) * smooth(disp, down(target))
    return {"loss": photo + smooth_sum / n_scales, "photometric": photo.detach(),
            "smoothness": smooth_sum.detach() / n_scales, "automask": auto.mean().detach()}


def _downsampler(resolution: str, full_size: tuple[int, int], size: tuple[int, int]
                 ) -> Callable[..., torch.Tensor]:
    """``down(x, mask=False)``: (B, C, H, W) at ``full_size`` to ``size`` as the scale's loss sees
    it: area resizing (``full``, ``per_scale``) or the stride grid's box filter
    (``per_scale_grid``); masks (``mask=True``) by picking the nearest pixel."""
    size = tuple(size)
    if resolution == "per_scale_grid":
        factor = stride_grid_factor(tuple(full_size), size)

        def down(x: torch.Tensor, mask: bool = False) -> torch.Tensor:
            return stride_grid_downsample(x, factor, "nearest" if mask else "box")
    else:
        def down(x: torch.Tensor, mask: bool = False) -> torch.Tensor:
            return x if tuple(x.shape[-2:]) == size else F.interpolate(x, size=size, mode="nearest" if mask else "area")
    return down


def _full_size_photometric(target: torch.Tensor, src: torch.Tensor, disps: Sequence[torch.Tensor], T: torch.Tensor,
                           K0: torch.Tensor, *, n: int, alpha: float, automask: bool, min_depth: float,
                           max_depth: float, pixel_weight: torch.Tensor | None,
                           identity_mask: torch.Tensor | None, mask_out_of_view: bool
                           ) -> tuple[torch.Tensor, torch.Tensor]:
    """Monodepth2's photometric term: every disparity upsampled (bilinear) to the frames' (H, W)
    and all S scales warped in one :func:`_photometric_terms` call with K0 (B, 3, 3).

    Returns (the mean over scales of the per-pixel minimum, a scalar; (B, 1, H, W) the
    automask of scale 0, 1 where a warped source won)."""
    b, h, w = target.shape[0], *target.shape[-2:]
    n_scales = len(disps)
    depth = torch.cat([disp_to_depth(d if d.shape[-2:] == (h, w) else
                                     F.interpolate(d, size=(h, w), mode="bilinear", align_corners=False),
                                     min_depth, max_depth) for d in disps])  # (S*B, 1, H, W)
    reprojection, identity = _photometric_terms(target, src, depth, T, K0, n, alpha, automask, mask_out_of_view)

    def stacked(m: torch.Tensor | None) -> torch.Tensor | None:
        return None if m is None else m.repeat(n_scales, 1, 1, 1)

    # All scales are at full resolution, so the mean over the stacked scales is the mean
    # of the per-scale means.
    photo, auto = min_reprojection_loss(reprojection, identity, stacked(pixel_weight), stacked(identity_mask))
    return photo, auto[:b]


def _per_scale_photometric(target: torch.Tensor, src: torch.Tensor, disps: Sequence[torch.Tensor], T: torch.Tensor,
                           K: torch.Tensor, K0: torch.Tensor, resolution: str, *, n: int, alpha: float, automask: bool,
                           min_depth: float, max_depth: float, pixel_weight: torch.Tensor | None,
                           identity_mask: torch.Tensor | None, mask_out_of_view: bool
                           ) -> tuple[torch.Tensor, torch.Tensor]:
    """The photometric term of each scale at its disparity's size (``per_scale`` with K[:, s],
    the grid modes with K0, (B, 3, 3) at full size, on the stride grid; :func:`_downsampler` resizes the frames,
    the pixel weight and the static mask). Returns what :func:`_full_size_photometric` does."""
    b, h, w = target.shape[0], *target.shape[-2:]
    photo_sum = target.new_zeros(())
    for s, disp in enumerate(disps):
        size = tuple(disp.shape[-2:])
        down = _downsampler(resolution, (h, w), size)
        if resolution == "per_scale":
            Ks = batched_matrix(K[:, s], b, (3, 3), f"K[:, {s}]")
        else:  # per_scale_grid, per_scale_sfm
            Ks = stride_grid_intrinsics(K0, stride_grid_factor((h, w), size))
        rep, ident = _photometric_terms(down(target), down(src), disp_to_depth(disp, min_depth, max_depth),
                                        T, Ks, n, alpha, automask, mask_out_of_view)
        photo_s, auto_s = min_reprojection_loss(
            rep, ident, None if pixel_weight is None else down(pixel_weight),
            None if identity_mask is None else down(identity_mask, mask=True))
        photo_sum = photo_sum + photo_s
        if s == 0:
            auto = auto_s
    return photo_sum / len(disps), auto


@register("md2")
class Monodepth2Task(TaskBase):
    """MonoDepth2 on (optionally classically enhanced / denoised) frames: ``method: md2``,
    also the day prior (``train_day``: the same task on day_train) and the HE+MonoDepth2 row
    (``input_enhancement: he``); the base of every depth method.

    Modules: "depth" (:class:`DepthNet`), "pose" (:class:`PoseNet`), and the frozen
    "denoiser" when ``cfg.denoise``. One optimiser "G". Selection: median-scaled abs_rel on
    the validation subset (lower is better).

    Args:
        cfg: the stage config.
        depth, pose: networks to train (default: built from ``cfg.model``), e.g. already
            initialised from the day model.
        denoiser: the trained denoiser (required when ``cfg.denoise``).
        protocol: the evaluation protocol for validation (the dataset's cap).

    Batch (the triplet dataset's): "color" (B, F, 3, H, W) in ``cfg.data.frame_ids`` order,
    "K" (B, S, 3, 3); validation batches (frame_ids (0,)) add "depth_gt" / "lidar_gt".
    """

    selection_metric = "abs_rel"
    selection_mode = "min"
    is_depth = True
    #: the predictor can return STEPS's bridge mask M_uc ("bridge_mask")
    mask_output = False

    def __init__(self, cfg: TrainStageConfig, *, depth: DepthNet | None = None, pose: PoseNet | None = None,
                 denoiser: nn.Module | None = None, protocol: DepthProtocol | None = None):
        super().__init__()
        if cfg.denoise and denoiser is None:
            raise ValueError("denoise: true needs the trained denoiser (denoiser_checkpoint)")
        self.cfg = cfg
        self.depth = depth if depth is not None else build_depth_net(cfg.model)
        self.pose = pose if pose is not None else build_pose_net(cfg.model)
        if self.depth.num_scales < cfg.model.num_scales:
            raise ValueError(f"depth net has {self.depth.num_scales} scales, model.num_scales is {cfg.model.num_scales}")
        self.denoiser = denoiser if cfg.denoise else None
        self.protocol = protocol or DepthProtocol()
        self.static = StaticMask(cfg.loss.static_quantile, cfg.loss.static_momentum) if cfg.loss.static_mask else None
        # from its own random stream, so that every other net (a subclass's discriminator too)
        # draws the same initialisation with and without it
        self.features_frozen = bool(cfg.loss.feature_metric > 0 and cfg.loss.feature_net_weights)
        if self.features_frozen:
            self.features = load_feature_net(cfg.loss.feature_net_weights, cfg.engine.seed)[0]
        elif cfg.loss.feature_metric > 0:
            self.features = build_feature_net(cfg.model.encoder_layers, cfg.model.encoder_width, cfg.engine.seed)
        else:
            self.features = None

    # ------------------------------------------------------------------ what the method needs
    # (class methods: answered from the stage config, before anything is built; see
    # stages.methods.registry)

    @classmethod
    def validate_config(cls, cfg: TrainStageConfig, section: str) -> None:
        """Checks of the stage config that concern the method (ConfigError naming the key)."""
        if cfg.mask != "none":
            raise ConfigError(f"{section}.mask: {cfg.mask!r} is a STEPS photometric pixel weight (muc needs the "
                              f"SIE's illumination), i.e. method 'steps'; method {cfg.method!r} takes 'none'")
        if not cfg.joint:
            raise ConfigError(f"{section}.joint: false only applies to method 'steps' (got {cfg.method!r})")

    @classmethod
    def checkpoint_needs(cls, cfg: TrainStageConfig) -> dict[str, str]:
        """{checkpoint kind: why} for :meth:`build` (kinds of stages.methods.upstream_checkpoints)."""
        needs = {}
        if cfg.init == "day":
            needs["day"] = f"init: day (method {cfg.method!r}) starts from the day model (or set init: scratch)"
        if cfg.denoise:
            needs["denoiser"] = "denoise: true needs the trained denoiser (or a weight file)"
        return needs

    @classmethod
    def uses_day_frames(cls, cfg: TrainStageConfig) -> bool:
        """Whether training batches need unpaired day frames (``batch["day_color"]``)."""
        return False

    @classmethod
    def train_frame_ids(cls, cfg: TrainStageConfig) -> tuple[int, ...]:
        """Frame ids of a training sample: the triplet of ``data.frame_ids``."""
        return cfg.data.frame_ids

    @classmethod
    def build(cls, cfg: TrainStageConfig, files: Mapping[str, PathLike],
              protocol: DepthProtocol | None = None) -> "Monodepth2Task":
        """The task with its checkpoints loaded (``files``: kind -> path, see
        :meth:`checkpoint_needs`)."""
        return cls(cfg, protocol=protocol, **cls.build_parts(cfg, files))

    @classmethod
    def build_parts(cls, cfg: TrainStageConfig, files: Mapping[str, PathLike]) -> dict[str, Any]:
        """The constructor's network arguments, loaded: the denoiser, then the depth and pose
        nets (copied from the day model with ``init: day``). Subclasses append theirs (the
        order fixes the draws of the seeded initialisation)."""
        denoiser = load_denoiser(files.get("denoiser"), cfg) if cfg.denoise else None
        depth, pose = build_depth_net(cfg.model), build_pose_net(cfg.model)
        if cfg.init == "day":
            file = resolve_checkpoint(files.get("day"), "day checkpoint (stage train_day)")
            try:
                load_weights(file, {"depth": depth, "pose": pose})
            except CheckpointError as exc:
                raise CheckpointError(f"init: day copies the day model's depth and pose nets, so model.* must match "
                                      f"the train_day stage: {exc}") from exc
        return {"depth": depth, "pose": pose, "denoiser": denoiser}

    # ------------------------------------------------------------------ inference
    # (validation and stages.methods.predictor.Predictor run the same two class methods)

    @classmethod
    def inference_modules(cls, cfg: TrainStageConfig) -> dict[str, Callable[[], nn.Module]]:
        """The modules :meth:`frame0` calls, by checkpoint name: a builder of each from
        ``cfg`` (untrained; the predictor loads their weights). Builders, so that asking for
        the names draws no random initialisation."""
        mods: dict[str, Callable[[], nn.Module]] = {"depth": lambda: build_depth_net(cfg.model)}
        if cfg.denoise:
            mods["denoiser"] = lambda: build_denoiser(cfg.denoiser)
        return mods

    @classmethod
    def frame0(cls, cfg: TrainStageConfig, nets: Mapping[str, Callable], color: torch.Tensor,
               with_mask: bool = False) -> dict[str, torch.Tensor]:
        """The trained pipeline on the target frame, at the network resolution.

        Args:
            cfg: the stage config the networks were trained with.
            nets: the :meth:`inference_modules` by name (any callables with their outputs;
                the predictor passes the fused depth net).
            color: (B, F, 3, h, w) or (B, 3, h, w) RGB in [0, 1]; frame 0 is used, resized to
                ``cfg.data.height x cfg.data.width`` when it has another size.
            with_mask: also return the method's photometric mask (STEPS's M_uc); ignored by
                methods without one (``mask_output`` False).

        Returns:
            "disp" (B, 1, H, W) in [0, 1]; "depth" (B, 1, H, W) metres (up to scale); "input"
            (B, 3, H, W) the frame fed to the depth net; "enhanced" (= "input") for methods
            with an enhancer (classical, denoiser; STEPS adds "illumination" and, with
            ``with_mask``, "bridge_mask" and "mask_illumination").
        """
        frame = frame0_input(color, cfg, nets.get("denoiser"))
        out: dict[str, torch.Tensor] = {}
        if cfg.input_enhancement != "none" or cfg.denoise:
            out["enhanced"] = frame
        out.update(depth_prediction(frame, cfg, nets["depth"]))
        return out

    # ------------------------------------------------------------------ engine protocol

    def modules(self) -> dict[str, nn.Module]:
        mods: dict[str, nn.Module] = {"depth": self.depth, "pose": self.pose}
        if self.denoiser is not None:
            mods["denoiser"] = self.denoiser
        if self.features is not None:
            mods["features"] = self.features
        return mods

    def frozen_modules(self) -> set[str]:
        frozen = {"denoiser"} if self.denoiser is not None else set()
        return frozen | {"features"} if self.features_frozen else frozen

    def depth_params(self) -> list[nn.Parameter]:
        return [*self.depth.parameters(), *self.pose.parameters()]

    def param_groups(self) -> dict[str, list[dict]]:
        """One optimiser "G": the depth and pose nets, and a feature net trained beside them (its
        own loss is added to G's; the two share no parameter and no gradient, see
        :meth:`depth_loss`, but with ``engine.grad_clip`` > 0 one norm clips them together, and a
        non-finite feature loss skips the depth step too)."""
        groups = [{"params": self.depth_params(), "name": "depth_pose"}]
        if self.features is not None and not self.features_frozen:
            groups.append({"params": list(self.features.parameters()), "name": "features"})
        return {"G": groups}

    def setup(self, device: torch.device) -> None:
        super().setup(device)
        if self.static is not None:
            self.static.to(device)

    def hparams(self) -> dict:
        return task_hparams(self.cfg)

    def extra_state(self) -> dict:
        return {"static_threshold": self.static.threshold.detach().cpu().clone()} if self.static is not None else {}

    def load_extra_state(self, state: Mapping[str, Any]) -> None:
        if self.static is not None and "static_threshold" in state:
            self.static.threshold.copy_(state["static_threshold"].to(self.static.threshold.device))

    # ------------------------------------------------------------------ training

    def prepare(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """The frames the nets and the loss see: {"frames": (B, F, 3, H, W) in [0, 1]}."""
        return {"frames": preprocess(frames_of(batch), self.cfg, self.nets.get("denoiser", self.denoiser))}

    def batchnorm_inputs(self, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """{"depth.encoder": the target frame (B, 3, H, W) as :meth:`prepare` feeds the depth
        net}: the inputs over which the engine's precise BN re-estimates the depth net's
        statistics (``engine.bn_recalibration_batches``). Called in eval mode, so an SIE or a
        denoiser in front of the depth net enhances as it does at inference. The encoder holds
        every BatchNorm of the depth net (the decoder has none), so it alone is run: the same
        statistics at about a fifth of the cost of the whole net (``bench/bench_validation.py``)."""
        return {"depth.encoder": self.prepare(batch)["frames"][:, 0]}

    def pixel_weight(self, prep: Mapping[str, Any]) -> torch.Tensor | None:
        """(B, 1, H, W) weight of the photometric terms, or None (none here; STEPS's M_h /
        M_uc override this hook)."""
        return None

    def depth_loss(self, prep: Mapping[str, Any], batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """Depth + pose forward and :func:`multiscale_photometric_loss`; adds "disps".

        With ``loss.feature_metric`` w > 0, "loss" adds w times FeatDepth's feature-metric term
        (:func:`~stages.depth.feature_metric.feature_metric_loss`, on detached features; logged
        as "feature_metric") and the feature net's own objective
        (:func:`~stages.depth.feature_metric.feature_net_loss` on the detached frames, so it
        reaches no depth, pose or SIE weight; logged as "feature_net", with its parts
        "feature_reconstruction" and "feature_regularisation"), so "loss" (and the logged
        "depth_loss") includes it. A frozen feature net (``loss.feature_net_weights``) only
        gives the first feature maps, in eval mode, and adds no loss of its own; it sees the
        frames this method feeds its depth net (enhanced for HE, RNW and STEPS), whatever
        frames it was pretrained on."""
        frames = prep["frames"]
        ids = list(self.cfg.data.frame_ids[1:])
        if frames.shape[1] != len(ids) + 1:
            raise ValueError(f"batch has {frames.shape[1]} frames, data.frame_ids {list(self.cfg.data.frame_ids)}")
        target = frames[:, 0]
        sources = [frames[:, i] for i in range(1, frames.shape[1])]
        disps = self.nets["depth"](target)[: self.cfg.model.num_scales]
        poses = self.relative_poses(target, sources, ids, batch)
        identity_mask = None
        if self.static is not None:
            self.static.update(sources, target)
            identity_mask = torch.cat([self.static(s, target) for s in sources], dim=1)
        loss = self.cfg.loss
        out = multiscale_photometric_loss(
            target, sources, disps, poses, batch["K"],
            alpha=loss.ssim_alpha, smoothness=loss.smoothness, automask=loss.automask,
            min_depth=self.cfg.model.min_depth, max_depth=self.cfg.model.max_depth,
            pixel_weight=self.pixel_weight(prep), identity_mask=identity_mask,
            resolution=loss.photometric_resolution, smoothness_order=loss.smoothness_order,
            mask_out_of_view=loss.mask_out_of_view)
        if self.features is not None:
            seen = frames.detach()  # a joint SIE in front is trained by the depth objective only
            if self.features_frozen:
                with torch.no_grad():
                    stems = self.nets["features"].stems(seen)
            else:
                levels, stems, recon = self.nets["features"](seen)
                own = feature_net_loss(levels, recon, seen[:, 0], loss.feature_dis, loss.feature_cvt)
                out["loss"] = out["loss"] + own["loss"]
                out.update(feature_net=own["loss"].detach(), feature_reconstruction=own["reconstruction"],
                           feature_regularisation=own["regularisation"])
            fm = feature_metric_loss(stems, disps[0], poses, full_size_intrinsics(batch["K"]),
                                     self.cfg.model.min_depth, self.cfg.model.max_depth)
            out["loss"] = out["loss"] + loss.feature_metric * fm
            out["feature_metric"] = fm.detach()
        out["disps"] = disps  # type: ignore[assignment]
        if identity_mask is not None:
            out["static_share"] = identity_mask.mean().detach()
        return out

    def relative_poses(self, target: torch.Tensor, sources: Sequence[torch.Tensor], ids: Sequence[int],
                       batch: Mapping[str, Any]) -> list[torch.Tensor]:
        """The pose net's ``T_target_to_source`` (B, 4, 4) for each source frame id in ``ids``."""
        axisangle, translation = self.nets["pose"](pose_pairs(target, sources, ids))
        return poses_from_output(axisangle, translation, ids)

    def training_step(self, batch: Mapping[str, Any], step: int) -> dict[str, Any]:
        prep = self.prepare(batch)
        d = self.depth_loss(prep, batch)
        logs = {k: v for k, v in d.items() if k not in ("loss", "disps")}
        return {"G": d["loss"], "depth_loss": d["loss"].detach(), **logs}

    # ------------------------------------------------------------------ validation

    def infer(self, batch: Mapping[str, Any] | torch.Tensor, with_mask: bool = False) -> dict[str, torch.Tensor]:
        """:meth:`frame0` with the current (bound) networks."""
        names = self.inference_modules(self.cfg)
        nets = {n: self.nets.get(n, m) for n, m in self.modules().items() if n in names}
        return self.frame0(self.cfg, nets, frames_of(batch), with_mask=with_mask)

    @torch.no_grad()
    def validate(self, val_batches: Iterable[Mapping[str, Any]]) -> dict[str, float]:
        """Median-scaled depth metrics (stages.evaluation) of frame 0 against the batch's
        "depth_gt" (or "lidar_gt", per ``data.val_gt``), averaged over images. Images without
        a valid GT pixel are skipped and counted ("skipped")."""
        per_image, skipped = [], 0
        want = self.cfg.data.val_gt
        for batch in val_batches:
            if want == "sparse" or (want == "auto" and "depth_gt" not in batch):
                key = "lidar_gt"
            else:
                key = "depth_gt"
            if key not in batch:
                raise KeyError(f"validation batch has no '{key}' (keys {sorted(batch)}): the val split "
                               f"'{self.cfg.data.val_split}' needs depth GT (or set data.val_split: '')")
            depth = self.infer(batch)["depth"]
            gt = batch[key]
            for i in range(depth.shape[0]):
                name = f"{batch['seq'][i]} {batch['frame'][i]}" if "seq" in batch else f"image {len(per_image)}"
                try:
                    per_image.append(evaluate_image(depth[i, 0].detach().double().cpu().numpy(), gt[i, 0].cpu().numpy(),
                                                    self.protocol, None, name))
                except EvaluationError:
                    skipped += 1
        if not per_image:
            raise EvaluationError(f"validation: none of the {skipped} images of '{self.cfg.data.val_split}' "
                                  "has a valid GT pixel")
        agg = aggregate(per_image)
        metrics = {k: agg[k] for k in METRIC_NAMES}
        metrics["skipped"] = float(skipped)
        return metrics

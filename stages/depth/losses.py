"""Self-supervised depth losses (Monodepth2 as the STEPS/RNW release uses it).

Pure functions on tensors, composable by the method layer:

* :func:`ssim_dissimilarity` and :func:`photometric_error`: the per-pixel appearance error
  ``pe = 0.85 * clamp((1 - SSIM) / 2, 0, 1) + 0.15 * sqrt(diff^2 + 1e-6)``;
* :func:`per_pixel_min_reprojection`: the per-pixel minimum over source frames with identity
  automasking, optionally weighted per pixel by the bridge mask M_uc, and its mean
  :func:`min_reprojection_loss`;
* :func:`static_mask`, :func:`update_static_threshold` and :class:`StaticMask`: RNW's mask
  on the identity errors (pixels that hardly change between frames);
* :func:`edge_aware_smoothness`: the edge-aware first-order disparity smoothness.

Images are (B, C, H, W) in [0, 1]; per-pixel errors are (B, 1, H, W) (one channel per
source frame when stacked: (B, N, H, W)).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2
# The release's robust L1: sqrt(diff^2 + eps^2) with eps = 1e-3, smooth at diff = 0.
ROBUST_L1_EPS2 = 1e-6
# Added to identity errors so a warped source wins exact ties (see per_pixel_min_reprojection).
IDENTITY_TIE_OFFSET = 1e-5


def _check_pair(x: torch.Tensor, y: torch.Tensor, what: str) -> None:
    if x.dim() != 4 or x.shape != y.shape:
        raise ValueError(f"{what}: expected two (B, C, H, W) tensors of one shape, got "
                         f"{tuple(x.shape)} and {tuple(y.shape)}")


def _groups(x: torch.Tensor, y: torch.Tensor, what: str) -> int:
    """How many groups of y's batch x holds: x is (G * B, C, H, W), y (B, C, H, W)."""
    if x.dim() != 4 or y.dim() != 4 or x.shape[1:] != y.shape[1:] or y.shape[0] == 0 or x.shape[0] % y.shape[0]:
        raise ValueError(f"{what}: expected (G * B, C, H, W) and (B, C, H, W) tensors of one image shape, got "
                         f"{tuple(x.shape)} and {tuple(y.shape)}")
    return x.shape[0] // y.shape[0]


def box_mean3(t: torch.Tensor) -> torch.Tensor:
    """3x3 local mean of (N, C, H, W) with reflect padding (kornia's ``box_blur(t, (3, 3),
    border_type="reflect")`` up to float rounding), H and W >= 2.

    Two separable 3-tap sums of shifted views: on a CPU this is faster, forward and backward,
    than the depthwise 3x3 convolution of box_blur or avg_pool2d (docs/performance.md).
    """
    p = F.pad(t, (1, 1, 1, 1), mode="reflect")
    rows = p[..., :, :-2] + p[..., :, 1:-1] + p[..., :, 2:]
    return (rows[..., :-2, :] + rows[..., 1:-1, :] + rows[..., 2:, :]) / 9


def ssim_dissimilarity(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel structural dissimilarity ``clamp((1 - SSIM(x, y)) / 2, 0, 1)``.

    SSIM uses a 3x3 mean window on reflect-padded images, C1 = 0.01^2, C2 = 0.03^2 (values
    assume images in [0, 1]).

    Args:
        x: (B, C, H, W) images in [0, 1], H and W >= 2 (reflect padding); or (G * B, C, H, W),
            G images per y image, group-major (x[g * B + i] is compared with y[i]), so that
            many views of one target share the target's local statistics.
        y: (B, C, H, W) images in [0, 1].

    Returns:
        x's shape, in [0, 1]: 0 where x and y agree locally; 1 for perfectly anti-correlated
        local patterns.

    Example:
        >>> x = torch.rand(1, 3, 8, 8)
        >>> float(ssim_dissimilarity(x, x).max()) < 1e-6
        True
    """
    g = _groups(x, y, "ssim_dissimilarity")
    b, c, h, w = y.shape
    mu_y, m_yy = box_mean3(torch.cat([y, y * y], dim=1)).chunk(2, dim=1)
    xy = (x.view(g, b, c, h, w) * y).view_as(x)
    mu_x, m_xx, m_xy = box_mean3(torch.cat([x, x * x, xy], dim=1)).view(g, b, 3 * c, h, w).chunk(3, dim=2)
    sigma_x = m_xx - mu_x * mu_x
    sigma_y = m_yy - mu_y * mu_y
    sigma_xy = m_xy - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return torch.clamp((1 - num / den) / 2, 0, 1).view_as(x)


def robust_l1(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``sqrt((x - y)^2 + 1e-6)`` elementwise: L1 with a smooth minimum of 1e-3 at x = y."""
    return torch.sqrt((x - y) ** 2 + ROBUST_L1_EPS2)


def photometric_error(pred: torch.Tensor, target: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """Per-pixel appearance error between a synthesised view and the target.

    ``pe = alpha * ssim_dissimilarity + (1 - alpha) * sqrt(diff^2 + 1e-6)``, averaged over
    channels.

    Args:
        pred: (B, C, H, W) warped source image in [0, 1]; or (G * B, C, H, W), G views per
            target image, group-major (all warped sources of all scales in one call).
        target: (B, C, H, W) target image in [0, 1].
        alpha: SSIM weight in [0, 1] (0.85 in Monodepth2 and the release).

    Returns:
        (B, 1, H, W) (or (G * B, 1, H, W)) error, >= (1 - alpha) * 1e-3 and <= 1 + small for
        images in [0, 1].
    """
    g = _groups(pred, target, "photometric_error")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"photometric_error: alpha must be in [0, 1], got {alpha!r}")
    l1 = robust_l1(pred.view(g, *target.shape), target).view_as(pred).mean(1, keepdim=True)
    if alpha == 0.0:
        return l1
    ssim = ssim_dissimilarity(pred, target).mean(1, keepdim=True)
    return alpha * ssim + (1 - alpha) * l1


def min_reprojection_loss(
    reprojection_errors: torch.Tensor,
    identity_errors: torch.Tensor | None = None,
    pixel_weight: torch.Tensor | None = None,
    identity_mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Monodepth2's minimum reprojection loss: the mean over B, H, W of
    :func:`per_pixel_min_reprojection`, and its automask. Arguments as there.

    Example:
        >>> rep = torch.tensor([[[[0.2]], [[0.5]]]])     # B=1, N=2, 1x1
        >>> idt = torch.tensor([[[[0.1]], [[0.9]]]])
        >>> loss, auto = min_reprojection_loss(rep, idt)
        >>> round(float(loss), 6), float(auto)
        (0.10001, 0.0)
    """
    best, automask = per_pixel_min_reprojection(reprojection_errors, identity_errors, pixel_weight, identity_mask)
    return best.mean(), automask


def per_pixel_min_reprojection(
    reprojection_errors: torch.Tensor,
    identity_errors: torch.Tensor | None = None,
    pixel_weight: torch.Tensor | None = None,
    identity_mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Monodepth2's per-pixel minimum over the reprojection errors, with identity automasking.

    For every pixel the loss is the minimum over the N warped sources' errors and (when
    given) the N un-warped ("identity") errors. A pixel whose identity error is smallest
    (static w.r.t. the camera, or textureless) contributes its identity error, which carries
    no gradient to depth or pose: it is masked out of learning.

    Tie-breaking: Monodepth2 adds N(0, 1e-5) noise to the identity errors. We add the constant
    1e-5 instead, which is deterministic and makes the warped source win exact ties (a static
    pixel then still has to be explained by the geometry, as it is when its errors differ by
    less than 1e-5).

    Args:
        reprojection_errors: (B, N, H, W) per-pixel errors of the warped sources (e.g.
            :func:`photometric_error` stacked along dim 1).
        identity_errors: (B, N, H, W) errors of the un-warped sources, or None for no
            automasking. Treated as constants (gradients still flow if they require grad).
        pixel_weight: (B, 1, H, W) weight in [0, 1] (the bridge mask M_uc) multiplying every
            term, warped and identity, *before* the minimum; the mean is not renormalised
            (docs/method.md section 3). None means 1.
        identity_mask: (B, N, H, W) or (B, 1, H, W) in {0, 1} multiplying the identity errors
            after the tie offset (RNW's static mask, :func:`static_mask`): where it is 0 the
            identity term is 0, so the pixel is excluded. None means 1.

    Returns:
        ``(minimum, automask)``: the (B, 1, H, W) per-pixel minimum, and a (B, 1, H, W) float
        mask, 1 where a warped source gave the minimum (the pixel is learned from), 0 where an
        identity term did.
    """
    if reprojection_errors.dim() != 4:
        raise ValueError(f"reprojection_errors must be (B, N, H, W), got {tuple(reprojection_errors.shape)}")
    b, n, h, w = reprojection_errors.shape
    terms = reprojection_errors
    if pixel_weight is not None:
        if pixel_weight.shape != (b, 1, h, w):
            raise ValueError(f"pixel_weight must be {(b, 1, h, w)}, got {tuple(pixel_weight.shape)}")
        terms = terms * pixel_weight
    if identity_errors is not None:
        if identity_errors.shape != reprojection_errors.shape:
            raise ValueError(
                f"identity_errors must match reprojection_errors {tuple(reprojection_errors.shape)}, "
                f"got {tuple(identity_errors.shape)}"
            )
        ident = identity_errors + IDENTITY_TIE_OFFSET
        if identity_mask is not None:
            if identity_mask.dim() != 4 or identity_mask.shape[0] != b or identity_mask.shape[1] not in (1, n) \
                    or identity_mask.shape[-2:] != (h, w):
                raise ValueError(
                    f"identity_mask must be (B, N or 1, H, W) = ({b}, {n} or 1, {h}, {w}), got "
                    f"{tuple(identity_mask.shape)}"
                )
            ident = ident * identity_mask
        if pixel_weight is not None:
            ident = ident * pixel_weight
        # Warped terms first: torch.min returns the first index among equal values, so the
        # warped source also wins ties the offset cannot break (both terms weighted to 0).
        terms = torch.cat([terms, ident], dim=1)
    elif identity_mask is not None:
        raise ValueError("identity_mask given without identity_errors")
    best, index = torch.min(terms, dim=1, keepdim=True)
    automask = (index < n).to(reprojection_errors.dtype)
    return best, automask


def frame_difference(source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Channel-mean absolute difference, (B, C, H, W) x 2 -> (B, 1, H, W)."""
    _check_pair(source, target, "frame_difference")
    return (source - target).abs().mean(1, keepdim=True)


def batch_quantile(diff: torch.Tensor, q: float) -> torch.Tensor:
    """Mean over the batch of each image's q-quantile of ``diff`` (B, 1, H, W) -> scalar."""
    if not 0.0 <= q <= 1.0:
        raise ValueError(f"quantile q must be in [0, 1], got {q!r}")
    return torch.quantile(diff.detach().flatten(1), q, dim=1).mean()


def update_static_threshold(threshold: torch.Tensor | None, value: torch.Tensor,
                            momentum: float = 0.98) -> torch.Tensor:
    """One EWMA step of RNW's static-mask threshold.

    ``new = momentum * threshold + (1 - momentum) * value``; the first value (``threshold``
    None or NaN) is taken as is, as RNW's EWMA does.

    Args:
        threshold: scalar tensor (the running value), None or NaN before the first update.
        value: scalar tensor, this batch's quantile (:func:`batch_quantile`).
        momentum: in [0, 1).

    Returns:
        the new scalar threshold (detached).
    """
    if not 0.0 <= momentum < 1.0:
        raise ValueError(f"momentum must be in [0, 1), got {momentum!r}")
    value = value.detach()
    if threshold is None or bool(torch.isnan(threshold)):
        return value.clone()
    return momentum * threshold.detach() + (1 - momentum) * value


def static_mask(source: torch.Tensor, target: torch.Tensor, threshold: torch.Tensor | float) -> torch.Tensor:
    """RNW's identity mask: 1 where ``mean_c |source - target| > threshold``.

    Args:
        source, target: (B, C, H, W) un-warped source frame and target frame in [0, 1].
        threshold: scalar (tensor or float).

    Returns:
        (B, 1, H, W) float in {0, 1}; 0 marks pixels that barely change between the frames
        (their identity term is zeroed, so they are excluded from the loss).
    """
    return (frame_difference(source, target) > threshold).to(source.dtype)


class StaticMask(nn.Module):
    """Stateful wrapper of :func:`static_mask` with the EWMA threshold as a buffer (so it is
    saved in checkpoints and restored on resume).

    Args:
        quantile: per-image quantile of the frame difference feeding the EWMA (0.2 nuScenes).
        momentum: EWMA momentum (0.98).

    Usage per training step: ``mask.update(sources, target)`` once with all sources, then
    ``mask(source, target)`` per source, one mask for every scale (the methods'
    ``depth_loss``). The release updates inside its per-scale loop instead, scales x sources
    EWMA steps per step on the same full-resolution differences, masking scale s with the
    threshold after s + 1 of those rounds: the same fixed point, averaged over fewer steps
    (docs/release_configs.md, *Lines that hold for all three profiles*).
    """

    threshold: torch.Tensor

    def __init__(self, quantile: float = 0.2, momentum: float = 0.98):
        super().__init__()
        if not 0.0 <= quantile <= 1.0:
            raise ValueError(f"StaticMask: quantile must be in [0, 1], got {quantile!r}")
        if not 0.0 <= momentum < 1.0:
            raise ValueError(f"StaticMask: momentum must be in [0, 1), got {momentum!r}")
        self.quantile = quantile
        self.momentum = momentum
        self.register_buffer("threshold", torch.tensor(float("nan")))

    @torch.no_grad()
    def update(self, sources: list[torch.Tensor] | torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Fold each source's batch quantile into the threshold; returns the new threshold."""
        if isinstance(sources, torch.Tensor):
            sources = [sources]
        value = self.threshold
        for src in sources:
            q = batch_quantile(frame_difference(src, target), self.quantile)
            value = update_static_threshold(value, q, self.momentum)
        self.threshold.copy_(value)
        return self.threshold.clone()

    def forward(self, source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) mask in {0, 1}; all ones before the first update."""
        if bool(torch.isnan(self.threshold)):
            return torch.ones_like(source[:, :1])
        return static_mask(source, target, self.threshold)


def _image_gradients(image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Channel-mean absolute image differences of neighbouring pixels, the edge weights' input
    of both smoothness terms: ``(|d_x I|, |d_y I|)`` of shapes (B, 1, H, W-1) and (B, 1, H-1, W)
    for an image (B, C, H, W)."""
    ix = (image[..., :, :-1] - image[..., :, 1:]).abs().mean(1, keepdim=True)
    iy = (image[..., :-1, :] - image[..., 1:, :]).abs().mean(1, keepdim=True)
    return ix, iy


def edge_aware_smoothness(disp: torch.Tensor, image: torch.Tensor, normalise: bool = True) -> torch.Tensor:
    """Edge-aware first-order smoothness of a disparity map.

    ``mean|d_x d| * exp(-mean_c|d_x I|) + mean|d_y d| * exp(-mean_c|d_y I|)`` with d the
    disparity divided by its per-image mean (when ``normalise``), so the loss does not push
    the disparity scale down.

    Args:
        disp: (B, 1, H, W) disparity (> 0).
        image: (B, C, H, W) image in [0, 1] at the same resolution.
        normalise: divide ``disp`` by its per-image mean (+1e-7) first.

    Returns:
        scalar loss >= 0; 0 for a constant disparity.
    """
    if disp.dim() != 4 or disp.shape[1] != 1 or image.dim() != 4 or disp.shape[-2:] != image.shape[-2:] \
            or disp.shape[0] != image.shape[0]:
        raise ValueError(
            f"edge_aware_smoothness: disp (B, 1, H, W) and image (B, C, H, W) must share B, H, W; "
            f"got {tuple(disp.shape)} and {tuple(image.shape)}"
        )
    if normalise:
        disp = disp / (disp.mean(dim=(2, 3), keepdim=True) + 1e-7)
    dx = (disp[..., :, :-1] - disp[..., :, 1:]).abs()
    dy = (disp[..., :-1, :] - disp[..., 1:, :]).abs()
    ix, iy = _image_gradients(image)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def edge_aware_second_order_smoothness(disp: torch.Tensor, image: torch.Tensor, normalise: bool = True) -> torch.Tensor:
    """Edge-aware second-order smoothness of a disparity map (SfMLearner's order, edge-aware).

    ``mean|d_xx d| * w_x + mean|d_yy d| * w_y`` with ``d_xx d = d(u-1) - 2 d(u) + d(u+1)`` and
    ``w_x = exp(-(|d_x I|(u-1/2) + |d_x I|(u+1/2)) / 2)`` (the channel-mean image gradients on
    both sides of the centre pixel), likewise in y. Why second order: the inverse depth of a
    plane is an affine function of the pixel coordinates, so this term is 0 on every plane,
    slanted ones included (the road, facades and car sides seen obliquely), while the
    first-order term (:func:`edge_aware_smoothness`) pulls them towards constant disparity,
    i.e. towards fronto-parallel planes; it decides where the photometric loss is flat
    (textureless surfaces, docs/findings.md#the-day-prior-and-its-bounds).

    Args:
        disp: (B, 1, H, W) disparity (> 0), H, W >= 3.
        image: (B, C, H, W) image in [0, 1] at the same resolution.
        normalise: divide ``disp`` by its per-image mean (+1e-7) first.

    Returns:
        scalar loss >= 0; 0 for any disparity affine in (u, v).
    """
    if disp.dim() != 4 or disp.shape[1] != 1 or image.dim() != 4 or disp.shape[-2:] != image.shape[-2:] \
            or disp.shape[0] != image.shape[0] or min(disp.shape[-2:]) < 3:
        raise ValueError(
            f"edge_aware_second_order_smoothness: disp (B, 1, H, W) and image (B, C, H, W) must share B, H, W "
            f"(H, W >= 3); got {tuple(disp.shape)} and {tuple(image.shape)}"
        )
    if normalise:
        disp = disp / (disp.mean(dim=(2, 3), keepdim=True) + 1e-7)
    dxx = (disp[..., :, :-2] - 2 * disp[..., :, 1:-1] + disp[..., :, 2:]).abs()
    dyy = (disp[..., :-2, :] - 2 * disp[..., 1:-1, :] + disp[..., 2:, :]).abs()
    ix, iy = _image_gradients(image)
    wx = torch.exp(-0.5 * (ix[..., :, :-1] + ix[..., :, 1:]))
    wy = torch.exp(-0.5 * (iy[..., :-1, :] + iy[..., 1:, :]))
    return (dxx * wx).mean() + (dyy * wy).mean()


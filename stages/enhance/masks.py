"""Pixel masks that down-weight unreliable pixels in the photometric loss.

* :func:`hard_band_mask` (M_h, the paper's ablation baseline): keep pixels whose enhanced
  grayscale, on the 0..255 scale, lies in [low, high] = [20, 200].
* :func:`bridge_mask` (M_uc, STEPS Eq. 7 as released): a soft "bridge" over the
  illumination map x, 1 between two per-image bounds and falling off as a Cauchy-like
  curve outside them.

Both are pure functions, return detached float tensors and treat each image of the batch on
its own.
"""
from __future__ import annotations

import torch


def _check_map(x: torch.Tensor, name: str) -> None:
    if x.ndim != 4 or x.shape[1] != 1:
        raise ValueError(f"{name}: expected (B, 1, H, W), got {tuple(x.shape)}")


def hard_band_mask(gray: torch.Tensor, low: float = 20.0, high: float = 200.0) -> torch.Tensor:
    """M_h: 1 where low <= 255 * gray <= high, else 0.

    The comparison is on the unquantised value 255 * gray (no rounding), bounds inclusive.

    Args:
        gray: (B, 1, H, W) enhanced grayscale in [0, 1].
        low, high: band on the 0..255 scale (0 <= low <= high <= 255).

    Returns:
        (B, 1, H, W) float {0, 1}, same dtype as ``gray``, detached.
    """
    _check_map(gray, "hard_band_mask")
    if not 0 <= low <= high <= 255:
        raise ValueError(f"hard_band_mask: need 0 <= low <= high <= 255, got low={low}, high={high}")
    v = gray.detach() * 255.0
    return ((v >= low) & (v <= high)).to(gray.dtype)


def bridge_bounds(
    x: torch.Tensor, a: float = 0.1, b: float = 0.9, lb_floor: float = 0.92
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-image bounds of the bridge mask.

    la = min + a * (median - min); lb = max(max - b * (max - median), lb_floor).
    The median is ``torch.median`` (the lower of the two middle values for an even count).

    Args:
        x: (B, 1, H, W) illumination map.
        a, b: in [0, 1].
        lb_floor: lower floor of lb (0.92 as released).

    Returns:
        (la, lb), each (B, 1, 1, 1).
    """
    _check_map(x, "bridge_mask")
    if not (0 <= a <= 1 and 0 <= b <= 1):
        raise ValueError(f"bridge_mask: a and b must lie in [0, 1], got a={a}, b={b}")
    flat = x.detach().flatten(1)
    lo = flat.min(dim=1).values
    hi = flat.max(dim=1).values
    med = flat.median(dim=1).values
    la = lo + a * (med - lo)
    lb = torch.clamp(hi - b * (hi - med), min=lb_floor)
    return la.view(-1, 1, 1, 1), lb.view(-1, 1, 1, 1)


def bridge_mask(
    x: torch.Tensor,
    a: float = 0.1,
    b: float = 0.9,
    p: float = 5.0,
    q: float = 5.0,
    lb_floor: float = 0.92,
) -> torch.Tensor:
    """M_uc, the STEPS bridge mask of an illumination map.

    M = 1 for la <= x <= lb; 1 / (1 + p^2 (x - la)^2) for x < la; 1 / (1 + q^2 (x - lb)^2)
    for x > lb, with la, lb from :func:`bridge_bounds` (per image).

    Decision: the release tests la < x < lb strictly, so a pixel exactly at la or lb gets
    0 - a jump in an otherwise continuous curve (both outer branches equal 1 there). Here the
    band is closed, the curve is continuous and equals 1 at the bounds. The upper branch
    uses lb (the paper's Eq. writes (x - a); the release, and we, use lb).

    Args:
        x: (B, 1, H, W) illumination map (STEPS: the last SIE stage's, before the upper clamp).
        a, b: bound parameters in [0, 1] (nuScenes: 0.1, 0.9).
        p, q: fall-off rates below la and above lb (nuScenes: 5, 5), >= 0.
        lb_floor: lower floor of lb (0.92).

    Returns:
        (B, 1, H, W) in (0, 1], same dtype as ``x``, detached (no gradient flows through it).
    """
    if p < 0 or q < 0:
        raise ValueError(f"bridge_mask: p and q must be >= 0, got p={p}, q={q}")
    la, lb = bridge_bounds(x, a, b, lb_floor)
    x = x.detach()
    below = 1.0 / (1.0 + (p * (x - la)) ** 2)
    above = 1.0 / (1.0 + (q * (x - lb)) ** 2)
    return torch.where(x < la, below, torch.where(x > lb, above, torch.ones_like(x)))

"""The batched multi-scale photometric objective against a straightforward reference: the
per-scale, per-source loops it replaced (one warp and one photometric error per source and
scale, kornia's box_blur for the SSIM means), kept here verbatim in behaviour. Loss values and
gradients (disparities, poses, frames, masks) must agree up to float rounding."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from kornia.filters import box_blur

from stages.depth.geometry import pose_from_axis_angle, warp
from stages.depth.losses import (SSIM_C1, SSIM_C2, edge_aware_smoothness, min_reprojection_loss, photometric_error,
                                 robust_l1, ssim_dissimilarity)
from stages.depth.nets import disp_to_depth
from stages.methods.depth.md2 import multiscale_photometric_loss


def reference_ssim_dissimilarity(x, y):
    def mean(t):
        return box_blur(t, (3, 3), border_type="reflect")

    mu_x, mu_y = mean(x), mean(y)
    sigma_x = mean(x * x) - mu_x * mu_x
    sigma_y = mean(y * y) - mu_y * mu_y
    sigma_xy = mean(x * y) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return torch.clamp((1 - num / den) / 2, 0, 1)


def reference_photometric_error(pred, target, alpha=0.85):
    l1 = robust_l1(pred, target).mean(1, keepdim=True)
    if alpha == 0.0:
        return l1
    return alpha * reference_ssim_dissimilarity(pred, target).mean(1, keepdim=True) + (1 - alpha) * l1


def reference_loss(target, sources, disps, poses, K, *, alpha=0.85, smoothness=1e-3, automask=True,
                   min_depth=0.1, max_depth=100.0, pixel_weight=None, identity_mask=None):
    h, w = target.shape[-2:]
    inv_K = torch.linalg.inv(K.float()).to(target.dtype)
    identity = torch.cat([reference_photometric_error(s, target, alpha) for s in sources], dim=1) if automask else None
    total = photo_sum = smooth_sum = target.new_zeros(())
    auto_share = None
    for s, disp in enumerate(disps):
        up = disp if disp.shape[-2:] == (h, w) else F.interpolate(disp, size=(h, w), mode="bilinear",
                                                                   align_corners=False)
        depth = disp_to_depth(up, min_depth, max_depth)
        errors = []
        for src, T in zip(sources, poses):
            warped, _ = warp(src, depth, T, K, padding="border", inv_K=inv_K)
            errors.append(reference_photometric_error(warped, target, alpha))
        photo, auto = min_reprojection_loss(torch.cat(errors, dim=1), identity, pixel_weight, identity_mask)
        scaled = target if disp.shape[-2:] == (h, w) else F.interpolate(target, size=disp.shape[-2:], mode="area")
        smooth = smoothness / (2 ** s) * edge_aware_smoothness(disp, scaled)
        total = total + photo + smooth
        photo_sum = photo_sum + photo.detach()
        smooth_sum = smooth_sum + smooth.detach()
        if s == 0:
            auto_share = auto.mean().detach()
    n = len(disps)
    return {"loss": total / n, "photometric": photo_sum / n, "smoothness": smooth_sum / n, "automask": auto_share}


def _inputs(dtype, b=2, n=2, scales=4, h=32, w=48, seed=0):
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(b, 3, h, w, generator=g, dtype=dtype).requires_grad_(True)
    sources = [torch.rand(b, 3, h, w, generator=g, dtype=dtype).requires_grad_(True) for _ in range(n)]
    disps = [(0.05 + 0.5 * torch.rand(b, 1, h // 2**s, w // 2**s, generator=g, dtype=dtype)).requires_grad_(True)
             for s in range(scales)]
    aa = (0.02 * torch.randn(n, b, 3, generator=g, dtype=dtype)).requires_grad_(True)
    tr = (0.1 * torch.randn(n, b, 3, generator=g, dtype=dtype)).requires_grad_(True)
    K = torch.tensor([[0.6 * w, 0, (w - 1) / 2], [0, 0.6 * w, (h - 1) / 2], [0, 0, 1]], dtype=dtype).expand(b, 3, 3)
    weight = torch.rand(b, 1, h, w, generator=g, dtype=dtype).requires_grad_(True)
    static = (torch.rand(b, n, h, w, generator=g, dtype=dtype) > 0.3).to(dtype)
    return target, sources, disps, aa, tr, K, weight, static


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", ["automask", "no_automask", "weighted_static", "alpha0", "one_source"])
def test_batched_loss_matches_reference(dtype, case):
    target, sources, disps, aa, tr, K, weight, static = _inputs(dtype, n=1 if case == "one_source" else 2)
    kwargs = {"automask": case != "no_automask", "alpha": 0.0 if case == "alpha0" else 0.85, "smoothness": 1e-2}
    if case == "weighted_static":
        kwargs.update(pixel_weight=weight, identity_mask=static)
    leaves = [target, *sources, *disps, aa, tr] + ([weight] if case == "weighted_static" else [])
    results = []
    for fn in (multiscale_photometric_loss, reference_loss):
        poses = [pose_from_axis_angle(aa[i], tr[i], invert_pose=i == 0) for i in range(len(sources))]
        out = fn(target, sources, disps, poses, K, **kwargs)
        grads = torch.autograd.grad(out["loss"], leaves)
        results.append((out, grads))
    (new, new_g), (ref, ref_g) = results
    tol = {"rtol": 1e-4, "atol": 1e-7} if dtype == torch.float32 else {"rtol": 1e-10, "atol": 1e-13}
    for key in ("loss", "photometric", "smoothness", "automask"):
        assert torch.allclose(new[key], ref[key], **tol), (key, float(new[key]), float(ref[key]))
    assert float(new["loss"].detach()) > 0.01
    for i, (a, r) in enumerate(zip(new_g, ref_g)):
        assert r.abs().max() > 0, f"leaf {i} has no reference gradient"
        assert torch.allclose(a, r, rtol=tol["rtol"], atol=tol["atol"] * 10 + 1e-5 * float(r.abs().max())), \
            f"gradient of leaf {i}: max diff {float((a - r).abs().max())}, scale {float(r.abs().max())}"


def test_ssim_matches_kornia_box_blur():
    g = torch.Generator().manual_seed(3)
    x, y = torch.rand(2, 3, 3, 17, 23, generator=g, dtype=torch.float64).unbind(0)
    assert torch.allclose(ssim_dissimilarity(x, y), reference_ssim_dissimilarity(x, y), rtol=1e-12, atol=1e-14)
    assert torch.allclose(photometric_error(x, y), reference_photometric_error(x, y), rtol=1e-12, atol=1e-14)


def test_grouped_views_equal_one_call_per_view():
    g = torch.Generator().manual_seed(4)
    target = torch.rand(2, 3, 9, 11, generator=g, dtype=torch.float64)
    views = torch.rand(3, 2, 3, 9, 11, generator=g, dtype=torch.float64)
    grouped = photometric_error(views.reshape(6, 3, 9, 11), target).view(3, 2, 1, 9, 11)
    for i in range(3):
        assert torch.allclose(grouped[i], reference_photometric_error(views[i], target), rtol=1e-12, atol=1e-14)
        assert torch.allclose(ssim_dissimilarity(views.reshape(6, 3, 9, 11), target).view(3, 2, 3, 9, 11)[i],
                              reference_ssim_dissimilarity(views[i], target), rtol=1e-12, atol=1e-14)


def test_broadcast_intrinsics_and_pose_match_batched():
    target, sources, disps, aa, tr, K, _, _ = _inputs(torch.float64)
    poses = [pose_from_axis_angle(aa[i], tr[i]) for i in range(2)]
    full = multiscale_photometric_loss(target, sources, disps, poses, K)["loss"]
    one_K = multiscale_photometric_loss(target, sources, disps, poses, K[:1])["loss"]
    assert torch.allclose(full, one_K, rtol=1e-12)
    with pytest.raises(ValueError, match="K has batch 3"):
        multiscale_photometric_loss(target, sources, disps, poses, K[:1].expand(3, 3, 3))

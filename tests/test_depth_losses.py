"""Photometric error, minimum reprojection with automasking, RNW's static mask, smoothness."""
import pytest
import torch

from stages.depth.losses import (
    IDENTITY_TIE_OFFSET,
    SSIM_C1,
    SSIM_C2,
    StaticMask,
    batch_quantile,
    edge_aware_second_order_smoothness,
    edge_aware_smoothness,
    min_reprojection_loss,
    photometric_error,
    ssim_dissimilarity,
    static_mask,
    update_static_threshold,
)


# --- SSIM / photometric -------------------------------------------------------------------

def test_ssim_dissimilarity_identical_is_zero_and_shape():
    x = torch.rand(2, 3, 7, 9)
    d = ssim_dissimilarity(x, x)
    assert d.shape == (2, 3, 7, 9)
    assert float(d.abs().max()) < 1e-6


def test_ssim_dissimilarity_constant_images_known_value():
    # sigma = 0: SSIM = (2 a b + C1) / (a^2 + b^2 + C1)
    # In float32 sigma = mean(x^2) - mean(x)^2 carries a rounding error of about eps * b^2 that
    # the ratio amplifies by 1 / C2 (about 1e-5 absolute here); float64 pins the formula.
    a, b = 0.2, 0.8
    ssim = (2 * a * b + SSIM_C1) / (a * a + b * b + SSIM_C1)
    for dtype, atol in ((torch.float32, 3e-5), (torch.float64, 1e-12)):
        d = ssim_dissimilarity(torch.full((1, 1, 4, 5), a, dtype=dtype), torch.full((1, 1, 4, 5), b, dtype=dtype))
        assert torch.allclose(d, torch.full_like(d, (1 - ssim) / 2), atol=atol)


def test_ssim_dissimilarity_checkerboard_vs_inverse():
    # x vs 1 - x on a 0/1 checkerboard: every 3x3 window holds 5 of one value and 4 of the
    # other, so mu_x = 5/9 or 4/9, mu_y = 1 - mu_x, sigma_x = sigma_y = mu(1 - mu) = 20/81 and
    # sigma_xy = -20/81 (reflect padding keeps the pattern at the borders).
    ii, jj = torch.meshgrid(torch.arange(6), torch.arange(8), indexing="ij")
    x = ((ii + jj) % 2).float()[None, None]
    d = ssim_dissimilarity(x, 1 - x)
    s = 20 / 81
    mu = 5 / 9
    ssim = (2 * mu * (1 - mu) + SSIM_C1) * (-2 * s + SSIM_C2) / ((mu**2 + (1 - mu) ** 2 + SSIM_C1) * (2 * s + SSIM_C2))
    assert torch.allclose(d, torch.full_like(d, (1 - ssim) / 2), atol=1e-5)
    assert float(d.max()) <= 1.0 and float(d.min()) > 0.95


def test_photometric_error_constant_shift_known_value():
    target = torch.full((1, 3, 5, 6), 0.3)
    pred = target + 0.1
    pe = photometric_error(pred, target)
    assert pe.shape == (1, 1, 5, 6)
    ssim = (2 * 0.4 * 0.3 + SSIM_C1) / (0.16 + 0.09 + SSIM_C1)
    expected = 0.85 * (1 - ssim) / 2 + 0.15 * (0.01 + 1e-6) ** 0.5
    assert torch.allclose(pe, torch.full_like(pe, expected), atol=1e-6)
    # alpha = 0: the robust L1 alone; identical images: its floor sqrt(1e-6)
    assert torch.allclose(photometric_error(pred, target, alpha=0.0), torch.full_like(pe, (0.01 + 1e-6) ** 0.5))
    assert torch.allclose(photometric_error(target, target), torch.full_like(pe, 0.15 * 1e-3), atol=1e-7)


def test_photometric_error_exceptions():
    with pytest.raises(ValueError, match=r"photometric_error: expected \(G \* B, C, H, W\)"):
        photometric_error(torch.rand(1, 3, 4, 4), torch.rand(1, 3, 4, 5))
    with pytest.raises(ValueError, match="photometric_error: expected"):  # 3 views for 2 targets
        photometric_error(torch.rand(3, 3, 4, 4), torch.rand(2, 3, 4, 4))
    with pytest.raises(ValueError, match="alpha must be in"):
        photometric_error(torch.rand(1, 3, 4, 4), torch.rand(1, 3, 4, 4), alpha=1.5)


def test_photometric_error_gradcheck():
    x = torch.rand(1, 2, 5, 5, dtype=torch.float64, requires_grad=True)
    y = torch.rand(1, 2, 5, 5, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda a: photometric_error(a, y), (x,))


# --- minimum reprojection -----------------------------------------------------------------

def test_min_reprojection_picks_minimum_without_automask():
    rep = torch.tensor([[[[0.3, 0.1]], [[0.2, 0.4]]]])  # B=1, N=2, H=1, W=2
    loss, auto = min_reprojection_loss(rep)
    assert loss.ndim == 0
    assert torch.allclose(loss, torch.tensor((0.2 + 0.1) / 2))
    assert torch.equal(auto, torch.ones(1, 1, 1, 2))


def test_min_reprojection_automask_on_static_scene():
    # The camera did not move: the un-warped sources equal the target, while warping with a
    # (wrong) non-zero pose gives a larger error. Identity wins everywhere -> automask 0 and the
    # loss is the identity floor (0.15 * 1e-3) plus the tie offset.
    torch.manual_seed(0)
    tgt = torch.rand(2, 3, 6, 8)
    sources = [tgt.clone(), tgt.clone()]
    warped = [torch.roll(s, 1, dims=-1) for s in sources]
    rep = torch.cat([photometric_error(w, tgt) for w in warped], 1)
    idt = torch.cat([photometric_error(s, tgt) for s in sources], 1)
    loss, auto = min_reprojection_loss(rep, idt)
    assert float(auto.sum()) == 0.0
    assert torch.allclose(loss, torch.tensor(0.15e-3 + IDENTITY_TIE_OFFSET), atol=1e-7)


def test_min_reprojection_ties_go_to_the_warped_source():
    e = torch.full((1, 2, 3, 3), 0.25)
    loss, auto = min_reprojection_loss(e, e.clone())
    assert torch.equal(auto, torch.ones(1, 1, 3, 3))
    assert torch.allclose(loss, torch.tensor(0.25))


def test_min_reprojection_pixel_weight_not_renormalised():
    rep = torch.full((1, 2, 2, 2), 0.4)
    idt = torch.full((1, 2, 2, 2), 0.8)
    weight = torch.tensor([[[[1.0, 0.0], [0.5, 0.0]]]])
    loss, auto = min_reprojection_loss(rep, idt, pixel_weight=weight)
    # weighted minimum per pixel: 0.4, 0 (ties at 0 -> warped wins), 0.2, 0; mean over all 4
    assert torch.allclose(loss, torch.tensor((0.4 + 0.2) / 4))
    assert torch.equal(auto, torch.ones(1, 1, 2, 2))


def test_min_reprojection_identity_mask_excludes_pixels():
    rep = torch.full((1, 1, 1, 2), 0.4)
    idt = torch.full((1, 1, 1, 2), 0.9)
    mask = torch.tensor([[[[1.0, 0.0]]]])
    loss, auto = min_reprojection_loss(rep, idt, identity_mask=mask)
    assert torch.allclose(loss, torch.tensor(0.4 / 2))
    assert torch.equal(auto, torch.tensor([[[[1.0, 0.0]]]]))


def test_min_reprojection_exceptions():
    rep = torch.rand(1, 2, 3, 3)
    with pytest.raises(ValueError, match="identity_errors must match"):
        min_reprojection_loss(rep, torch.rand(1, 1, 3, 3))
    with pytest.raises(ValueError, match="pixel_weight must be"):
        min_reprojection_loss(rep, None, torch.rand(1, 2, 3, 3))
    with pytest.raises(ValueError, match="identity_mask given without"):
        min_reprojection_loss(rep, None, identity_mask=torch.ones(1, 1, 3, 3))
    with pytest.raises(ValueError, match="reprojection_errors must be"):
        min_reprojection_loss(torch.rand(2, 3, 3))


def test_min_reprojection_gradcheck():
    torch.manual_seed(3)
    # distinct values: the minimum is differentiable away from ties
    rep = (torch.rand(1, 2, 3, 4, dtype=torch.float64) + 0.1).requires_grad_(True)
    idt = torch.rand(1, 2, 3, 4, dtype=torch.float64) + 0.1
    w = torch.rand(1, 1, 3, 4, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda r: min_reprojection_loss(r, idt, w)[0], (rep,))


# --- static mask --------------------------------------------------------------------------

def test_update_static_threshold_known_values():
    v1, v2 = torch.tensor(0.5), torch.tensor(0.1)
    t = update_static_threshold(None, v1)
    assert float(t) == 0.5
    t = update_static_threshold(t, v2, momentum=0.98)
    assert torch.allclose(t, torch.tensor(0.98 * 0.5 + 0.02 * 0.1))
    assert float(update_static_threshold(torch.tensor(float("nan")), v2)) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="momentum"):
        update_static_threshold(t, v2, momentum=1.0)


def test_batch_quantile_and_static_mask():
    tgt = torch.zeros(2, 3, 1, 5)
    src = torch.zeros(2, 3, 1, 5)
    src[0, :, 0] = torch.tensor([0.0, 0.1, 0.2, 0.3, 0.4])
    src[1, :, 0] = torch.tensor([0.0, 0.2, 0.4, 0.6, 0.8])
    diff = (src - tgt).abs().mean(1, keepdim=True)
    # 25% quantile per image: 0.1 and 0.2 -> mean 0.15
    assert torch.allclose(batch_quantile(diff, 0.25), torch.tensor(0.15))
    m = static_mask(src, tgt, 0.15)
    assert torch.equal(m[0, 0, 0], torch.tensor([0.0, 0.0, 1.0, 1.0, 1.0]))
    assert torch.equal(m[1, 0, 0], torch.tensor([0.0, 1.0, 1.0, 1.0, 1.0]))


def test_static_mask_module_state_and_updates():
    sm = StaticMask(quantile=0.25, momentum=0.9)
    tgt = torch.zeros(1, 3, 1, 5)
    src_a = torch.zeros(1, 3, 1, 5)
    src_a[0, :, 0] = torch.tensor([0.0, 0.1, 0.2, 0.3, 0.4])
    src_b = 2 * src_a
    assert torch.equal(sm(src_a, tgt), torch.ones(1, 1, 1, 5))  # before any update
    thr = sm.update([src_a, src_b], tgt)
    assert torch.allclose(thr, torch.tensor(0.9 * 0.1 + 0.1 * 0.2))
    assert "threshold" in sm.state_dict()
    restored = StaticMask(quantile=0.25, momentum=0.9)
    restored.load_state_dict(sm.state_dict())
    assert torch.equal(restored(src_a, tgt), sm(src_a, tgt))
    with pytest.raises(ValueError, match="quantile must be in"):
        StaticMask(quantile=2.0)


# --- smoothness ---------------------------------------------------------------------------

def test_smoothness_constant_disparity_is_zero():
    assert float(edge_aware_smoothness(torch.full((2, 1, 5, 6), 0.3), torch.rand(2, 3, 5, 6))) == 0.0


def test_smoothness_known_value_with_and_without_edge():
    # disparity 1,1,3,3 along x (mean 2 -> 0.5, 0.5, 1.5, 1.5): |d_x| = 0, 1, 0 -> mean 1/3
    disp = torch.tensor([1.0, 1.0, 3.0, 3.0]).view(1, 1, 1, 4).expand(1, 1, 2, 4).contiguous()
    flat = torch.full((1, 3, 2, 4), 0.5)
    assert torch.allclose(edge_aware_smoothness(disp, flat), torch.tensor(1 / 3))
    edge = flat.clone()
    edge[..., 2:] = 1.0  # an image edge of height 0.5 where the disparity jumps
    assert torch.allclose(edge_aware_smoothness(disp, edge), torch.tensor(1 / 3 * torch.exp(torch.tensor(-0.5)).item()))
    # without normalisation the raw jump of 2 counts
    assert torch.allclose(edge_aware_smoothness(disp, flat, normalise=False), torch.tensor(2 / 3))


def test_smoothness_exceptions_and_gradcheck():
    with pytest.raises(ValueError, match="must share B, H, W"):
        edge_aware_smoothness(torch.rand(1, 1, 4, 4), torch.rand(1, 3, 4, 5))
    disp = (torch.rand(1, 1, 4, 5, dtype=torch.float64) + 0.1).requires_grad_(True)
    img = torch.rand(1, 3, 4, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(edge_aware_smoothness, (disp, img))


def test_second_order_smoothness_is_zero_on_planes_and_not_on_kinks():
    # the inverse depth of any plane is affine in (u, v): a slanted plane costs nothing here,
    # but first-order smoothness charges its gradient
    v, u = torch.meshgrid(torch.arange(6.0), torch.arange(8.0), indexing="ij")
    plane = (0.2 + 0.05 * u + 0.03 * v).view(1, 1, 6, 8)
    img = torch.rand(1, 3, 6, 8)
    assert float(edge_aware_second_order_smoothness(plane, img)) == pytest.approx(0.0, abs=1e-6)
    assert float(edge_aware_smoothness(plane, img)) > 0.01
    # a kink along x: d = 1, 1, 1, 3, 5 (mean 2.2); |d_xx| = 0, 2, 0 / 2.2 -> mean 2 / 6.6 in x, 0 in y
    kink = torch.tensor([1.0, 1.0, 1.0, 3.0, 5.0]).view(1, 1, 1, 5).expand(1, 1, 3, 5).contiguous()
    flat = torch.full((1, 3, 3, 5), 0.5)
    assert float(edge_aware_second_order_smoothness(kink, flat)) == pytest.approx(2 / 6.6, rel=1e-5)
    # an image edge of 0.5 between u = 2 and u = 3: the kink's centre (u = 2) sees it on one side
    edge = flat.clone()
    edge[..., 3:] = 1.0
    expected = 2 / 6.6 * float(torch.exp(torch.tensor(-0.25)))
    assert float(edge_aware_second_order_smoothness(kink, edge)) == pytest.approx(expected, rel=1e-5)
    assert float(edge_aware_second_order_smoothness(kink, flat, normalise=False)) == pytest.approx(2 / 3, rel=1e-5)


def test_second_order_smoothness_exceptions_and_gradcheck():
    with pytest.raises(ValueError, match="H, W >= 3"):
        edge_aware_second_order_smoothness(torch.rand(1, 1, 2, 5), torch.rand(1, 3, 2, 5))
    with pytest.raises(ValueError, match="must share B, H, W"):
        edge_aware_second_order_smoothness(torch.rand(1, 1, 4, 4), torch.rand(1, 3, 4, 5))
    disp = (torch.rand(1, 1, 4, 5, dtype=torch.float64) + 0.1).requires_grad_(True)
    img = torch.rand(1, 3, 4, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(edge_aware_second_order_smoothness, (disp, img))

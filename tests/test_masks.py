import pytest
import torch

from stages.enhance.masks import bridge_bounds, bridge_mask, hard_band_mask


def as_map(values, dtype=torch.float64):
    return torch.tensor(values, dtype=dtype).view(1, 1, 1, -1)


def test_hard_band_known_values():
    v = as_map([0.0, 19.9, 20.0, 100.0, 200.0, 200.1, 255.0]) / 255.0
    m = hard_band_mask(v)
    assert m.shape == v.shape and m.dtype == v.dtype
    assert m.flatten().tolist() == [0, 0, 1, 1, 1, 0, 0]
    assert hard_band_mask(as_map([50.0]) / 255.0, low=60, high=70).item() == 0


def test_hard_band_errors_and_detached():
    x = torch.rand(2, 1, 4, 4, requires_grad=True)
    assert not hard_band_mask(x).requires_grad
    with pytest.raises(ValueError, match=r"hard_band_mask: expected \(B, 1, H, W\), got \(2, 3, 4, 4\)"):
        hard_band_mask(torch.rand(2, 3, 4, 4))
    with pytest.raises(ValueError, match="low=210, high=200"):
        hard_band_mask(x, low=210, high=200)


def test_bridge_known_values():
    x = as_map([0.0, 0.2, 0.4, 0.9, 1.0])
    la, lb = bridge_bounds(x)
    assert la.item() == pytest.approx(0.04)  # 0 + 0.1 * (0.4 - 0)
    assert lb.item() == pytest.approx(0.92)  # 1 - 0.9 * 0.6 = 0.46, floored at 0.92
    m = bridge_mask(x).flatten().tolist()
    assert m == pytest.approx([1 / (1 + 25 * 0.04**2), 1, 1, 1, 1 / (1 + 25 * 0.08**2)])
    # with a small b the floor does not bite: lb = 1 - 0.1 * 0.6 = 0.94
    assert bridge_bounds(x, b=0.1)[1].item() == pytest.approx(0.94)


def test_bridge_median_is_the_lower_middle_value():
    x = as_map([0.0, 0.2, 0.6, 1.0])
    la, _ = bridge_bounds(x, a=1.0)
    assert la.item() == pytest.approx(0.2)


def sweep_image(n_anchor=1000):
    """Fixed statistics (min 0, median 0.5, max 1.5) and a sweep of x across them."""
    sweep = torch.linspace(0.0, 1.5, 301, dtype=torch.float64)
    x = torch.cat([torch.full((n_anchor,), 0.5, dtype=torch.float64), sweep]).view(1, 1, 1, -1)
    return x, sweep


def test_bridge_shape_continuous_monotonic():
    x, sweep = sweep_image()
    la, lb = (v.item() for v in bridge_bounds(x))
    assert la == pytest.approx(0.05) and lb == pytest.approx(0.92)  # 1.5 - 0.9 * 1.0 = 0.6 -> 0.92
    m = bridge_mask(x).flatten()[-301:]
    below, band, above = m[sweep < la], m[(sweep >= la) & (sweep <= lb)], m[sweep > lb]
    assert torch.all(band == 1)
    assert torch.all(torch.diff(below) > 0)  # rising towards la
    assert torch.all(torch.diff(above) < 0)  # falling away from lb
    assert torch.all(below < 1) and torch.all(above < 1) and torch.all(m > 0)


def test_bridge_is_one_at_the_bounds_and_continuous():
    x, _ = sweep_image()
    la, lb = (v.item() for v in bridge_bounds(x))
    eps = 1e-6
    probe = torch.tensor([la - eps, la, la + eps, lb - eps, lb, lb + eps], dtype=torch.float64)
    # the probes are few, so the image statistics (and la, lb) stay those of the anchors
    img = torch.cat([x.flatten(), probe]).view(1, 1, 1, -1)
    assert bridge_bounds(img)[0].item() == pytest.approx(la)
    m = bridge_mask(img).flatten()[-6:]
    assert m[1].item() == 1.0 and m[4].item() == 1.0  # closed band (the release gives 0 here)
    assert torch.allclose(m, torch.ones(6, dtype=torch.float64), atol=1e-9)


def test_bridge_per_image_statistics_are_independent():
    x1 = torch.rand(1, 1, 6, 7, dtype=torch.float64)
    x2 = torch.rand(1, 1, 6, 7, dtype=torch.float64) * 0.3 + 0.8
    both = bridge_mask(torch.cat([x1, x2]), p=7.0, q=3.0)
    assert torch.equal(both[0:1], bridge_mask(x1, p=7.0, q=3.0))
    assert torch.equal(both[1:2], bridge_mask(x2, p=7.0, q=3.0))
    la, lb = bridge_bounds(torch.cat([x1, x2]))
    assert la.shape == (2, 1, 1, 1) and la[0] != la[1]


def test_bridge_detached_and_errors():
    x = torch.rand(2, 1, 5, 5, requires_grad=True)
    m = bridge_mask(x)
    assert m.shape == x.shape and m.dtype == x.dtype and not m.requires_grad
    with pytest.raises(ValueError, match=r"bridge_mask: expected \(B, 1, H, W\)"):
        bridge_mask(torch.rand(5, 5))
    with pytest.raises(ValueError, match="a=1.5"):
        bridge_mask(x, a=1.5)
    with pytest.raises(ValueError, match="p=-1"):
        bridge_mask(x, p=-1)

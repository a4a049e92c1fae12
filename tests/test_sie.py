"""Tests of stages/enhance/sie.py (the self-supervised illumination estimator and its loss),
its pretraining task (stages/methods/auxiliary/sie.py) and the grayscale / crop helpers it
uses (stages/imaging.py)."""
import math

import pytest
import torch

from stages.config import ConfigError, build
from stages.enhance.sie import (
    ILLUMINATION_MIN,
    NEIGHBOUR_OFFSETS,
    SIE,
    SIEConfig,
    SIEOutput,
    batch_statistics,
    count_parameters,
    enhance,
    fidelity_loss,
    sie_loss,
    smoothness_loss,
)
from stages.imaging import random_crop, to_gray
from stages.methods.auxiliary.sie import SIETask


def dark_image(batch: int = 2, size: int = 24) -> torch.Tensor:
    """A dark (mean ~0.11) grayscale scene: a ramp, a step and a fine texture."""
    yy, xx = torch.meshgrid(torch.linspace(0, 1, size), torch.linspace(0, 1, size), indexing="ij")
    base = 0.03 + 0.12 * xx + 0.05 * (yy > 0.5)
    texture = 0.02 * torch.sin(xx * 40) * torch.sin(yy * 30)
    return (base + texture).clamp(0, 1)[None, None].repeat(batch, 1, 1, 1)


# ---------------------------------------------------------------- network


def test_parameter_count_is_about_5k():
    sie = SIE(SIEConfig())
    # Phi_E at width 1: 3 convs of 10 + BN 2 = 32; Phi_C: 160 + 32 + 2 * 2320 + 2 * 32 + 145 = 5041
    assert count_parameters(sie.illumination_net) == 32
    assert count_parameters(sie.calibration_net) == 5041
    assert count_parameters(sie) == 5073


def test_forward_shapes_and_ranges():
    sie = SIE()
    gray = torch.rand(2, 1, 16, 20) * 0.3
    out = sie(gray)
    assert isinstance(out, SIEOutput)
    assert len(out.illumination) == len(out.inputs) == 3
    assert out.inputs[0] is gray
    for x in out.illumination:
        assert x.shape == (2, 1, 16, 20)
        assert x.min() >= ILLUMINATION_MIN and x.max() <= 1.0
    assert out.mask_illumination.shape == (2, 1, 16, 20)
    assert out.mask_illumination.min() >= ILLUMINATION_MIN
    assert out.mask_illumination.max() < 2.0
    rgb = torch.rand(2, 3, 16, 20) * 0.3
    enhanced = enhance(rgb, out.illumination[0])
    assert enhanced.shape == (2, 3, 16, 20)
    assert enhanced.min() >= 0 and enhanced.max() <= 1


def test_channels_last_weights_compute_the_layout_free_function():
    """The SIE keeps its conv weights channels-last (a CPU speed choice); the outputs and the
    gradients are those of the same weights in the default layout, up to float rounding, and a
    checkpoint written in either layout loads into the other."""
    torch.manual_seed(0)
    sie = SIE(SIEConfig())
    convs = [m for m in sie.modules() if isinstance(m, torch.nn.Conv2d)]
    assert convs and all(m.weight.is_contiguous(memory_format=torch.channels_last) for m in convs)
    plain = SIE(SIEConfig()).to(memory_format=torch.contiguous_format)
    plain.load_state_dict(sie.state_dict())
    assert all(m.weight.is_contiguous() for m in plain.modules() if isinstance(m, torch.nn.Conv2d))
    gray = dark_image(batch=3, size=20)
    outs = [net(gray) for net in (sie, plain)]
    for a, b in zip(outs[0].illumination + [outs[0].mask_illumination], outs[1].illumination + [outs[1].mask_illumination]):
        assert a.shape == b.shape == (3, 1, 20, 20)
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    for out in outs:
        sum(x.square().sum() for x in out.illumination).backward()
    # atol on the scale of the largest gradient: the biases of the convs before a BatchNorm have
    # a true gradient of zero, so theirs are rounding noise of that scale in either layout
    scale = max(float(q.grad.abs().max()) for q in plain.parameters())
    for (name, p), q in zip(sie.named_parameters(), plain.parameters()):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-4, atol=1e-5 * scale, msg=name)
    # a default-layout state dict (earlier checkpoints) loads and keeps the channels-last weights
    fresh = SIE(SIEConfig())
    fresh.load_state_dict(plain.state_dict())
    assert all(m.weight.is_contiguous(memory_format=torch.channels_last)
               for m in fresh.modules() if isinstance(m, torch.nn.Conv2d))
    torch.testing.assert_close(fresh(gray).illumination[0], outs[1].illumination[0], rtol=1e-5, atol=1e-6)


def test_mask_illumination_is_last_stage_without_upper_clamp():
    sie = SIE()
    with torch.no_grad():
        # a large bias drives sigmoid -> 1, so Phi_E's sum exceeds 1 on bright pixels
        sie.illumination_net.out_conv.bias.fill_(8.0)
        gray = torch.full((1, 1, 8, 8), 0.6)
        out = sie(gray, stages=1)
    raw = sie.illumination_net(gray)
    assert torch.allclose(out.mask_illumination, raw)
    assert out.mask_illumination.min() > 1.5  # ~0.6 + 1: not clamped at 1
    assert out.illumination[0].max() == 1.0  # the enhancing map is clamped
    out3 = sie(gray)
    manual = sie.illumination_net(out3.inputs[2]).clamp(min=ILLUMINATION_MIN)
    assert torch.allclose(out3.mask_illumination, manual)


def test_stage_recursion_matches_definition():
    sie = SIE()
    gray = torch.rand(1, 1, 12, 12) * 0.3
    out = sie(gray)
    x1 = out.illumination[0]
    r1 = torch.clamp(gray / x1, 0, 1)
    s1 = torch.sigmoid(sie.calibration_net.out_conv(_calibration_features(sie, r1)))
    assert torch.allclose(out.inputs[1], gray + (r1 - s1), atol=1e-6)


def _calibration_features(sie, r):
    net = sie.calibration_net
    f = net.in_conv(r)
    for _ in range(net.blocks):
        f = f + net.block(f)
    return f


def test_inference_mode_is_stage_one():
    sie = SIE().eval()
    gray = torch.rand(2, 1, 10, 14) * 0.3
    with torch.no_grad():
        x = sie.estimate_illumination(gray)
        out = sie(gray)
    assert torch.equal(x, out.illumination[0])
    with torch.no_grad():
        one = sie(gray, stages=1)
    assert len(one.illumination) == 1


def test_enhancement_is_not_detached():
    sie = SIE()
    gray = torch.rand(1, 1, 8, 8) * 0.3
    rgb = gray.repeat(1, 3, 1, 1)
    enhance(rgb, sie(gray).illumination[0]).mean().backward()
    assert sie.illumination_net.out_conv.weight.grad.abs().sum() > 0


def test_enhance_known_values():
    rgb = torch.tensor([0.1, 0.2, 0.6]).view(1, 3, 1, 1)
    x = torch.full((1, 1, 1, 1), 0.5)
    assert torch.allclose(enhance(rgb, x).flatten(), torch.tensor([0.2, 0.4, 1.0]))


def test_to_gray_is_bt601():
    rgb = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]).view(3, 3, 1, 1).permute(1, 0, 2, 3)
    rgb = rgb.reshape(1, 3, 1, 3)  # pure red, green, blue pixels
    assert torch.allclose(to_gray(rgb).flatten(), torch.tensor([0.299, 0.587, 0.114]))


def test_shape_errors():
    with pytest.raises(ValueError, match=r"to_gray: expected an RGB batch"):
        to_gray(torch.rand(1, 1, 4, 4))
    with pytest.raises(ValueError, match=r"SIE: expected a grayscale batch"):
        SIE()(torch.rand(1, 3, 8, 8))
    with pytest.raises(ValueError, match=r"differ in batch or size"):
        enhance(torch.rand(1, 3, 8, 8), torch.rand(1, 1, 8, 9))
    with pytest.raises(ValueError, match=r"illumination \(B, 1, H, W\)"):
        enhance(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 8))
    with pytest.raises(ValueError, match=r"at least 3x3"):
        smoothness_loss(torch.rand(1, 1, 2, 8), torch.rand(1, 1, 2, 8))
    with pytest.raises(ValueError, match=r"stages must be >= 1"):
        SIE()(torch.rand(1, 1, 8, 8), stages=0)


def test_config_validation():
    assert build(SIEConfig, {"smooth_sigma": 5}, "pretrain_sie.sie").smooth_sigma == 5.0
    with pytest.raises(ConfigError, match=r"pretrain_sie.sie.smooth_sigma"):
        build(SIEConfig, {"smooth_sigma": 0}, "pretrain_sie.sie")
    with pytest.raises(ConfigError, match=r"train_frames"):
        build(SIEConfig, {"train_frames": "some"}, "pretrain_sie.sie")
    with pytest.raises(ConfigError, match=r"both are 0"):
        build(SIEConfig, {"fidelity_weight": 0, "smooth_weight": 0}, "pretrain_sie.sie")


# ---------------------------------------------------------------- loss


def test_neighbour_set_is_5x5_minus_centre():
    assert len(NEIGHBOUR_OFFSETS) == 24
    expected = {(dy, dx) for dy in range(-2, 3) for dx in range(-2, 3)} - {(0, 0)}
    assert set(NEIGHBOUR_OFFSETS) == expected


def test_smoothness_known_value_single_bright_pixel():
    # x = one bright pixel at the centre of a 5x5 image, flat guide (weights 1). For every
    # offset d exactly two pairs differ by 1 (centre as i and as i + d), out of
    # (5 - |dy|)(5 - |dx|) pairs: sum = 4*2/20 + 4*2/16 + 4*2/15 + 8*2/12 + 4*2/9 = 329/90.
    x = torch.zeros(1, 1, 5, 5, dtype=torch.float64)
    x[0, 0, 2, 2] = 1.0
    guide = torch.zeros_like(x)
    assert smoothness_loss(x, guide).item() == pytest.approx(329 / 90, rel=1e-12)


def test_smoothness_weight_units():
    # guide: the centre pixel 10 grey levels (of 255) above its flat surround; every pair that
    # differs in x also differs by 10/255 in the guide
    x = torch.zeros(1, 1, 5, 5, dtype=torch.float64)
    x[0, 0, 2, 2] = 1.0
    guide = torch.zeros_like(x)
    guide[0, 0, 2, 2] = 10 / 255
    edge_aware = smoothness_loss(x, guide, sigma=10.0, value_scale=255.0)
    assert edge_aware.item() == pytest.approx(math.exp(-0.5) * 329 / 90, rel=1e-12)
    released = smoothness_loss(x, guide, sigma=10.0, value_scale=1.0)
    assert released.item() == pytest.approx(math.exp(-((10 / 255) ** 2) / 200) * 329 / 90, rel=1e-12)
    assert released.item() > 0.99999 * 329 / 90  # in [0, 1] units sigma = 10 gives weights ~1


def test_smoothness_matches_brute_force():
    x = torch.rand(2, 1, 6, 7, dtype=torch.float64)
    guide = torch.rand(2, 1, 6, 7, dtype=torch.float64)
    sigma, scale = 0.3, 1.0
    total = 0.0
    for dy, dx in NEIGHBOUR_OFFSETS:
        terms = []
        for b in range(2):
            for i in range(6):
                for j in range(7):
                    if 0 <= i + dy < 6 and 0 <= j + dx < 7:
                        w = math.exp(-((guide[b, 0, i, j] - guide[b, 0, i + dy, j + dx]).item() * scale) ** 2 / (2 * sigma**2))
                        terms.append(w * abs((x[b, 0, i, j] - x[b, 0, i + dy, j + dx]).item()))
        total += sum(terms) / len(terms)
    assert smoothness_loss(x, guide, sigma, scale).item() == pytest.approx(total, rel=1e-10)


def test_fidelity_known_value():
    x = torch.full((1, 1, 2, 2), 0.5)
    target = torch.tensor([0.5, 0.5, 0.1, 0.9]).view(1, 1, 2, 2)
    assert fidelity_loss(x, target).item() == pytest.approx((0.16 + 0.16) / 4)
    with pytest.raises(ValueError, match=r"fidelity_loss: illumination"):
        fidelity_loss(x, torch.rand(1, 1, 2, 3))


def test_gradcheck_smoothness():
    x = torch.rand(1, 1, 4, 5, dtype=torch.float64, requires_grad=True)
    guide = torch.rand(1, 1, 4, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, g: smoothness_loss(a, g, sigma=0.5), (x, guide))


def test_gradcheck_fidelity_and_total():
    x = torch.rand(1, 1, 4, 4, dtype=torch.float64, requires_grad=True)
    target = torch.rand(1, 1, 4, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(fidelity_loss, (x, target))

    def total(a, b):
        return sie_loss(SIEOutput([a, a * 0.9], [b, b + 0.1], a), 0.5, 1.0, sigma=0.5)["loss"]

    assert torch.autograd.gradcheck(total, (x, target))


def test_sie_loss_sums_stages():
    x = [torch.rand(1, 1, 6, 6) for _ in range(3)]
    inputs = [torch.rand(1, 1, 6, 6) for _ in range(3)]
    got = sie_loss(SIEOutput(x, inputs, x[-1]), fidelity_weight=0.5, smooth_weight=2.0)
    fid = sum(fidelity_loss(a, b) for a, b in zip(x, inputs))
    smo = sum(smoothness_loss(a, b) for a, b in zip(x, inputs))
    assert torch.allclose(got["fidelity"], fid) and torch.allclose(got["smooth"], smo)
    assert torch.allclose(got["loss"], 0.5 * fid + 2.0 * smo)


def test_optimising_the_loss_brightens_a_dark_image():
    gray = dark_image(size=16)
    dark = gray.mean().item()
    sie = SIE()
    with torch.no_grad():
        before = enhance(gray, sie(gray).illumination[0]).mean().item()
    optimiser = torch.optim.Adam(sie.parameters(), lr=1e-2)
    first = None
    for _ in range(200):
        out = sie(gray)
        loss = sie_loss(out)["loss"]
        first = loss.item() if first is None else first
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        out = sie(gray)
        last = sie_loss(out)["loss"].item()
        after = enhance(gray, out.illumination[0]).mean().item()  # what the joint training sees
        sie.eval()
        after_eval = enhance(gray, sie.estimate_illumination(gray)).mean().item()
    assert last < 0.2 * first
    assert before < 1.7 * dark  # the release's init starts near x = I + 0.5
    assert after > 2.5 * dark  # input ~0.115: enhanced above 0.29
    # BN running statistics lag fast-changing weights, so the inference map is looser
    assert after_eval > 2.0 * dark


# ---------------------------------------------------------------- task


def _triplet_batch(b: int = 2, h: int = 12, w: int = 16) -> dict:
    color = torch.rand(b, 3, 3, h, w) * 0.2
    gray = to_gray(color.flatten(0, 1)).unflatten(0, (b, 3))
    return {"color": color, "gray": gray}


def test_task_protocol():
    task = SIETask(SIEConfig())
    assert set(task.modules()) == {"sie"}
    groups = task.param_groups()
    assert set(groups) == {"G"}
    assert groups["G"][0]["weight_decay"] == 3e-4 and groups["G"][0]["lr"] == 1e-4
    assert sum(p.numel() for p in groups["G"][0]["params"]) == 5073
    out = task.training_step(_triplet_batch(), step=0)
    assert out["G"].requires_grad and out["G"].ndim == 0
    for key in ("fidelity", "smooth", "illumination_mean", "enhanced_mean"):
        assert out[key].ndim == 0 and not out[key].requires_grad
    out["G"].backward()
    assert task.extra_state() == {}
    task.load_extra_state({})
    with pytest.raises(ValueError, match=r"no extra state"):
        task.load_extra_state({"pool": 1})


def test_task_frames_and_gray_fallback():
    batch = _triplet_batch()
    all_frames = SIETask(build(SIEConfig, {"train_frames": "all"}, "s"))
    assert all_frames.training_step(batch, 0)["G"].isfinite()
    color_only = {"color": batch["color"]}
    task = SIETask()
    torch.manual_seed(1)
    a = task.training_step(batch, 0)["G"]
    b = task.training_step(color_only, 0)["G"]
    assert torch.allclose(a, b, atol=1e-6)
    with pytest.raises(KeyError, match=r"neither 'gray' nor 'color'"):
        task.training_step({"K": torch.eye(3)}, 0)


def test_random_crop_same_window():
    a = torch.arange(20.0 * 30).view(1, 1, 20, 30)
    ca, cb = random_crop(10, a, 2 * a.repeat(1, 3, 1, 1))
    assert ca.shape == (1, 1, 10, 10) and cb.shape == (1, 3, 10, 10)
    assert torch.equal(cb, 2 * ca.repeat(1, 3, 1, 1))
    top, left = divmod(int(ca[0, 0, 0, 0].item()), 30)
    assert torch.equal(ca, a[..., top : top + 10, left : left + 10])
    assert random_crop(40, a)[0].shape == (1, 1, 20, 30)
    assert random_crop(0, a)[0] is a
    with pytest.raises(ValueError, match=r"random_crop: images differ in size"):
        random_crop(5, a, torch.rand(1, 1, 20, 31))


def test_task_crop():
    task = SIETask(build(SIEConfig, {"crop_size": 8}, "pretrain_sie.sie"))
    out = task.training_step(_triplet_batch(h=12, w=16), 0)
    assert out["G"].isfinite()


def test_task_validate_restores_mode():
    task = SIETask()
    task.model.train()
    figures = task.validate([_triplet_batch(), _triplet_batch(b=1)])
    assert task.model.training
    assert set(figures) == {"loss", "fidelity", "smooth", "input_mean", "enhanced_mean", "illumination_mean",
                            "active_share"}
    assert all(math.isfinite(v) for v in figures.values())
    assert 0.0 <= figures["active_share"] <= 1.0
    assert figures["enhanced_mean"] > figures["input_mean"]
    with pytest.raises(ValueError, match=r"no validation batches"):
        task.validate([])


def test_batch_statistics_normalises_by_the_batch_and_keeps_the_running_statistics():
    sie = SIE()
    with torch.no_grad():  # running statistics far from any batch's, as after training
        for m in sie.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.fill_(3.0)
                m.running_var.fill_(0.01)
    sie.eval()
    buffers = {k: v.clone() for k, v in sie.state_dict().items()}
    gray = dark_image()
    with torch.no_grad():
        eval_x = sie(gray).illumination[1]
        with batch_statistics(sie):
            x = sie(gray).illumination[1]
        assert all(torch.equal(v, buffers[k]) for k, v in sie.state_dict().items()), "running statistics moved"
        assert not sie.training and all(m.track_running_stats for m in sie.modules()
                                        if isinstance(m, torch.nn.BatchNorm2d)), "mode not restored"
        sie.train()
        train_x = sie(gray).illumination[1]
    assert torch.allclose(x, train_x) and not torch.allclose(x, eval_x)


def test_task_validate_is_the_training_loss_on_the_batch():
    # the SIE's validation loss is its training objective on held-out frames: BatchNorm with
    # the batch's statistics, not the running ones that the three stages share
    task = SIETask()
    with torch.no_grad():
        for m in task.model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.fill_(0.5)
    batch = _triplet_batch()
    before = {k: v.clone() for k, v in task.model.state_dict().items()}
    figures = task.validate([batch])
    assert all(torch.equal(v, before[k]) for k, v in task.model.state_dict().items())
    task.model.train()
    with torch.no_grad():
        train = task.training_step(batch, 0)
    assert figures["loss"] == pytest.approx(float(train["G"]), rel=1e-5)
    assert figures["smooth"] == pytest.approx(float(train["smooth"]), rel=1e-5)


class _NightTriplets(torch.utils.data.Dataset):
    """A few tiny dark triplets in the triplet-dataset layout (one sample: F = 3 frames)."""

    def __len__(self) -> int:
        return 4

    def __getitem__(self, i: int) -> dict:
        color = torch.rand(3, 3, 12, 16, generator=torch.Generator().manual_seed(i)) * 0.2
        return {"color": color, "gray": to_gray(color)}


def test_task_trains_under_the_engine(tmp_path):
    from stages.training import TrainConfig, Trainer, load_weights

    cfg = build(TrainConfig, {"max_steps": 3, "batch_size": 2, "device": "cpu", "ckpt_every": 3, "log_every": 1}, "train")
    task = SIETask(build(SIEConfig, {"lr": 1e-2}, "pretrain_sie.sie"))
    summary = Trainer(task, cfg, tmp_path, _NightTriplets(), _NightTriplets(), logger="none", progress=False).fit()
    assert summary["steps"] == 3 and summary["bad_steps"] == 0
    assert summary["best"]["metric"] == "loss"
    restored = SIE()
    load_weights(summary["best_checkpoint"], {"sie": restored})
    assert torch.equal(restored.illumination_net.out_conv.weight, task.model.illumination_net.out_conv.weight)


def test_init_offset_starts_the_illumination_at_input_plus_offset():
    gray = torch.rand(2, 1, 16, 24) * 0.3
    released = SIE(SIEConfig()).eval()
    near = SIE(SIEConfig(init_offset=0.1)).eval()
    with torch.no_grad():
        assert float((released.estimate_illumination(gray) - gray).mean()) == pytest.approx(0.5, abs=0.05)
        assert float((near.estimate_illumination(gray) - gray).mean()) == pytest.approx(0.1, abs=0.03)


def test_active_share_detects_a_dead_illumination_net():
    # a closed first ReLU everywhere leaves Phi_E(I) = I + const (the seed-1024 failure of
    # docs/findings.md#the-sie); one open channel among three is enough to count
    sie = SIE(SIEConfig(illumination_channels=3))
    net = sie.illumination_net
    gray = torch.rand(2, 1, 16, 24) * 0.3
    with torch.no_grad():
        net.in_conv.weight.fill_(0.01)
        net.in_conv.bias.fill_(-1.0)
        assert float(net.active_share(gray)) == 0.0
        x = sie.estimate_illumination(gray)
        assert torch.allclose(x - gray, (x - gray).flatten()[0].expand_as(x), atol=1e-6)
        net.in_conv.bias[1] = 1.0
        assert float(net.active_share(gray)) == 1.0
        # a bright and a dark frame (uniform): channel 1 opens where 9 taps * 0.01 * I > 0.0035,
        # on every pixel of the bright one (corners too: 4 taps, 0.008) and none of the dark one
        flat = torch.cat([torch.full((1, 1, 16, 24), 0.2), torch.full((1, 1, 16, 24), 0.02)])
        net.in_conv.bias[1] = -0.0035
        assert float(net.active_share(flat)) == 0.5

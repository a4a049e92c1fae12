"""Tests of stages/enhance/denoiser.py: pixel-shuffle downsampling, the blind-spot network,
self-supervised training (its task: stages/methods/auxiliary/denoiser.py), inference and
weight files."""
import math

import pytest
import torch

from stages.config import ConfigError, build
from stages.enhance.denoiser import (
    BlindSpotDenoiser,
    CentreMaskedConv2d,
    DenoiserConfig,
    denoise,
    denoise_with_config,
    load_weights,
    noise_sigma,
    pixel_shuffle_down,
    pixel_shuffle_up,
    self_supervised_loss,
)
from stages.methods.auxiliary.denoiser import DenoiserTask


def clean_image(batch: int = 1, size: int = 24) -> torch.Tensor:
    """Piecewise-smooth RGB test scene: a step, a disc and ramps, in [0, 1]."""
    yy, xx = torch.meshgrid(torch.linspace(0, 1, size), torch.linspace(0, 1, size), indexing="ij")
    r = 0.2 + 0.5 * (xx > 0.4) + 0.2 * yy
    g = 0.3 + 0.4 * ((xx - 0.5) ** 2 + (yy - 0.5) ** 2 < 0.1)
    b = 0.1 + 0.6 * xx * yy
    return torch.stack([r, g, b])[None].clamp(0, 1).repeat(batch, 1, 1, 1)


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    return 10 * math.log10(1.0 / float(((a - b) ** 2).mean()))


# ---------------------------------------------------------------- pixel shuffle


def test_pd_layout_known_values():
    x = torch.arange(16.0).view(1, 1, 4, 4)
    mosaic = pixel_shuffle_down(x, 2)
    # block (a, b) holds pixels (a + 2i, b + 2j)
    expected = torch.tensor(
        [[0.0, 2.0, 1.0, 3.0], [8.0, 10.0, 9.0, 11.0], [4.0, 6.0, 5.0, 7.0], [12.0, 14.0, 13.0, 15.0]]
    ).view(1, 1, 4, 4)
    assert torch.equal(mosaic, expected)


@pytest.mark.parametrize("stride", [1, 2, 3, 5])
@pytest.mark.parametrize("size", [(10, 10), (7, 11), (13, 6)])
def test_pd_round_trip_is_exact(stride, size):
    x = torch.rand(2, 3, *size)
    mosaic = pixel_shuffle_down(x, stride)
    assert mosaic.shape[-2] % stride == 0 and mosaic.shape[-1] % stride == 0
    assert mosaic.shape[-2] - size[0] < stride and mosaic.shape[-1] - size[1] < stride
    assert torch.equal(pixel_shuffle_up(mosaic, stride, size), x)


def test_pd_pads_with_zeros():
    x = torch.ones(1, 1, 3, 3)
    mosaic = pixel_shuffle_down(x, 2)
    assert mosaic.shape == (1, 1, 4, 4)
    assert mosaic.sum() == 9  # the 7 padded pixels are zero, never copies


def test_pd_errors():
    with pytest.raises(ValueError, match=r"stride must be >= 1"):
        pixel_shuffle_down(torch.rand(1, 1, 4, 4), 0)
    with pytest.raises(ValueError, match=r"does not come from a 4x4 image at stride 3"):
        pixel_shuffle_up(torch.rand(1, 1, 4, 4), 3, (4, 4))
    with pytest.raises(ValueError, match=r"expected \(B, C, H, W\)"):
        pixel_shuffle_down(torch.rand(4, 4), 2)


# ---------------------------------------------------------------- blind spot


def _model(width: int = 8, blocks: int = 2) -> BlindSpotDenoiser:
    return BlindSpotDenoiser(DenoiserConfig(width=width, num_blocks=blocks)).double()


@pytest.mark.parametrize("stride", [1, 2, 5])
@pytest.mark.parametrize("pixel", [(7, 9), (0, 0), (18, 21)])
def test_output_at_p_ignores_input_at_p(stride, pixel):
    model = _model()
    x = torch.rand(1, 3, 19, 22, dtype=torch.float64)
    y = x.clone()
    py, px = pixel
    y[..., py, px] += 1.0
    with torch.no_grad():
        a, b = model(x, stride), model(y, stride)
    change = (a - b).abs()
    assert change[..., py, px].max() < 1e-12
    assert change.max() > 1e-6  # the perturbation does reach other pixels


def test_every_pixel_is_blind_by_gradient():
    model = _model(width=4, blocks=1)
    for stride in (1, 2, 3):
        x = torch.rand(1, 3, 7, 8, dtype=torch.float64, requires_grad=True)
        out = model(x, stride)
        for py in range(7):
            for px in range(8):
                (grad,) = torch.autograd.grad(out[..., py, px].sum(), x, retain_graph=True)
                assert grad[..., py, px].abs().max() == 0, (stride, py, px)


def test_blind_spot_test_can_fail_without_the_mask():
    model = _model()
    for m in model.modules():
        if isinstance(m, CentreMaskedConv2d):
            m.mask.fill_(1.0)
    x = torch.rand(1, 3, 12, 12, dtype=torch.float64)
    y = x.clone()
    y[..., 5, 6] += 1.0
    with torch.no_grad():
        assert (model(x, 1) - model(y, 1))[..., 5, 6].abs().max() > 1e-6


def test_masked_conv_errors_and_state():
    with pytest.raises(ValueError, match=r"kernel_size must be odd"):
        CentreMaskedConv2d(2, 2, 4)
    conv = CentreMaskedConv2d(2, 3, 3)
    assert set(conv.state_dict()) == {"weight", "bias"}


# ---------------------------------------------------------------- training and inference


def test_short_training_reduces_noise():
    clean = clean_image(batch=2, size=24)
    sigma = 0.08
    task = DenoiserTask(DenoiserConfig(width=16, num_blocks=1, train_stride=2, lr=3e-3))
    optimiser = torch.optim.Adam(task.param_groups()["G"])
    losses = []
    for step in range(300):
        noisy = clean + sigma * torch.randn_like(clean)
        out = task.training_step({"color": noisy[:, None]}, step)
        optimiser.zero_grad()
        out["G"].backward()
        optimiser.step()
        losses.append(out["l1"].item())
    test_noisy = clean[:1] + sigma * torch.randn_like(clean[:1])
    denoised = denoise(task.model, test_noisy, stride=2)
    before, after = psnr(test_noisy.clamp(0, 1), clean[:1]), psnr(denoised, clean[:1])
    assert sum(losses[-20:]) / 20 < 0.5 * sum(losses[:20]) / 20
    assert after > before + 3.0  # ~22.4 dB noisy
    figures = task.validate([{"color": test_noisy[:, None]}])
    assert figures["sigma_ratio"] < 0.7


def test_denoise_shapes_range_and_refinement():
    model = BlindSpotDenoiser(DenoiserConfig(width=4, num_blocks=1))
    rgb = torch.rand(2, 3, 11, 13)
    out = denoise(model, rgb)
    assert out.shape == rgb.shape and out.min() >= 0 and out.max() <= 1
    refined_a = denoise(model, rgb, refine_steps=2, generator=torch.Generator().manual_seed(3))
    refined_b = denoise(model, rgb, refine_steps=2, generator=torch.Generator().manual_seed(3))
    assert torch.equal(refined_a, refined_b) and refined_a.shape == rgb.shape
    # with no pixel put back, one R3 pass is the BSN without PD on the PD-2 estimate
    with torch.no_grad():
        manual = model(model(rgb, 2), 1).clamp(0, 1)
    assert torch.allclose(denoise(model, rgb, refine_steps=1, refine_prob=0.0), manual)
    cfg = DenoiserConfig(width=4, num_blocks=1, test_stride=3)
    assert torch.equal(denoise_with_config(model, rgb, cfg), denoise(model, rgb, stride=3))
    with pytest.raises(ValueError, match=r"refine_prob in \[0, 1\]"):
        denoise(model, rgb, refine_prob=1.5)


def test_self_supervised_loss_known_value():
    model = BlindSpotDenoiser(DenoiserConfig(width=4, num_blocks=1))
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()
    noisy = torch.full((1, 3, 6, 6), 0.7)
    # all-zero weights: the output is the centring offset 0.5 everywhere
    assert self_supervised_loss(model, noisy, 2).item() == pytest.approx(0.2)


def test_noise_sigma():
    flat = torch.full((1, 3, 32, 32), 0.4)
    assert noise_sigma(flat).item() == pytest.approx(0.0, abs=1e-7)
    noise = torch.randn(1, 1, 64, 64)
    low, high = noise_sigma(0.5 + 0.01 * noise), noise_sigma(0.5 + 0.02 * noise)
    assert high.item() == pytest.approx(2 * low.item(), rel=1e-4)
    assert noise_sigma(torch.rand(3, 3, 16, 16)).shape == (3,)
    with pytest.raises(ValueError, match=r"1 or 3 channels"):
        noise_sigma(torch.rand(1, 2, 8, 8))


def test_task_protocol_and_crop():
    cfg = build(DenoiserConfig, {"width": 4, "num_blocks": 1, "crop_size": 10}, "train_denoiser.denoiser")
    task = DenoiserTask(cfg)
    assert set(task.modules()) == {"denoiser"}
    assert set(task.param_groups()) == {"G"}
    out = task.training_step({"color": torch.rand(2, 3, 3, 20, 30)}, 0)
    assert out["G"].requires_grad and not out["l1"].requires_grad
    assert task.extra_state() == {}
    with pytest.raises(ValueError, match=r"no extra state"):
        task.load_extra_state({"x": 1})
    with pytest.raises(KeyError, match=r"no 'color'"):
        task.training_step({"gray": torch.rand(1, 3, 1, 8, 8)}, 0)
    with pytest.raises(ValueError, match=r"no validation batches"):
        task.validate([])
    with pytest.raises(ConfigError, match=r"train_denoiser.denoiser.refine_prob"):
        build(DenoiserConfig, {"refine_prob": 2}, "train_denoiser.denoiser")


# ---------------------------------------------------------------- weight files


def test_weight_file_round_trip_and_wrappers(tmp_path):
    cfg = DenoiserConfig(width=4, num_blocks=1)
    source = BlindSpotDenoiser(cfg)
    x = torch.rand(1, 3, 9, 9)
    expected = source(x, 2)
    sd = source.state_dict()
    layouts = {
        "plain.pt": (sd, ""),
        "wrapped.pt": ({"state_dict": sd, "epoch": 3}, ""),
        "engine.pt": ({"modules": {"denoiser": sd}, "step": 10}, ""),
        "dp.pt": ({f"module.{k}": v for k, v in sd.items()}, ""),
        "nested.pt": ({"ckpt": {"nets": sd}, "other": {"a": torch.zeros(1)}}, "ckpt.nets"),
    }
    for name, (obj, key) in layouts.items():
        torch.save(obj, tmp_path / name)
        target = BlindSpotDenoiser(cfg)
        load_weights(target, tmp_path / name, key)
        assert torch.equal(target(x, 2), expected), name
    task = DenoiserTask(DenoiserConfig(width=4, num_blocks=1, init_weights=str(tmp_path / "engine.pt")))
    assert torch.equal(task.model(x, 2), expected)


def test_weight_file_errors(tmp_path):
    model = BlindSpotDenoiser(DenoiserConfig(width=4, num_blocks=1))
    with pytest.raises(FileNotFoundError, match=r"weight file not found: .*absent.pt"):
        load_weights(model, tmp_path / "absent.pt")
    (tmp_path / "garbage.pt").write_text("not a checkpoint")
    with pytest.raises(ValueError, match=r"corrupt or unreadable checkpoint .*garbage.pt"):
        load_weights(model, tmp_path / "garbage.pt")
    torch.save({"cfg": DenoiserConfig()}, tmp_path / "pickled.pt")  # needs full unpickling
    with pytest.raises(ValueError, match=r"pickled.pt: refused for safety"):
        load_weights(model, tmp_path / "pickled.pt")
    torch.save({"conv.weight": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match=r"other.pt: weights do not fit BlindSpotDenoiser: missing \['bsn"):
        load_weights(model, tmp_path / "other.pt")
    torch.save(BlindSpotDenoiser(DenoiserConfig(width=8, num_blocks=1)).state_dict(), tmp_path / "wide.pt")
    with pytest.raises(ValueError, match=r"wide.pt: shape mismatch .*bsn.head.0.weight: file \(8, 3, 1, 1\) vs model \(4, 3, 1, 1\)"):
        load_weights(model, tmp_path / "wide.pt")
    torch.save({"epoch": 1, "opt": {"lr": 0.1}}, tmp_path / "nosd.pt")
    with pytest.raises(ValueError, match=r"nosd.pt: not a plain state dict .*\['epoch', 'opt'\]"):
        load_weights(model, tmp_path / "nosd.pt")
    with pytest.raises(ValueError, match=r"nosd.pt: no entry 'opt.sd' \(missing 'sd'; found \['lr'\]\)"):
        load_weights(model, tmp_path / "nosd.pt", key="opt.sd")
    torch.save([torch.zeros(1)], tmp_path / "list.pt")
    with pytest.raises(ValueError, match=r"list.pt: expected a state dict"):
        load_weights(model, tmp_path / "list.pt")


class _NightFrames(torch.utils.data.Dataset):
    def __len__(self) -> int:
        return 4

    def __getitem__(self, i: int) -> dict:
        return {"color": torch.rand(3, 3, 15, 20, generator=torch.Generator().manual_seed(i))}


def test_task_trains_under_the_engine(tmp_path):
    from stages.training import TrainConfig, Trainer

    cfg = build(TrainConfig, {"max_steps": 3, "batch_size": 2, "device": "cpu", "ckpt_every": 3, "log_every": 1}, "train")
    task = DenoiserTask(DenoiserConfig(width=4, num_blocks=1))
    summary = Trainer(task, cfg, tmp_path, _NightFrames(), _NightFrames(), logger="none", progress=False).fit()
    assert summary["steps"] == 3 and summary["bad_steps"] == 0
    assert set(summary["val_metrics"]) == {"l1", "sigma_in", "sigma_out", "sigma_ratio"}
    # the engine's checkpoint is a weight file load_weights understands ({"modules": {...}})
    restored = BlindSpotDenoiser(DenoiserConfig(width=4, num_blocks=1))
    load_weights(restored, summary["last_checkpoint"], key="modules.denoiser")
    assert torch.equal(restored.bsn.head[0].weight, task.model.bsn.head[0].weight)

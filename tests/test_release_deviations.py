"""The known deviations from the STEPS release, and the paper profiles' values against the
release's configs (docs/release_configs.md, docs/method.md sections 3-4), pinned so that a later
change cannot drift silently: each failure names the line of docs/release_configs.md it breaks."""
from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from stages.enhance.masks import bridge_bounds, bridge_mask
from stages.enhance.sie import SIE, SIEConfig, sie_loss, smoothness_loss
from stages.tooling.pipeline import load_stage_config
from stages.tooling.profiles import render

ROOT = Path(__file__).resolve().parent.parent


# ----------------------------------------------------------------------------- M_uc


def test_muc_band_is_closed_where_the_release_gives_zero():
    """docs/method.md section 3: the release's la < x < lb is strict (weight 0 at la and lb);
    ours is 1 there, and continuous."""
    x = torch.full((1, 1, 8, 8), 0.5)
    x[0, 0, 0, 0], x[0, 0, 7, 7] = 0.1, 1.5  # min, max; the median stays 0.5
    la, lb = bridge_bounds(x, 0.1, 0.9, 0.92)
    assert la.item() == pytest.approx(0.14) and lb.item() == pytest.approx(0.92)  # 1.5 - 0.9 * 1.0 < floor
    x[0, 0, 3, 3], x[0, 0, 4, 4] = la.item(), lb.item()
    assert torch.equal(torch.cat(bridge_bounds(x, 0.1, 0.9, 0.92)), torch.cat([la, lb]))
    m = bridge_mask(x, 0.1, 0.9, 5.0, 5.0, 0.92)
    assert m[0, 0, 3, 3].item() == 1.0 and m[0, 0, 4, 4].item() == 1.0
    x[0, 0, 3, 3], x[0, 0, 4, 4] = la.item() - 1e-4, lb.item() + 1e-4
    m = bridge_mask(x, 0.1, 0.9, 5.0, 5.0, 0.92)
    assert m[0, 0, 3, 3].item() > 0.99 and m[0, 0, 4, 4].item() > 0.99  # no jump next to the band


def test_muc_upper_branch_uses_lb_and_the_release_floor():
    """docs/method.md section 3: (x - lb) in the upper branch (the paper writes x - a), lb >= 0.92."""
    x = torch.tensor([0.2, 0.5, 0.6, 0.7, 1.9]).view(1, 1, 1, 5)
    la, lb = bridge_bounds(x, 0.1, 0.9, 0.92)
    assert lb.item() == pytest.approx(max(1.9 - 0.9 * (1.9 - 0.6), 0.92))
    m = bridge_mask(x, 0.1, 0.9, 5.0, 5.0, 0.92)
    assert m[0, 0, 0, 4].item() == pytest.approx(1 / (1 + 25 * (1.9 - lb.item()) ** 2))


# ----------------------------------------------------------------------------- SIE smoothness


def test_sie_smoothness_weights_come_from_the_stage_input():
    """docs/method.md section 4: weights from each stage's input in [0, 1] (value_scale 1), not
    from the release's YCbCr conversion of a 1-channel image; sigma 10 makes every weight lie in
    [exp(-1/200), 1], so the term is an unweighted 24-neighbour TV to within 0.5 %."""
    torch.manual_seed(0)
    sie = SIE(SIEConfig(calibration_channels=4)).eval()
    gray = torch.rand(2, 1, 16, 16)
    out = sie(gray)
    total = sum(smoothness_loss(x, i, 10.0, 1.0) for x, i in zip(out.illumination, out.inputs))
    assert torch.allclose(sie_loss(out)["smooth"], total)
    for t, (x, stage_input) in enumerate(zip(out.illumination, out.inputs)):
        weighted = smoothness_loss(x, stage_input, 10.0, 1.0)
        unweighted = smoothness_loss(x, torch.zeros_like(stage_input), 10.0, 1.0)  # every weight exactly 1
        # stage 1's input is the image in [0, 1]; later inputs I + (r - s) span a little more
        spread = 1.0 if t == 0 else float((stage_input.max() - stage_input.min()).detach())
        assert math.exp(-spread**2 / 200) * unweighted <= weighted <= unweighted
    assert math.exp(-1 / 200) > 0.995
    # edge-aware on 8-bit units (the ablation), the guide decides: a flat-but-one-edge guide keeps
    # almost every pair, the noisy stage input almost none
    edge = torch.zeros(2, 1, 16, 16)
    edge[..., 8:] = 1.0
    x = out.illumination[0]
    assert smoothness_loss(x, edge, 10.0, 255.0) > 10 * smoothness_loss(x, out.inputs[0], 10.0, 255.0)


# ----------------------------------------------------------------------------- paper profiles


def _cfg(profile: str, variant: str):
    return load_stage_config("train_night", render(profile), variant=variant)


def test_paper_robotcar_is_the_release_robotcar_config():
    """docs/release_configs.md, RobotCar table."""
    steps = _cfg("paper_robotcar", "steps")
    assert (steps.data.width, steps.data.height) == (576, 320)
    assert steps.engine.batch_size == 4 and steps.engine.num_workers == 4
    assert steps.unit == "epochs" and steps.engine.max_steps == 30 and steps.engine.step_at == (15,)
    assert steps.engine.lr == 1e-4 and steps.engine.gamma == 0.5 and steps.engine.seed == 1024
    assert steps.model.encoder_layers == 50 and steps.model.pose_layers == 18 and steps.model.num_scales == 5
    assert steps.loss.sie_weight == 0.1 and steps.loss.gan_weight == 4e-4 and steps.loss.smoothness == 1e-3
    assert (steps.loss.mask_a, steps.loss.mask_b, steps.loss.mask_p, steps.loss.mask_q) == (0.05, 0.1, 5.0, 5.0)
    assert steps.loss.mask_lb_floor == 0.92 and steps.loss.static_quantile == 0.1
    assert steps.loss.photometric_resolution == "full"  # every scale upsampled, as released
    assert steps.sie.lr == 1e-4 and steps.sie.weight_decay == 3e-4 and steps.sie.train_frames == "target"
    # the paper's choice: M_uc on (the release's use_illu_mask False is mask: none)
    assert steps.mask == "muc"
    for variant in ("rnw", "steps", "steps_nomask", "steps_mh", "steps_separate", "steps_denoise"):
        cfg = _cfg("paper_robotcar", variant)
        assert not cfg.loss.static_mask, f"{variant}: use_static_mask False in the release's RobotCar config"
        assert cfg.input_enhancement == "none", f"{variant}: use_equ False in the release's RobotCar config"


def test_paper_nuscenes_is_the_release_nuscenes_config():
    """docs/release_configs.md, nuScenes table."""
    steps = _cfg("paper_nuscenes", "steps")
    assert (steps.data.width, steps.data.height) == (768, 384) and steps.engine.batch_size == 1
    assert steps.loss.sie_weight == 0.15
    assert (steps.loss.mask_a, steps.loss.mask_b, steps.loss.mask_p, steps.loss.mask_q) == (0.1, 0.9, 5.0, 5.0)
    assert steps.mask == "muc" and steps.loss.static_mask and steps.loss.static_quantile == 0.2
    assert steps.input_enhancement == "none"  # choice: no MCIE after the SIE (trained and tested on I')
    assert steps.sie.train_frames == "target"
    # the released grayscale Phi_E is one channel wide; the default profile's is 3 (SCI's width,
    # docs/findings.md#the-sie), which the paper profiles must not inherit
    assert steps.sie.illumination_channels == 1 and _cfg("paper_robotcar", "steps").sie.illumination_channels == 1
    assert _cfg("default", "steps").sie.illumination_channels == 3
    for variant in ("md2", "rnw", "steps", "steps_separate"):
        assert _cfg("paper_nuscenes", variant).loss.photometric_resolution == "full", variant
    rnw = _cfg("paper_nuscenes", "rnw")
    assert rnw.input_enhancement == "mcie" and rnw.enhancement.mcie_clip_ratio == 0.004 and rnw.loss.static_mask
    carla = render("paper_carla_epe")
    assert carla["evaluate"]["cap_m"] == 40.0
    assert _cfg("paper_carla_epe", "steps") == steps  # the nuScenes values


def test_default_profile_deviates_to_a_per_scale_photometric_loss_and_says_so():
    """docs/method.md section 4: the default profile (not the paper profiles) computes scale s
    on frames downsampled to the disparity's size, with SfMLearner's intrinsics."""
    for variant in ("md2", "rnw", "steps"):
        assert _cfg("default", variant).loss.photometric_resolution == "per_scale_sfm", variant
    method = (ROOT / "docs" / "method.md").read_text()
    assert "photometric_resolution" in method and "per_scale_sfm" in method

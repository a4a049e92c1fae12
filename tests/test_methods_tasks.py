"""The method layer: the multi-scale photometric objective (known values, masks), and the
MD2 / HE / RNW / STEPS tasks (finite losses, where gradients go, frozen modules, errors)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from stages.depth.geometry import pose_from_axis_angle
from stages.depth.nets import DepthNet, PoseNet
from stages.evaluation.metrics import EvaluationError
from stages.methods.depth import sie_front
from stages.methods.factory import build_task
from stages.methods.depth.md2 import (Monodepth2Task, multiscale_photometric_loss, pose_pairs,
                                       poses_from_output)
from stages.methods.depth.rnw import RNWTask
from stages.methods.depth.steps import STEPSTask
from stages.training import CheckpointError, Trainer
from test_methods_config import H, W, TinyTriplets, batch, tiny_cfg


def _prior(cfg) -> DepthNet:
    torch.manual_seed(5)
    return DepthNet(18, 0.125, 2).eval()


def _task(method: str, **overrides):
    cfg = tiny_cfg(method=method, **overrides)
    if method == "md2":
        task = Monodepth2Task(cfg)
    elif method == "rnw":
        task = RNWTask(cfg, day_prior=_prior(cfg))
    else:
        task = STEPSTask(cfg, day_prior=_prior(cfg))
    frozen = task.frozen_modules()
    for name, m in task.modules().items():
        if name in frozen:
            m.requires_grad_(False).eval()
        else:
            m.train()
    task.bind(task.modules())
    return task


def _has_grad(module: torch.nn.Module) -> bool:
    return any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())


# ----------------------------------------------------------------------------- objective


def test_pose_pairs_match_posenet_pose():
    net = PoseNet(18, 0.125).eval()
    tgt, prev, nxt = torch.rand(3, 2, 3, 64, 64).unbind(0)
    aa, tr = net(pose_pairs(tgt, [prev, nxt], [-1, 1]))
    batched = poses_from_output(aa, tr, [-1, 1])
    assert torch.allclose(batched[0], net.pose(tgt, prev, -1), atol=1e-6)
    assert torch.allclose(batched[1], net.pose(tgt, nxt, 1), atol=1e-6)
    with pytest.raises(ValueError, match="non-zero frame id"):
        pose_pairs(tgt, [prev], [0])


def _identity_setup(scales: int = 2):
    target = torch.rand(1, 3, 32, 32)
    K = torch.tensor([[[20.0, 0, 15.5], [0, 20.0, 15.5], [0, 0, 1]]])
    disps = [torch.full((1, 1, 32 // 2**s, 32 // 2**s), 0.3) for s in range(scales)]
    eye = torch.eye(4)[None]
    return target, K, disps, eye


def test_identity_warp_gives_the_robust_l1_floor():
    # source = target, identity pose: SSIM term 0, robust L1 sqrt(0 + 1e-6) = 1e-3 per pixel,
    # so pe = 0.15e-3 everywhere; constant disparity: smoothness 0
    target, K, disps, eye = _identity_setup()
    for automask in (False, True):
        out = multiscale_photometric_loss(target, [target.clone(), target.clone()], disps, [eye, eye], K,
                                          automask=automask)
        assert out["photometric"] == pytest.approx(0.15e-3, rel=1e-3)
        assert out["smoothness"] == pytest.approx(0.0, abs=1e-9)
        assert out["automask"] == pytest.approx(1.0)  # the warped source wins the 1e-5-offset tie


def test_pixel_weight_multiplies_every_term():
    target, K, disps, eye = _identity_setup()
    sources = [torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 32)]
    T = pose_from_axis_angle(torch.tensor([[0.0, 0.02, 0.0]]), torch.tensor([[0.05, 0.0, 0.1]]))
    base = multiscale_photometric_loss(target, sources, disps, [T, eye], K)
    half = multiscale_photometric_loss(target, sources, disps, [T, eye], K,
                                       pixel_weight=torch.full((1, 1, 32, 32), 0.5))
    zero = multiscale_photometric_loss(target, sources, disps, [T, eye], K,
                                       pixel_weight=torch.zeros(1, 1, 32, 32))
    assert float(base["photometric"]) > 0.05
    # min(c a, c b) = c min(a, b): the mean is not renormalised
    assert float(half["photometric"]) == pytest.approx(0.5 * float(base["photometric"]), rel=1e-5)
    assert float(zero["photometric"]) == 0.0
    assert float(zero["loss"]) == pytest.approx(float(zero["smoothness"]))


def test_smoothness_is_weighted_by_scale():
    target, K, _, eye = _identity_setup()
    ramp = torch.linspace(0.1, 0.9, 32).view(1, 1, 1, 32).expand(1, 1, 32, 32).contiguous()
    disps = [ramp, torch.nn.functional.interpolate(ramp, size=(16, 16), mode="area")]
    out = multiscale_photometric_loss(target, [target.clone()], disps, [eye], K, smoothness=1.0)
    from stages.depth.losses import edge_aware_smoothness
    small = torch.nn.functional.interpolate(target, size=(16, 16), mode="area")
    expected = (edge_aware_smoothness(disps[0], target) + 0.5 * edge_aware_smoothness(disps[1], small)) / 2
    assert float(out["smoothness"]) == pytest.approx(float(expected), rel=1e-5)


def test_second_order_smoothness_option():
    target, K, _, eye = _identity_setup()
    ramp = torch.linspace(0.1, 0.9, 32).view(1, 1, 1, 32).expand(1, 1, 32, 32).contiguous()
    disps = [ramp, torch.nn.functional.interpolate(ramp, size=(16, 16), mode="area")]
    first = multiscale_photometric_loss(target, [target.clone()], disps, [eye], K, smoothness=1.0)
    second = multiscale_photometric_loss(target, [target.clone()], disps, [eye], K, smoothness=1.0,
                                         smoothness_order=2)
    assert float(first["smoothness"]) > 1e-3
    assert float(second["smoothness"]) == pytest.approx(0.0, abs=1e-6)  # a ramp is a plane
    assert float(second["photometric"]) == float(first["photometric"])
    with pytest.raises(ValueError, match="smoothness_order"):
        multiscale_photometric_loss(target, [target.clone()], disps, [eye], K, smoothness_order=3)


@pytest.mark.parametrize("resolution", ["full", "per_scale_sfm"])
def test_out_of_view_terms_lose_the_minimum(resolution):
    from stages.methods.depth.md2 import OUT_OF_VIEW_ERROR

    torch.manual_seed(0)
    target, K, disps, eye = _identity_setup()
    K = K[:, None].expand(1, 2, 3, 3).clone()
    K[:, 1, :2] /= 2
    # source 0 is shifted 4 m sideways at a depth of ~1/0.3: most of it lands outside the image;
    # source 1 is the target itself (identity pose), in view everywhere
    far = pose_from_axis_angle(torch.zeros(1, 3), torch.tensor([[4.0, 0.0, 0.0]]))
    noise = torch.rand(1, 3, 32, 32)
    kwargs = dict(automask=False, smoothness=0.0, resolution=resolution)
    keep = multiscale_photometric_loss(target, [noise], disps, [far], K, **kwargs)
    masked = multiscale_photometric_loss(target, [noise], disps, [far], K, mask_out_of_view=True, **kwargs)
    # one source, every pixel out of view and no identity term: every pixel costs the constant
    assert float(masked["photometric"]) == pytest.approx(OUT_OF_VIEW_ERROR)
    assert float(keep["photometric"]) < 1.0
    # with an in-view second source, the masked loss is that source's alone
    both = multiscale_photometric_loss(target, [noise, target.clone()], disps, [far, eye], K,
                                       mask_out_of_view=True, **kwargs)
    alone = multiscale_photometric_loss(target, [target.clone()], disps, [eye], K, **kwargs)
    assert float(both["photometric"]) == pytest.approx(float(alone["photometric"]), rel=1e-6)
    # in view everywhere (identity pose): the option changes nothing
    same = [multiscale_photometric_loss(target, [noise], disps, [eye], K, mask_out_of_view=m, **kwargs)
            for m in (False, True)]
    assert float(same[0]["photometric"]) == float(same[1]["photometric"])


def test_photometric_loss_gradcheck():
    torch.manual_seed(0)
    target = torch.rand(1, 3, 8, 8, dtype=torch.float64)
    source = torch.rand(1, 3, 8, 8, dtype=torch.float64)
    K = torch.tensor([[[6.0, 0, 3.5], [0, 6.0, 3.5], [0, 0, 1]]], dtype=torch.float64)
    T = pose_from_axis_angle(torch.tensor([[0.0, 0.01, 0.0]], dtype=torch.float64),
                             torch.tensor([[0.02, 0.0, 0.05]], dtype=torch.float64))
    disp = (0.2 + 0.3 * torch.rand(1, 1, 8, 8, dtype=torch.float64)).requires_grad_(True)

    def fn(d):
        return multiscale_photometric_loss(target, [source], [d], [T], K, automask=False)["loss"]

    assert torch.autograd.gradcheck(fn, (disp,), eps=1e-6, atol=1e-4)


def _per_scale_setup():
    from stages.datasets.schema import scale_intrinsics

    torch.manual_seed(3)
    target, sources = torch.rand(2, 3, 32, 48), [torch.rand(2, 3, 32, 48), torch.rand(2, 3, 32, 48)]
    K0 = np.array([[30.0, 0, 23.5], [0, 30.0, 15.5], [0, 0, 1]])
    K = torch.tensor(np.stack([scale_intrinsics(K0, 0.5 ** s, 0.5 ** s) for s in range(3)]),
                     dtype=torch.float32)[None].expand(2, 3, 3, 3)
    disps = [0.1 + 0.4 * torch.rand(2, 1, 32 >> s, 48 >> s) for s in range(3)]
    poses = [pose_from_axis_angle(torch.tensor([[0.0, 0.02, 0.0]] * 2), torch.tensor([[0.05, 0.0, 0.1]] * 2)),
             pose_from_axis_angle(torch.tensor([[0.01, -0.02, 0.0]] * 2), torch.tensor([[-0.05, 0.0, -0.1]] * 2))]
    weight = torch.rand(2, 1, 32, 48)
    static = (torch.rand(2, 2, 32, 48) > 0.3).float()
    return target, sources, disps, poses, K, weight, static


def _one_scale_losses(target, sources, disps, poses, down_of, K_of, weight=None, static=None):
    """The full-resolution objective of each scale on its own: frames, weight and static mask
    resampled by ``down_of(s, disp)`` (a ``down(x, mask=False)``), intrinsics ``K_of(s)``,
    smoothness 1e-3 / 2^s. The reference the per-scale modes are tested against."""
    out = []
    for s, disp in enumerate(disps):
        down = down_of(s, disp)
        out.append(multiscale_photometric_loss(
            down(target), [down(x) for x in sources], [disp], poses, K_of(s), smoothness=1e-3 / 2 ** s,
            pixel_weight=None if weight is None else down(weight),
            identity_mask=None if static is None else down(static, True)))
    return out


def _area(s, disp):
    size = disp.shape[-2:]

    def down(x, mask=False):
        return x if x.shape[-2:] == size else F.interpolate(x, size=size, mode="nearest" if mask else "area")
    return down


def _stride_grid(s, disp):
    from stages.depth.geometry import stride_grid_downsample

    return lambda x, mask=False: stride_grid_downsample(x, 2 ** s, "nearest" if mask else "box")


def test_per_scale_resolution_is_the_full_loss_of_each_downsampled_scale():
    # per_scale at scale s is the full-resolution objective of the frames area-downsampled to
    # disps[s], with that scale's K, the weight area- and the static mask nearest-downsampled
    target, sources, disps, poses, K, weight, static = _per_scale_setup()
    out = multiscale_photometric_loss(target, sources, disps, poses, K, pixel_weight=weight,
                                      identity_mask=static, resolution="per_scale")
    ones = _one_scale_losses(target, sources, disps, poses, _area, lambda s: K[:, s], weight, static)
    photo = [float(one["photometric"]) for one in ones]
    smooth = [float(one["smoothness"]) for one in ones]
    assert float(out["automask"]) == pytest.approx(float(ones[0]["automask"]), abs=1e-6)
    assert float(out["photometric"]) == pytest.approx(np.mean(photo), rel=1e-5)
    assert float(out["smoothness"]) == pytest.approx(np.mean(smooth), rel=1e-5)
    full = multiscale_photometric_loss(target, sources, disps, poses, K, pixel_weight=weight, identity_mask=static)
    assert float(full["photometric"]) != pytest.approx(float(out["photometric"]), rel=1e-3)
    # one scale at full size: the two resolutions are the same computation
    same = [multiscale_photometric_loss(target, sources, disps[:1], poses, K, resolution=r)["loss"]
            for r in ("full", "per_scale")]
    assert float(same[0]) == pytest.approx(float(same[1]), rel=1e-6)


def test_per_scale_grid_resolution_is_the_full_loss_on_the_stride_grid():
    # per_scale_grid at scale s is the full-resolution objective of the frames box-filtered onto
    # the stride grid (coarse pixel u over full pixel 2^s u), with K0 scaled to that grid
    from stages.depth.geometry import stride_grid_intrinsics

    target, sources, disps, poses, K, weight, static = _per_scale_setup()
    out = multiscale_photometric_loss(target, sources, disps, poses, K, pixel_weight=weight,
                                      identity_mask=static, resolution="per_scale_grid")
    ones = _one_scale_losses(target, sources, disps, poses, _stride_grid,
                             lambda s: stride_grid_intrinsics(K[:, 0], 2 ** s), weight, static)
    photo = [float(one["photometric"]) for one in ones]
    smooth = [float(one["smoothness"]) for one in ones]
    assert float(out["photometric"]) == pytest.approx(np.mean(photo), rel=1e-5)
    assert float(out["smoothness"]) == pytest.approx(np.mean(smooth), rel=1e-5)
    area = multiscale_photometric_loss(target, sources, disps, poses, K, pixel_weight=weight,
                                       identity_mask=static, resolution="per_scale")
    assert float(area["photometric"]) != pytest.approx(float(out["photometric"]), rel=1e-4)
    # a single K is enough (the grid's intrinsics come from scale 0), and one full-size scale
    # is the full-size loss
    single = multiscale_photometric_loss(target, sources, disps, poses, K[:, 0], pixel_weight=weight,
                                         identity_mask=static, resolution="per_scale_grid")
    assert torch.equal(single["loss"], out["loss"])
    same = [multiscale_photometric_loss(target, sources, disps[:1], poses, K, resolution=r)["loss"]
            for r in ("full", "per_scale_grid")]
    assert float(same[0]) == pytest.approx(float(same[1]), rel=1e-6)


def test_per_scale_sfm_resolution_is_area_frames_with_K_divided_by_2_to_the_s():
    from stages.depth.geometry import stride_grid_intrinsics

    target, sources, disps, poses, K, weight, _ = _per_scale_setup()
    out = multiscale_photometric_loss(target, sources, disps, poses, K, pixel_weight=weight,
                                      resolution="per_scale_sfm")
    photo = [float(one["photometric"]) for one in _one_scale_losses(
        target, sources, disps, poses, _area, lambda s: stride_grid_intrinsics(K[:, 0], 2 ** s), weight)]
    assert float(out["photometric"]) == pytest.approx(np.mean(photo), rel=1e-5)


def test_full_resolution_reads_scale_0_of_a_per_scale_K():
    target, sources, disps, poses, K, _, _ = _per_scale_setup()
    a = multiscale_photometric_loss(target, sources, disps, poses, K)["loss"]
    b = multiscale_photometric_loss(target, sources, disps, poses, K[:, 0])["loss"]
    assert torch.equal(a, b)


def test_per_scale_resolution_refuses_a_single_K_and_unknown_names():
    target, sources, disps, poses, K, _, _ = _per_scale_setup()
    with pytest.raises(ValueError, match=r"per_scale needs K per scale"):
        multiscale_photometric_loss(target, sources, disps, poses, K[:, 0], resolution="per_scale")
    with pytest.raises(ValueError, match="K has 2 scales for 3 disparities"):
        multiscale_photometric_loss(target, sources, disps, poses, K[:, :2], resolution="per_scale")
    with pytest.raises(ValueError, match="'half'"):
        multiscale_photometric_loss(target, sources, disps, poses, K, resolution="half")


# ----------------------------------------------------------------------------- tasks


@pytest.mark.parametrize("method, overrides", [
    ("md2", {}),
    ("md2", {"input_enhancement": "he"}),
    ("rnw", {"input_enhancement": "mcie", "loss": {"static_mask": True}}),
    ("steps", {"mask": "muc", "loss": {"static_mask": True}, "sie_init": "scratch"}),
    ("steps", {"mask": "mh", "sie_init": "scratch"}),
    ("md2", {"loss": {"feature_metric": 0.1}}),
    ("steps", {"mask": "muc", "sie_init": "scratch", "loss": {"feature_metric": 0.1}}),
])
def test_training_step_is_finite_and_reaches_every_trainable_module(method, overrides):
    task = _task(method, **overrides)
    out = task.training_step(batch(2, dark=0.3), 0)
    assert torch.isfinite(out["G"]) and float(out["G"].detach()) > 0
    out["G"].backward()
    trainable = [n for n in task.modules() if n not in task.frozen_modules() and n != "disc"]
    for name in trainable:
        assert _has_grad(task.modules()[name]), f"no gradient reached '{name}'"
    if "D" in out:
        for p in task.disc.parameters():
            p.grad = None
        loss_d = out["D"]()
        assert torch.isfinite(loss_d)
        loss_d.backward()
        assert _has_grad(task.disc)
        assert all(p.grad is None for p in task.day_prior.parameters())
    for key, value in out.items():
        if key not in ("G", "D"):
            assert torch.isfinite(torch.as_tensor(value)), key


def test_steps_joint_depth_loss_reaches_the_sie_and_separate_does_not():
    b = batch(2, dark=0.3)
    joint = _task("steps", sie_init="scratch", loss={"sie_weight": 0.0, "gan_weight": 0.0})
    out = joint.training_step(b, 0)
    assert "sie_loss" in out
    out["G"].backward()
    assert _has_grad(joint.sie.illumination_net), "the depth loss must train the SIE (joint)"

    separate = _task("steps", joint=False, loss={"gan_weight": 0.0})
    assert "sie" in separate.frozen_modules()
    assert "sie" not in [g.get("name") for g in separate.param_groups()["G"]]
    out = separate.training_step(b, 0)
    assert "sie_loss" not in out
    out["G"].backward()
    assert all(p.grad is None for p in separate.sie.parameters())
    assert _has_grad(separate.depth)


def test_steps_sie_param_group_has_its_weight_decay():
    task = _task("steps", sie_init="scratch", sie={"weight_decay": 3e-4, "lr": 2e-4})
    groups = {g["name"]: g for g in task.param_groups()["G"]}
    assert groups["sie"]["weight_decay"] == 3e-4 and groups["sie"]["lr"] == 2e-4
    assert "weight_decay" not in groups["depth_pose"]


def test_zero_bridge_mask_gives_zero_photometric_loss(monkeypatch):
    task = _task("steps", mask="muc", sie_init="scratch", loss={"gan_weight": 0.0})
    b = batch(2, dark=0.3)
    normal = task.training_step(b, 0)
    assert float(normal["photometric"]) > 0
    monkeypatch.setattr(sie_front, "bridge_mask", lambda x, *a, **k: torch.zeros_like(x))
    masked = task.training_step(b, 0)
    assert float(masked["photometric"]) == 0.0
    # smoothness is not masked
    assert float(masked["smoothness"]) > 0


def test_bridge_mask_is_taken_from_frame0_last_stage_illumination(monkeypatch):
    task = _task("steps", mask="muc", sie_init="scratch", loss={"gan_weight": 0.0})
    seen = {}

    def spy(x, *args, **kwargs):
        seen["x"] = x
        return torch.ones_like(x)

    monkeypatch.setattr(sie_front, "bridge_mask", spy)
    b = batch(2, dark=0.3)
    task.sie.eval()  # BatchNorm running statistics: the SIE's output per frame does not depend on F
    task.training_step(b, 0)
    from stages.imaging import to_gray
    with torch.no_grad():
        expected = task.sie(to_gray(b["color"][:, 0])).mask_illumination
    assert seen["x"].shape == (2, 1, H, W)
    assert torch.allclose(seen["x"], expected, atol=1e-6)


def test_frozen_prior_and_separate_sie_stay_bit_identical(tmp_path):
    cfg = tiny_cfg(method="steps", joint=False, input_enhancement="mcie",
                   engine={"max_steps": 2, "ckpt_every": 10})
    prior = _prior(cfg)
    task = STEPSTask(cfg, day_prior=prior)
    before = {n: {k: v.clone() for k, v in task.modules()[n].state_dict().items()} for n in ("day_prior", "sie")}
    depth_before = [p.clone() for p in task.depth.parameters()]
    Trainer(task, cfg.engine, tmp_path, TinyTriplets(4, dark=0.3), logger="none", progress=False).fit()
    for name, state in before.items():
        after = task.modules()[name].state_dict()
        assert all(torch.equal(state[k], after[k]) for k in state), f"frozen '{name}' changed"
        assert all(p.grad is None for p in task.modules()[name].parameters())
    assert any(not torch.equal(a, b) for a, b in zip(depth_before, task.depth.parameters()))


def test_rnw_extra_state_round_trips():
    task = _task("rnw", loss={"static_mask": True})
    b = batch(2)
    task.training_step(b, 0)["D"]()
    state = task.extra_state()
    assert torch.isfinite(state["static_threshold"]) and len(task.pool) == 2
    other = _task("rnw", loss={"static_mask": True})
    other.load_extra_state(state)
    assert torch.equal(other.static.threshold, task.static.threshold)
    assert len(other.pool) == 2


@pytest.mark.parametrize("num_scales", [1, 2])
def test_static_threshold_folds_each_source_once_per_step_at_any_scale_count(monkeypatch, num_scales):
    """docs/release_configs.md: the release updates its EWMA inside the per-scale loop (scales x
    sources updates per step); here each source once per step, one mask for every scale."""
    task = _task("rnw", loss={"static_mask": True}, model={"num_scales": num_scales})
    calls = []
    update = type(task.static).update
    monkeypatch.setattr(type(task.static), "update", lambda self, sources, target: calls.append(len(sources)) or update(self, sources, target))
    task.training_step(batch(2), 0)
    assert calls == [len(task.cfg.data.frame_ids) - 1]


def test_rnw_without_day_frames_says_what_is_missing():
    task = _task("rnw")
    b = batch(2)
    b.pop("day_color")
    with pytest.raises(KeyError, match="day_color"):
        task.training_step(b, 0)


def test_missing_checkpoints_are_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="day_checkpoint"):
        build_task(tiny_cfg(method="rnw"))
    with pytest.raises(CheckpointError, match="init: day"):
        build_task(tiny_cfg(method="md2", init="day"))
    missing = tmp_path / "nope.pt"
    with pytest.raises(CheckpointError, match="nope.pt"):
        build_task(tiny_cfg(method="rnw"), day_checkpoint=missing)
    with pytest.raises(CheckpointError, match="sie_checkpoint"):
        build_task(tiny_cfg(method="steps", loss={"gan_weight": 0.0}))
    with pytest.raises(CheckpointError, match="denoiser_checkpoint"):
        build_task(tiny_cfg(method="md2", denoise=True))
    with pytest.raises(CheckpointError, match="neither"):
        build_task(tiny_cfg(method="rnw"), day_checkpoint=tmp_path)


def test_validate_reports_median_scaled_abs_rel():
    task = _task("md2")
    for m in task.modules().values():
        m.eval()
    b = batch(2, with_gt=True, frame_ids=(0,))
    metrics = task.validate([b])
    assert 0 < metrics["abs_rel"] < 5 and metrics["skipped"] == 0
    b["depth_gt"].zero_()
    with pytest.raises(EvaluationError, match="valid GT"):
        task.validate([b])


@pytest.mark.parametrize("frames", ["target", "all"])
def test_steps_enhances_every_frame_with_its_stage1_illumination(frames):
    from stages.enhance.sie import enhance
    from stages.imaging import to_gray
    task = _task("steps", sie_init="scratch", sie={"train_frames": frames}, loss={"gan_weight": 0.0})
    task.sie.eval()  # running BatchNorm statistics: per-frame results do not depend on batching
    b = batch(2, dark=0.3)
    with torch.no_grad():
        prep = task.prepare(b)
        for k in range(3):
            x = task.sie.estimate_illumination(to_gray(b["color"][:, k]))
            assert torch.allclose(prep["frames"][:, k], enhance(b["color"][:, k], x), atol=1e-6)
    # the SIE loss covers frame 0 only ("target") or every frame ("all")
    assert prep["sie"].illumination[0].shape[0] == (2 if frames == "target" else 6)
    assert prep["mask_illumination"].shape == (2, 1, H, W)


def test_pose_init_translation_is_the_untrained_motion():
    from stages.methods.common import build_pose_net
    cfg = tiny_cfg(model={"pose_init_translation": [0.0, 0.0, -0.1]})
    torch.manual_seed(0)
    net = build_pose_net(cfg.model).eval()
    torch.manual_seed(0)
    plain = build_pose_net(tiny_cfg().model).eval()
    pair = torch.rand(2, 6, H, W)
    with torch.no_grad():
        (_, t), (_, t_plain) = net(pair), plain(pair)
    assert torch.allclose(t - t_plain, torch.tensor([0.0, 0.0, -0.1]).expand(2, 3), atol=1e-6)
    # in T_target_to_source terms: source +1 (later) sees the scene 0.1 closer, source -1 farther
    with torch.no_grad():
        T = poses_from_output(*net(pose_pairs(pair[:, :3], [pair[:, 3:], pair[:, 3:]], [1, -1])), [1, -1])
    assert float(T[0][0, 2, 3]) == pytest.approx(-0.1, abs=0.01) and float(T[1][0, 2, 3]) == pytest.approx(0.1, abs=0.01)


@pytest.mark.parametrize("method, overrides", [("md2", {}), ("md2", {"input_enhancement": "he"}),
                                               ("steps", {"mask": "muc"})])
def test_batchnorm_inputs_are_the_target_frame_the_depth_net_is_fed(method, overrides):
    # precise BN (engine.bn_recalibration_batches) averages over what this hook returns: it must
    # be the depth net's input, after the method's own enhancement (HE, or STEPS's SIE in eval mode)
    task = _task(method, **overrides)
    for m in task.modules().values():
        m.eval()
    b = batch(2)
    with torch.no_grad():
        inputs = task.batchnorm_inputs(b)
        fed = task.prepare(b)["frames"][:, 0]
    assert set(inputs) == {"depth.encoder"}
    assert torch.equal(inputs["depth.encoder"], fed)
    assert inputs["depth.encoder"].shape == (2, 3, H, W)
    # the encoder alone is run, so it must hold every BatchNorm of the depth net
    from stages.training.batchnorm import batchnorm_layers

    depth = task.modules()["depth"]
    assert batchnorm_layers(depth) and batchnorm_layers(depth) == batchnorm_layers(depth.encoder)
    raw = b["color"][:, 0]
    assert (method == "md2" and not overrides) == torch.equal(fed, raw)  # enhanced where the method enhances


def test_every_method_is_registered_under_its_module_name():
    from stages.methods.registry import method_class, method_names

    misnamed = {n: method_class(n).__module__ for n in method_names() if method_class(n).__module__.rsplit(".", 1)[1] != n}
    assert not misnamed, f"methods registered under a name other than their module's: {misnamed}"

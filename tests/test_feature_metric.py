"""FeatDepth's feature-metric loss (stages/depth/feature_metric.py) and its place in the md2
objective (``loss.feature_metric``): shapes, known values, where gradients go, and that the
other nets' initialisation does not depend on it."""
from __future__ import annotations

import pytest
import torch

from stages.config import ConfigError
from stages.training import CheckpointError
from stages.depth.feature_metric import (FeatureAutoencoder, feature_metric_loss, feature_net_loss,
                                         feature_regularisation)
from stages.depth.nets import depth_to_disp
from stages.methods.depth.md2 import Monodepth2Task
from test_methods_config import batch, tiny_cfg


def _textured(h: int, w: int, channels: int = 4, seed: int = 0) -> torch.Tensor:
    """(1, C, h, w) smooth random texture (bilinearly upsampled noise)."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, channels, h // 4, w // 4 + 8, generator=g)
    return torch.nn.functional.interpolate(coarse, size=(h, w + 32), mode="bilinear", align_corners=False)


def test_autoencoder_shapes_and_shared_first_level():
    net = FeatureAutoencoder(18, 0.125)
    frames = torch.rand(2, 3, 3, 64, 96)
    levels, stems, recon = net(frames)
    assert [tuple(f.shape[-2:]) for f in levels] == [(32, 48), (16, 24), (8, 12), (4, 6), (2, 3)]
    assert stems.shape == (2, 3, levels[0].shape[1], 32, 48)
    assert torch.equal(stems[:, 0], levels[0])
    assert recon.shape == (2, 3, 64, 96) and float(recon.detach().min()) >= 0 and float(recon.detach().max()) <= 1
    with pytest.raises(ValueError, match="B, F, 3, H, W"):
        net(torch.rand(2, 3, 64, 96))
    for bad in ((32, 96), (64, 100)):  # below the decoder's minimum; not a multiple of the stride
        with pytest.raises(ValueError, match=rf"FeatureAutoencoder: .* got {bad[0]}x{bad[1]}"):
            net(torch.rand(1, 3, 3, *bad))


def test_regularisation_rewards_slopes_and_penalises_curvature():
    image = torch.full((1, 3, 8, 8), 0.5)  # no edges: every weight exp(0) = 1
    flat = torch.ones(1, 2, 8, 8)
    assert float(feature_regularisation(flat, image, 1.0, 1.0)) == pytest.approx(0.0, abs=1e-7)
    ramp = torch.arange(8.0).view(1, 1, 1, 8).expand(1, 2, 8, 8)  # slope 1 in x, no curvature
    assert float(feature_regularisation(ramp, image, 1.0, 1.0)) == pytest.approx(-1.0, abs=1e-6)
    bump = ramp ** 2  # d_x = 2u + 1 (mean 8 over 7 columns), d_xx = 2
    value = float(feature_regularisation(bump, image, 0.0, 1.0))
    assert value == pytest.approx(2.0, abs=1e-5)
    # a 2-pixel side leaves its second difference out instead of averaging an empty tensor
    assert torch.isfinite(feature_regularisation(torch.rand(1, 2, 2, 6), torch.rand(1, 3, 8, 24)))


def test_feature_metric_is_lowest_at_the_true_depth():
    # a fronto-parallel plane at 10 m, the source camera 0.5 m to the side: on the stride grid
    # (focal 20 px at h = 32) the source sees it shifted by 20 * 0.5 / 10 = 1 feature pixel
    h, w = 32, 48
    wide = _textured(h, w)
    target, source = wide[..., 16:16 + w], wide[..., 17:17 + w]
    stems = torch.stack([target, source], dim=1)  # (1, 2, C, h, w)
    K0 = torch.tensor([[[40.0, 0, 47.0], [0, 40.0, 31.0], [0, 0, 1]]])  # full size 64 x 96
    T = torch.eye(4)[None].clone()
    T[0, 0, 3] = -0.5  # p_src = p_tgt - (0.5, 0, 0): the source camera sits at x = +0.5 m

    def loss_at(depth_m: float) -> float:
        disp = torch.full((1, 1, 2 * h, 2 * w), float(depth_to_disp(depth_m, 0.1, 100.0)))
        return float(feature_metric_loss(stems, disp, [T], K0, 0.1, 100.0))

    true, near, far = loss_at(10.0), loss_at(5.0), loss_at(40.0)
    assert true < 0.5 * min(near, far)
    identical = torch.stack([target, target], dim=1)
    disp = torch.full((1, 1, 2 * h, 2 * w), 0.5)
    floor = float(feature_metric_loss(identical, disp, [torch.eye(4)[None]], K0, 0.1, 100.0))
    assert floor == pytest.approx(1e-3, rel=1e-3)  # robust L1's floor, sqrt(1e-6)


def test_feature_map_warp_pairs_each_source_with_its_pose_and_takes_the_minimum():
    # a slanted plane, one source moved forward and one sideways, each source's feature map
    # rendered from the target's with the stride-grid geometry (K with its first two rows halved,
    # the disparity box-filtered onto that grid): swapping the two sources' poses, or moving K's
    # principal point by half a feature pixel, raises the term; a second source cannot. (The
    # stride-grid conventions themselves are pinned where they are defined, by the per_scale_grid
    # tests of tests/test_methods_tasks.py; a quarter-pixel change of them is below what this
    # scene resolves.)
    from stages.depth.geometry import invert, stride_grid_downsample, stride_grid_intrinsics, warp
    from stages.depth.nets import disp_to_depth

    h, w = 32, 48
    K0 = torch.tensor([[[50.0, 0, 47.0], [0, 50.0, 31.0], [0, 0, 1]]])
    rows = torch.linspace(0, 1, 2 * h).view(1, 1, 2 * h, 1).expand(1, 1, 2 * h, 2 * w)
    disp = depth_to_disp(6.0 + 10.0 * rows, 0.1, 100.0)
    grid_depth = disp_to_depth(stride_grid_downsample(disp, 2, "box"), 0.1, 100.0)
    K = stride_grid_intrinsics(K0, 2)
    forward, side = torch.eye(4)[None].clone(), torch.eye(4)[None].clone()
    forward[0, 2, 3] = -0.3
    side[0, 0, 3] = 0.2
    target = _textured(h, w, seed=1)[..., 8:8 + w]
    # each source rendered by the inverse warp with the target's depth map: for these small
    # motions a close stand-in for the source's own depth, so warping it back nearly rebuilds
    # the target
    sources = [warp(target, grid_depth, invert(T), K)[0] for T in (forward, side)]

    def term(stems_sources, poses, K_full):
        return float(feature_metric_loss(torch.stack([target, *stems_sources], dim=1), disp, poses, K_full,
                                         0.1, 100.0))
    right = term(sources, [forward, side], K0)
    swapped = term(sources, [side, forward], K0)
    K_centre = K0.clone()
    K_centre[:, :2, 2] += 1.0  # cx, cy half a feature pixel off the stride grid
    shifted = term(sources, [forward, side], K_centre)
    assert right < 0.6 * swapped and right < shifted
    # the per-pixel minimum over the sources: adding the second source cannot raise the term
    assert right <= term(sources[:1], [forward], K0) + 1e-6


def test_feature_metric_moves_the_depth_not_the_features():
    stems = torch.rand(2, 3, 4, 16, 24, requires_grad=True)
    disp = torch.rand(2, 1, 32, 48, requires_grad=True)
    K0 = torch.tensor([[20.0, 0, 23.5], [0, 20.0, 15.5], [0, 0, 1]]).expand(2, 3, 3)
    T = torch.eye(4).expand(2, 4, 4).clone()
    T[:, 2, 3] = -0.3
    feature_metric_loss(stems, disp, [T, T.clone()], K0, 0.1, 100.0).backward()
    assert stems.grad is None
    assert disp.grad is not None and float(disp.grad.abs().sum()) > 0
    with pytest.raises(ValueError, match="need 2 poses"):
        feature_metric_loss(stems, disp, [T], K0, 0.1, 100.0)
    with pytest.raises(ValueError, match="not twice"):
        feature_metric_loss(stems, disp[..., :16, :], [T, T], K0, 0.1, 100.0)


def test_feature_net_loss_parts():
    net = FeatureAutoencoder(18, 0.125)
    frames = torch.rand(1, 2, 3, 64, 64)
    levels, _, recon = net(frames)
    out = feature_net_loss(levels, recon, frames[:, 0])
    assert float(out["loss"]) == pytest.approx(float(out["reconstruction"] + out["regularisation"]), rel=1e-6)
    assert 0 < float(out["reconstruction"]) <= 1.0


def test_md2_objective_with_the_feature_metric_term():
    torch.manual_seed(0)
    plain = Monodepth2Task(tiny_cfg(method="md2"))
    torch.manual_seed(0)
    task = Monodepth2Task(tiny_cfg(method="md2", loss={"feature_metric": 0.5}))
    # the feature net is drawn after the depth and pose nets, which start as without it
    for a, b in zip([*plain.depth.parameters(), *plain.pose.parameters()],
                    [*task.depth.parameters(), *task.pose.parameters()]):
        assert torch.equal(a, b)
    assert "features" in task.modules() and "features" not in plain.modules()
    assert [g["name"] for g in task.param_groups()["G"]] == ["depth_pose", "features"]
    task.bind(task.modules())
    b = batch(2, dark=0.0)
    d = task.depth_loss(task.prepare(b), b)
    fm = d["feature_metric"]
    assert float(d["loss"]) == pytest.approx(
        float(d["photometric"] + d["smoothness"] + 0.5 * fm + d["feature_reconstruction"]
              + d["feature_regularisation"]), rel=1e-5)
    # the feature net is trained by its own loss only: the feature-metric term, rebuilt from
    # the same nets with its graph, reaches no weight of it
    _, stems, _ = task.features(task.prepare(b)["frames"])
    poses = task.relative_poses(b["color"][:, 0], [b["color"][:, 1], b["color"][:, 2]], [-1, 1], b)
    fm_graph = feature_metric_loss(stems, d["disps"][0], poses, b["K"][:, 0], 0.1, 100.0)
    grads = torch.autograd.grad(fm_graph, list(task.features.parameters()), allow_unused=True)
    assert all(g is None for g in grads)


def test_other_nets_start_alike_with_and_without_the_term():
    # the feature net draws from its own stream: RNW's discriminator, built after it, and the
    # global stream after construction are the same with the term on or off
    from stages.depth.nets import DepthNet
    from stages.methods.depth.rnw import RNWTask

    def build(**loss):
        torch.manual_seed(0)
        prior = DepthNet(18, 0.125, 2).eval()
        torch.manual_seed(1)
        task = RNWTask(tiny_cfg(method="rnw", loss=loss), day_prior=prior)
        return task, torch.rand(4)

    (plain, after_plain), (with_term, after_term) = build(), build(feature_metric=0.1)
    assert "features" in with_term.modules() and "features" not in plain.modules()
    for name in ("depth", "pose", "disc"):
        for a, b in zip(plain.modules()[name].state_dict().values(), with_term.modules()[name].state_dict().values()):
            assert torch.equal(a, b), name
    assert torch.equal(after_plain, after_term)


def test_feature_net_loss_does_not_reach_a_joint_sie(monkeypatch):
    # STEPS feeds the depth net I' = I / x, which carries the SIE's graph; the feature net's own
    # loss must see those frames detached, or it would train the enhancer
    from stages.depth.nets import DepthNet
    from stages.methods.depth import md2 as monodepth2
    from stages.methods.depth.steps import STEPSTask

    seen = {}

    def recording(levels, recon, target, dis, cvt):
        seen["target"] = target
        return feature_net_loss(levels, recon, target, dis, cvt)

    monkeypatch.setattr(monodepth2, "feature_net_loss", recording)
    torch.manual_seed(0)
    task = STEPSTask(tiny_cfg(method="steps", sie_init="scratch", loss={"feature_metric": 0.1, "gan_weight": 0.0}),
                     day_prior=DepthNet(18, 0.125, 2).eval())
    task.bind(task.modules())
    b = batch(2, dark=0.3)
    prep = task.prepare(b)
    assert prep["frames"].requires_grad  # I' depends on the SIE
    d = task.depth_loss(prep, b)
    assert not seen["target"].requires_grad
    d["loss"].backward()
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in task.sie.parameters())
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in task.features.parameters())


def test_negative_feature_metric_weight_is_refused():
    with pytest.raises(ConfigError, match="feature_metric"):
        tiny_cfg(method="md2", loss={"feature_metric": -0.1})


def _trained_feature_net(tmp_path, cfg=None):
    """A two-step run on tiny frames of FeatureNetTask (or of ``cfg``'s method): (its folder,
    holding checkpoints/best.pt, its task); with ``cfg``, (None, task, folder)."""
    from stages.methods.factory import build_task
    from stages.training import Trainer
    from test_methods_config import TinyTriplets

    run_cfg = cfg or tiny_cfg(method="feature_net")
    task = build_task(run_cfg)
    out = tmp_path / "features"
    val = TinyTriplets(2) if run_cfg.method == "feature_net" else None  # tiny triplets carry no depth GT
    Trainer(task, run_cfg.engine, out, TinyTriplets(4), val, logger="none", progress=False).fit()
    return (None, task, out) if cfg is not None else (out, task)


def test_feature_net_pretraining_task(tmp_path):
    from stages.methods.registry import method_class

    assert method_class("feature_net").train_frame_ids(tiny_cfg(method="feature_net")) == (0,)
    out, task = _trained_feature_net(tmp_path)
    assert set(task.modules()) == {"features"} and not task.is_depth
    b = batch(2)
    step = task.training_step(b, 0)
    assert torch.isfinite(step["G"]) and float(step["G"]) > 0
    metrics = task.validate([b])
    assert set(metrics) == {"loss", "reconstruction", "regularisation"}
    assert metrics["loss"] == pytest.approx(metrics["reconstruction"] + metrics["regularisation"], rel=1e-6)
    assert (out / "checkpoints" / "best.pt").is_file()
    with pytest.raises(ConfigError, match="trains the feature net"):
        tiny_cfg(method="feature_net", loss={"feature_metric": 0.1, "feature_net_weights": str(out)})


def test_frozen_pretrained_feature_net(tmp_path):
    out, pretrained = _trained_feature_net(tmp_path)
    cfg = tiny_cfg(method="md2", loss={"feature_metric": 0.1, "feature_net_weights": str(out)})
    task = Monodepth2Task(cfg)
    for a, b in zip(pretrained.features.state_dict().values(), task.features.state_dict().values()):
        assert torch.equal(a, b)  # loaded from the run's best.pt (its last weights: 2 steps, selected at 2)
    assert "features" in task.frozen_modules()
    assert [g["name"] for g in task.param_groups()["G"]] == ["depth_pose"]
    for name in task.frozen_modules():
        task.modules()[name].requires_grad_(False).eval()
    task.bind(task.modules())
    b = batch(2)
    d = task.depth_loss(task.prepare(b), b)
    assert "feature_reconstruction" not in d  # a frozen net adds no loss of its own
    assert float(d["loss"]) == pytest.approx(float(d["photometric"] + d["smoothness"] + 0.1 * d["feature_metric"]),
                                             rel=1e-5)
    d["loss"].backward()
    assert all(p.grad is None for p in task.features.parameters())
    with pytest.raises(ConfigError, match="feature_metric > 0"):
        tiny_cfg(method="md2", loss={"feature_net_weights": str(out)})
    with pytest.raises(CheckpointError, match="feature_net_weights"):
        Monodepth2Task(tiny_cfg(method="md2", loss={"feature_metric": 0.1, "feature_net_weights": str(tmp_path / "x.pt")}))
    # the frozen net is built as its own run's config says, whatever the depth net's width
    wider = Monodepth2Task(tiny_cfg(method="md2", model={"encoder_width": 0.25},
                                    loss={"feature_metric": 0.1, "feature_net_weights": str(out)}))
    assert wider.features.encoder.width == pretrained.features.encoder.width != 0.25
    plain = tiny_cfg(method="md2")
    _, _, plain_run = _trained_feature_net(tmp_path / "plain_md2", cfg=plain)
    with pytest.raises(CheckpointError, match="no feature net"):
        Monodepth2Task(tiny_cfg(method="md2", loss={"feature_metric": 0.1, "feature_net_weights": str(plain_run)}))


def test_frozen_feature_net_stays_as_loaded_through_training(tmp_path):
    from stages.training import Trainer
    from test_methods_config import TinyTriplets

    out, _ = _trained_feature_net(tmp_path)
    cfg = tiny_cfg(method="md2", loss={"feature_metric": 0.1, "feature_net_weights": str(out)})
    task = Monodepth2Task(cfg)
    before = {k: v.clone() for k, v in task.features.state_dict().items()}
    depth_before = [p.detach().clone() for p in task.depth.parameters()]
    Trainer(task, cfg.engine, tmp_path / "md2", TinyTriplets(4), logger="none", progress=False).fit()
    after = task.features.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # weights and BatchNorm statistics
    assert not task.features.training
    assert any(not torch.equal(a, p) for a, p in zip(depth_before, task.depth.parameters()))


def test_the_supervised_bound_refuses_the_term():
    with pytest.raises(ConfigError, match="md2_gt_depth"):
        tiny_cfg(method="md2_gt_depth", loss={"feature_metric": 0.1})

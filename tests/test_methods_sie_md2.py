"""``method: sie_md2`` (stages/methods/depth/sie_md2.py): the pretrained SIE frozen in front of
Monodepth2, the method added in one module plus a params section. Its registration, checkpoint
needs, config checks, training step, and its checkpoint through the predictor."""
from __future__ import annotations

import pytest
import torch

from stages.config import ConfigError
from stages.enhance.sie import SIE, enhance
from stages.imaging import to_gray
from stages.methods import load_predictor
from stages.methods.factory import build_task
from stages.methods.registry import method_class
from stages.methods.depth.sie_md2 import SIEMonodepth2Task
from stages.tooling.profiles import render
from stages.tooling.pipeline import load_stage_config
from stages.training import CheckpointError, Trainer, save_checkpoint
from stages.training.checkpoint import FORMAT
from test_methods_config import TinyTriplets, batch, tiny_cfg


def _task(**overrides) -> SIEMonodepth2Task:
    cfg = tiny_cfg(method="sie_md2", sie={"calibration_channels": 4}, **overrides)
    torch.manual_seed(0)
    task = SIEMonodepth2Task(cfg, sie=SIE(cfg.sie))
    task.bind(task.modules())
    return task


def test_registered_with_its_needs_and_in_the_default_profile():
    assert method_class("sie_md2") is SIEMonodepth2Task and SIEMonodepth2Task.is_depth
    cfg = tiny_cfg(method="sie_md2")
    assert set(SIEMonodepth2Task.checkpoint_needs(cfg)) == {"sie"}
    assert not cfg.uses_prior
    with pytest.raises(CheckpointError, match="sie_checkpoint"):
        build_task(cfg)
    params = render("default")
    assert "sie_md2" in params["train_night"] and "sie_md2" not in params["night_methods"]
    assert load_stage_config("train_night", params, variant="sie_md2").method == "sie_md2"


@pytest.mark.parametrize("overrides, key", [({"mask": "muc"}, "test.mask"), ({"mask": "mh"}, "test.mask"),
                                            ({"sie_init": "scratch"}, "test.sie_init")])
def test_no_mask_and_only_the_pretrained_sie(overrides, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        tiny_cfg(method="sie_md2", **overrides)


def test_training_step_trains_depth_and_pose_on_frames_the_frozen_sie_enhanced():
    task = _task()
    assert task.frozen_modules() == {"sie"} and "disc" not in task.modules()
    task.sie.eval().requires_grad_(False)  # as the engine leaves a frozen module
    b = batch(2, dark=0.3)
    frames = task.prepare(b)["frames"]
    with torch.no_grad():
        x = task.sie.estimate_illumination(to_gray(b["color"][:, 1]))
    assert torch.equal(frames[:, 1], enhance(b["color"][:, 1], x))  # every frame, stage 1
    assert float(frames.mean()) > float(b["color"].mean())
    out = task.training_step(b, 0)
    assert torch.isfinite(out["G"]) and "D" not in out and "sie_loss" not in out
    out["G"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in task.depth.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in task.pose.parameters())
    assert all(p.grad is None for p in task.sie.parameters())


def test_build_task_loads_the_pretrained_sie_and_the_predictor_reproduces_validation(tmp_path):
    cfg = tiny_cfg(method="sie_md2", sie={"calibration_channels": 4}, engine={"max_steps": 2})
    torch.manual_seed(1)
    pretrained = SIE(cfg.sie)
    sie_file = save_checkpoint(tmp_path / "sie.pt", {"format": FORMAT, "step": 0, "kind": "best",
                                                      "modules": {"sie": pretrained.state_dict()}})
    task = build_task(cfg, sie_checkpoint=sie_file)
    assert isinstance(task, SIEMonodepth2Task)
    assert all(torch.equal(a, b) for a, b in zip(task.sie.state_dict().values(), pretrained.state_dict().values()))
    Trainer(task, cfg.engine, tmp_path / "run", TinyTriplets(4, dark=0.3),
            TinyTriplets(2, frame_ids=(0,), with_gt=True), logger="none", progress=False).fit()
    for m in task.modules().values():
        m.eval()
    task.bind(task.modules())
    # frozen: the SIE is still the pretrained one
    assert all(torch.equal(a, b) for a, b in zip(task.sie.state_dict().values(), pretrained.state_dict().values()))
    predictor = load_predictor(tmp_path / "run", fast=False)
    b = batch(2, dark=0.3, frame_ids=(0,))
    out = predictor(b)
    with torch.no_grad():
        ref = task.infer(b)
    for key in ("depth", "disp", "enhanced", "illumination"):
        assert torch.allclose(out[key], ref[key], rtol=1e-5, atol=1e-6), key
    assert "bridge_mask" not in out and predictor.method == "sie_md2"

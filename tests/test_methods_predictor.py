"""load_predictor: a model rebuilt from its checkpoint alone predicts what the training-mode
networks (in eval mode) predict, with the method's preprocessing; errors name the file."""
from __future__ import annotations

import pytest
import torch

from stages.depth.nets import DepthNet
from stages.enhance.denoiser import BlindSpotDenoiser
from stages.evaluation.metrics import DepthProtocol
from stages.evaluation.scoring import evaluate_predictions
from stages.datasets.schema import DatasetReader
from stages.methods import load_predictor
from stages.methods.depth.md2 import Monodepth2Task
from stages.methods.depth.steps import STEPSTask
from stages.training import CheckpointError, Trainer, save_checkpoint
from stages.training.checkpoint import FORMAT
from fixtures_tiny import make_tiny_dataset
from test_methods_config import H, W, TinyTriplets, batch, tiny_cfg


def _train(task, cfg, out, val=True):
    val_ds = TinyTriplets(2, frame_ids=(0,), with_gt=True) if val else None
    Trainer(task, cfg.engine, out, TinyTriplets(4, dark=0.3), val_ds, logger="none", progress=False).fit()
    for m in task.modules().values():
        m.eval()
    task.bind(task.modules())
    return out / "checkpoints" / "best.pt"


@pytest.fixture(scope="module")
def steps_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("steps")
    cfg = tiny_cfg(method="steps", mask="muc", sie_init="scratch", input_enhancement="mcie", denoise=True,
                   engine={"max_steps": 2})
    torch.manual_seed(1)
    task = STEPSTask(cfg, day_prior=DepthNet(18, 0.125, 2).eval(), denoiser=BlindSpotDenoiser(cfg.denoiser))
    return task, _train(task, cfg, out)


def test_predictor_matches_the_trained_networks(steps_run):
    task, best = steps_run
    predictor = load_predictor(best)
    b = batch(2, dark=0.3, frame_ids=(0,))
    out = predictor(b)
    with torch.no_grad():
        ref = task.infer(b, with_mask=True)
    assert out["depth"].shape == (2, 1, H, W) and out["disp"].shape == (2, 1, H, W)
    for key in ("depth", "disp", "enhanced", "illumination", "bridge_mask"):
        assert torch.allclose(out[key], ref[key], rtol=1e-4, atol=1e-5), key
    assert float(out["enhanced"].mean()) > float(b["color"].mean())  # the SIE brightens
    assert predictor.info["kind"] == "best" and predictor.method == "steps"
    assert out["bridge_mask"].min() > 0 and out["bridge_mask"].max() <= 1


def test_predictor_resizes_to_the_trained_size(steps_run):
    _, best = steps_run
    predictor = load_predictor(best.parent.parent)  # a stage folder works too
    big = torch.rand(1, 3, 2 * H, 2 * W) * 0.3
    assert predictor(big)["depth"].shape == (1, 1, H, W)
    small = torch.nn.functional.interpolate(big, size=(H, W), mode="area")
    assert torch.allclose(predictor(big)["depth"], predictor(small)["depth"])


def test_fast_path_equals_the_plain_net(tmp_path):
    cfg = tiny_cfg(method="md2", input_enhancement="he")
    task = Monodepth2Task(cfg)
    best = _train(task, cfg, tmp_path)
    b = batch(2, frame_ids=(0,))
    fast, plain = load_predictor(best, fast=True)(b), load_predictor(best, fast=False)(b)
    assert torch.allclose(fast["depth"], plain["depth"], rtol=1e-4, atol=1e-4)
    with torch.no_grad():
        assert torch.allclose(plain["depth"], task.infer(b)["depth"], rtol=1e-5, atol=1e-5)
    assert "enhanced" in fast and "illumination" not in fast


def test_predictor_precision(steps_run, monkeypatch):
    from stages.depth import fused_inference

    _, best = steps_run
    b = batch(2, dark=0.3, frame_ids=(0,))
    ref = load_predictor(best)(b)
    if fused_inference.bf16_supported():
        out = load_predictor(best, precision="bf16")(b)
        assert out["depth"].dtype == torch.float32
        assert torch.allclose(out["depth"], ref["depth"], rtol=0.03)
        assert torch.equal(out["enhanced"], ref["enhanced"])  # the SIE stays float32
    with pytest.raises(ValueError, match="precision must be one of"):
        load_predictor(best, precision="fp16")
    with pytest.raises(ValueError, match="needs the fast inference net"):
        load_predictor(best, fast=False, precision="bf16")
    monkeypatch.setattr(fused_inference, "bf16_supported", lambda: False)
    with pytest.raises(ValueError, match="no native bfloat16"):
        load_predictor(best, precision="bf16")


def test_predictor_plugs_into_the_evaluation_protocol(tmp_path):
    root = make_tiny_dataset(tmp_path / "tiny", height=24, width=32)
    cfg = tiny_cfg(method="md2")
    best = _train(Monodepth2Task(cfg), cfg, tmp_path / "run")
    result = evaluate_predictions(DatasetReader(root), "night_test", load_predictor(best), DepthProtocol(cap_m=40.0),
                                  "dense", "md2")
    assert result["protocol"]["n_images"] == 4 and 0 < result["abs_rel"] < 5


def test_errors_name_the_file(tmp_path):
    with pytest.raises(CheckpointError, match="nothing.pt"):
        load_predictor(tmp_path / "nothing.pt")
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(1)}, foreign)
    with pytest.raises(CheckpointError, match="foreign.pt"):
        load_predictor(foreign)
    no_cfg = tmp_path / "nocfg.pt"
    save_checkpoint(no_cfg, {"format": FORMAT, "kind": "best", "modules": {}, "task": {}})
    with pytest.raises(CheckpointError, match="stores no stage config"):
        load_predictor(no_cfg)
    sie = tmp_path / "sie.pt"
    save_checkpoint(sie, {"format": FORMAT, "kind": "best", "modules": {},
                          "task": {"method": "sie"}, "config": {}})
    with pytest.raises(CheckpointError, match="not a depth model"):
        load_predictor(sie)

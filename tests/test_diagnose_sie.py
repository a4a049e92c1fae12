"""scripts/diagnose_sie.py: the SIE of a pretrain_sie run and the joint SIE inside a STEPS
night run's checkpoint, including the open share of Phi_E's first ReLU (docs/findings.md#the-sie)."""
import pytest
import torch

from fixtures_scripts import load_script
from fixtures_tiny import make_tiny_dataset
from test_methods_config import tiny_cfg


def _run(folder, method: str, bias: float):
    """A stage folder whose best.pt holds an SIE (3 channels wide) with Phi_E's first-layer
    bias set to ``bias``: -1 closes every channel on [0, 1] inputs, +1 opens them all."""
    from stages.enhance.sie import SIE
    from stages.methods.train_stage_config import task_hparams
    from stages.training import save_checkpoint
    from stages.training.checkpoint import FORMAT

    cfg = tiny_cfg(method=method, sie={"illumination_channels": 3})
    sie = SIE(cfg.sie)
    with torch.no_grad():
        sie.illumination_net.in_conv.weight.fill_(0.01)
        sie.illumination_net.in_conv.bias.fill_(bias)
    save_checkpoint(folder / "checkpoints" / "best.pt",
                    {"format": FORMAT, "kind": "best", "step": 7, "modules": {"sie": sie.state_dict()},
                     "task": task_hparams(cfg), "config": {}})
    return folder


@pytest.mark.parametrize("method, bias, share", [("sie", 1.0, "100.0%"), ("steps", -1.0, "0.0%")])
def test_reports_the_open_share_of_a_pretrained_and_a_joint_sie(tmp_path, capsys, method, bias, share):
    data = make_tiny_dataset(tmp_path / "tiny")
    run = _run(tmp_path / "run", method, bias)
    script = load_script("diagnose_sie")
    assert script.main([str(run), str(data), "--checkpoint", "best", "--frames", "4", "--batch", "2"]) == 0
    out = capsys.readouterr().out
    assert "(step 7)" in out and "night_val   batch statistics: SIE loss" in out
    assert f"Phi_E's first ReLU open on {share} of the pixels" in out

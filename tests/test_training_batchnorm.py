"""Precise BN (stages/training/batchnorm.py and the engine's ``bn_recalibration_batches``): the
re-estimated statistics are the plain average of the batch statistics, everything is put back
bit for bit, the training trajectory does not change, the validation no longer depends on the
running averages' history, best.pt holds the statistics it was validated with, and a resumed
run equals an uninterrupted one."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import Dataset

from stages.config import build
from stages.training import TaskBase, TrainConfig, Trainer, load_checkpoint, read_history, seed_everything
from stages.training.batchnorm import batchnorm_layers, recalibrated_batchnorm
from stages.training.data import calibration_indices


def _net() -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(1, 3, 3, padding=1), nn.BatchNorm2d(3), nn.ReLU(), nn.Conv2d(3, 1, 1))


def test_recalibration_is_the_plain_average_of_batch_statistics_and_is_undone_on_exit():
    torch.manual_seed(0)
    net = _net()
    bn = net[1]
    bn.running_mean.fill_(5.0)
    bn.running_var.fill_(7.0)
    bn.num_batches_tracked.fill_(11)
    net.eval()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    batches = [torch.randn(4, 1, 6, 6) * (1 + i) + i for i in range(3)]
    with torch.no_grad():
        feats = [net[0](x) for x in batches]
    want_mean = torch.stack([f.mean(dim=(0, 2, 3)) for f in feats]).mean(0)
    want_var = torch.stack([f.transpose(0, 1).reshape(3, -1).var(dim=1, unbiased=True) for f in feats]).mean(0)
    with recalibrated_batchnorm({"net": net}, ({"net": x} for x in batches)) as ran:
        assert ran == 3
        assert not net.training and not bn.training  # back in eval mode for the validation
        torch.testing.assert_close(bn.running_mean, want_mean, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(bn.running_var, want_var, rtol=1e-5, atol=1e-6)
        assert int(bn.num_batches_tracked) == 3
    assert bn.momentum == 0.1
    for k, v in net.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_recalibration_restores_on_error_and_keeps_statistics_without_batches():
    net = _net()
    net.train()
    net[1].running_mean.fill_(2.0)
    with recalibrated_batchnorm({"net": net}, []) as ran:
        assert ran == 0
        assert torch.equal(net[1].running_mean, torch.full((3,), 2.0))
    with pytest.raises(KeyError, match="'other'"):
        with recalibrated_batchnorm({"net": net}, [{"other": torch.zeros(1, 1, 4, 4)}]):
            pass
    assert net.training and torch.equal(net[1].running_mean, torch.full((3,), 2.0))
    assert batchnorm_layers(net) == [net[1]]


def test_calibration_indices_are_fixed_distinct_and_bounded():
    a = calibration_indices(50, seed=3, count=8)
    assert a == calibration_indices(50, seed=3, count=8) and a == sorted(set(a)) and len(a) == 8
    assert a != calibration_indices(50, seed=4, count=8)
    assert calibration_indices(5, seed=3, count=8) == [0, 1, 2, 3, 4]


class Noisy(Dataset):
    """Images whose scale varies from sample to sample, so batch statistics differ."""

    def __init__(self, n: int = 24):
        g = torch.Generator().manual_seed(1)
        self.x = torch.randn(n, 1, 6, 6, generator=g) * torch.linspace(0.5, 3.0, n)[:, None, None, None]

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict:
        return {"x": self.x[i]}


class BNRegression(TaskBase):
    """A conv + BatchNorm net regressing 2 x its input; validation is its MSE in eval mode."""

    selection_metric = "mse"

    def __init__(self, hook: bool = True, corrupt: bool = False):
        super().__init__()
        self.net = _net()
        self.hook, self.corrupt = hook, corrupt

    def modules(self):
        return {"net": self.net}

    def param_groups(self):
        return {"G": [{"params": self.net.parameters()}]}

    def training_step(self, batch, step):
        if self.corrupt:  # running averages that wander off (training mode never reads them)
            with torch.no_grad():
                self.net[1].running_mean.add_(3.0)
        return {"G": F.mse_loss(self.nets["net"](batch["x"]), 2 * batch["x"])}

    def batchnorm_inputs(self, batch):
        if not self.hook:
            return {}
        return {"net": batch["x"]}

    def validate(self, val_batches):
        errs = [F.mse_loss(self.nets["net"](b["x"]), 2 * b["x"]).item() for b in val_batches]
        return {"mse": sum(errs) / len(errs)}


def _cfg(**kw) -> TrainConfig:
    base = dict(seed=5, max_steps=6, batch_size=4, lr=1e-2, ckpt_every=2, log_every=1, device="cpu",
                val_every=2, bn_recalibration_batches=3)
    base.update(kw)
    return build(TrainConfig, base, "train")


def _run(tmp_path, name, task_kw=None, **cfg_kw):
    seed_everything(0)
    task = BNRegression(**(task_kw or {}))
    Trainer(task, _cfg(**cfg_kw), tmp_path / name, Noisy(), Noisy(8), progress=False).fit()
    return task


def test_precise_bn_leaves_the_trajectory_and_selects_on_recalibrated_statistics(tmp_path):
    plain = _run(tmp_path, "plain", bn_recalibration_batches=0)
    precise = _run(tmp_path, "precise")
    # the weights and the running averages training leaves behind are bit-identical
    for k, v in plain.net.state_dict().items():
        assert torch.equal(v, precise.net.state_dict()[k]), k
    val_plain = read_history(tmp_path / "plain/dvclive", "val/mse")
    val_precise = read_history(tmp_path / "precise/dvclive", "val/mse")
    assert [s for s, _ in val_plain] == [s for s, _ in val_precise] == [2, 4, 6]
    assert all(a != b for (_, a), (_, b) in zip(val_plain, val_precise))
    # best.pt holds the statistics it was validated with: the plain average over the fixed batches
    best = load_checkpoint(tmp_path / "precise/checkpoints/best.pt")
    assert int(best["modules"]["net"]["1.num_batches_tracked"]) == 3
    last = load_checkpoint(tmp_path / "precise/checkpoints/last.pt")
    assert int(last["modules"]["net"]["1.num_batches_tracked"]) == 6  # training's count, put back


def test_precise_bn_validation_ignores_the_running_averages(tmp_path):
    clean = _run(tmp_path, "clean")
    corrupted = _run(tmp_path, "corrupted", {"corrupt": True})
    for k, v in clean.net.state_dict().items():  # the same weights; only the averages differ
        assert torch.equal(v, corrupted.net.state_dict()[k]) == (k != "1.running_mean"), k
    assert read_history(tmp_path / "clean/dvclive", "val/mse") == read_history(tmp_path / "corrupted/dvclive", "val/mse")
    # without precise BN the wandering average shows in the validation
    _run(tmp_path, "plain_clean", bn_recalibration_batches=0)
    _run(tmp_path, "plain_corrupted", {"corrupt": True}, bn_recalibration_batches=0)
    assert read_history(tmp_path / "plain_clean/dvclive", "val/mse") != \
        read_history(tmp_path / "plain_corrupted/dvclive", "val/mse")


def test_a_task_without_batchnorm_inputs_validates_on_the_running_averages(tmp_path):
    _run(tmp_path, "nohook", {"hook": False})
    _run(tmp_path, "off", bn_recalibration_batches=0)
    assert read_history(tmp_path / "nohook/dvclive", "val/mse") == read_history(tmp_path / "off/dvclive", "val/mse")


class Kill(BNRegression):
    def training_step(self, batch, step):
        if step == 3:
            raise RuntimeError("simulated kill")
        return super().training_step(batch, step)


def test_precise_bn_run_resumed_after_a_kill_equals_the_uninterrupted_run(tmp_path):
    full = _run(tmp_path, "full")
    seed_everything(0)
    with pytest.raises(RuntimeError, match="simulated kill"):
        Trainer(Kill(), _cfg(), tmp_path / "split", Noisy(), Noisy(8), progress=False).fit()
    seed_everything(0)
    resumed = BNRegression()
    Trainer(resumed, _cfg(), tmp_path / "split", Noisy(), Noisy(8), resume=True, progress=False).fit()
    for k, v in full.net.state_dict().items():
        assert torch.equal(v, resumed.net.state_dict()[k]), k
    assert read_history(tmp_path / "full/dvclive", "val/mse") == read_history(tmp_path / "split/dvclive", "val/mse")
    a = load_checkpoint(tmp_path / "full/checkpoints/best.pt")["modules"]["net"]
    b = load_checkpoint(tmp_path / "split/checkpoints/best.pt")["modules"]["net"]
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_precise_bn_under_a_weight_average_validates_the_averaged_weights_own_statistics(tmp_path):
    # the recalibration runs inside the EMA swap: best.pt holds the averaged weights with the
    # statistics averaged over the fixed batches for those weights, not training's running ones
    _run(tmp_path, "ema", ema_decay=0.9)
    best = load_checkpoint(tmp_path / "ema/checkpoints/best.pt")["modules"]["net"]
    assert int(best["1.num_batches_tracked"]) == 3
    seed_everything(0)
    probe = BNRegression()
    probe.net.load_state_dict(best)
    probe.net.eval()
    data = Noisy()
    batches = [torch.stack([data[i]["x"] for i in idx])
               for idx in [calibration_indices(len(data), 5, 12)[k:k + 4] for k in range(0, 12, 4)]]
    with recalibrated_batchnorm({"net": probe.net}, ({"net": x} for x in batches)):
        recalibrated = {k: v.clone() for k, v in probe.net.state_dict().items()}
    for k in ("1.running_mean", "1.running_var"):
        assert torch.equal(recalibrated[k], best[k]), k


class NestedBNRegression(BNRegression):
    """BNRegression with its BatchNorm inside a front block ("net.0"), and a hook that names
    either the whole net or that block."""

    def __init__(self, hook_name: str = "net"):
        super().__init__()
        self.net = nn.Sequential(nn.Sequential(nn.Conv2d(1, 3, 3, padding=1), nn.BatchNorm2d(3)),
                                 nn.ReLU(), nn.Conv2d(3, 1, 1))
        self.hook_name = hook_name

    def batchnorm_inputs(self, batch):
        return {self.hook_name: batch["x"]}


def _nested(tmp_path, name, hook_name):
    seed_everything(0)
    task = NestedBNRegression(hook_name)
    Trainer(task, _cfg(), tmp_path / name, Noisy(), Noisy(8), progress=False).fit()
    return read_history(tmp_path / name / "dvclive", "val/mse"), load_checkpoint(tmp_path / name / "checkpoints/best.pt")


def test_precise_bn_on_the_sub_module_that_holds_the_batchnorms_equals_the_whole_module(tmp_path):
    # Monodepth2Task names "depth.encoder": running only the part of a net that holds its
    # BatchNorms must give the same statistics, so the same validations and best.pt, bit for bit
    whole, whole_best = _nested(tmp_path, "whole", "net")
    front, front_best = _nested(tmp_path, "front", "net.0")
    assert whole == front
    for k, v in whole_best["modules"]["net"].items():
        assert torch.equal(v, front_best["modules"]["net"][k]), k
    assert int(front_best["modules"]["net"]["0.1.num_batches_tracked"]) == 3


@pytest.mark.parametrize("hook_name, message", [("net.7", "module 'net' has no sub-module '7'"),
                                                ("other.0", "module 'other' is not in modules")])
def test_precise_bn_names_a_module_the_task_does_not_have(tmp_path, hook_name, message):
    with pytest.raises(KeyError, match=message):
        _nested(tmp_path, "bad", hook_name)


class BothNames(NestedBNRegression):
    def batchnorm_inputs(self, batch):
        return {"net": batch["x"], "net.0": batch["x"]}


def test_precise_bn_refuses_a_module_and_its_own_sub_module(tmp_path):
    # both would recalibrate the same BatchNorms, which would then see every batch twice
    seed_everything(0)
    with pytest.raises(KeyError, match="names 'net' and its sub-module 'net.0'"):
        Trainer(BothNames(), _cfg(), tmp_path / "both", Noisy(), Noisy(8), progress=False).fit()


def test_the_calibration_loader_gives_the_batches_the_engine_averages_over(tmp_path):
    # bench/bench_validation.py and scripts/diagnose_depth.py rebuild the engine's calibration
    # batches with build_calibration_loader: they must be the same samples, seeded the same way
    from stages.training.data import build_calibration_loader

    seed_everything(0)
    trainer = Trainer(BNRegression(), _cfg(), tmp_path / "run", Noisy(), Noisy(8), progress=False)
    trainer.fit()
    rebuilt = list(build_calibration_loader(Noisy(), 3, 4, 5))  # _cfg: 3 batches of 4, seed 5
    assert len(trainer._calibration_batches) == len(rebuilt) == 3
    for a, b in zip(trainer._calibration_batches, rebuilt):
        assert torch.equal(a["x"], b["x"])

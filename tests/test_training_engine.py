"""The training engine on toy tasks: resume equals an uninterrupted run, non-finite losses,
model selection, schedules, mixed precision, frozen modules, DVCLive logs, errors.

The toy GAN below has what the depth methods need: two optimisers (G, D) with D's loss a
callable on detached fakes, per-group lr / weight decay, a frozen module (a fixed "teacher",
like the day prior), dropout (training RNG), a pool of past fakes drawn at random and an EWMA
(task extra state), and per-sample noise in the dataset (per-sample seeding)."""
from __future__ import annotations

import hashlib
import subprocess
import sys
import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import Dataset

from stages.config import ConfigError, build
from stages.training import (CheckpointError, NonFiniteLossError, TaskBase, TrainConfig, Trainer,
                             load_checkpoint, lr_factor, read_history, seed_everything)


class ToyData(Dataset):
    """n tiny single-channel images; each read adds noise from the global torch RNG."""

    def __init__(self, n: int = 12, size: int = 8, name: str = "toy_train"):
        self.x = torch.randn(n, 1, size, size, generator=torch.Generator().manual_seed(1))
        self.name = name

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict:
        return {"x": self.x[i] + 0.01 * torch.randn_like(self.x[i]), "seq": f"s{i}"}


class ToyGAN(TaskBase):
    selection_metric = "mse"

    def __init__(self, dropout: float = 0.1, crash_at: int | None = None, nan_from: int | None = None,
                 nan_until: int | None = None, val_script: list[float] | None = None,
                 width: int = 4, on_step=None, amp_probe: bool = False, pool_size: int = 4):
        super().__init__()
        self.gen = nn.Sequential(nn.Conv2d(1, width, 3, padding=1), nn.LeakyReLU(0.2),
                                 nn.Dropout2d(dropout), nn.Conv2d(width, 1, 3, padding=1))
        self.disc = nn.Sequential(nn.Conv2d(1, 4, 3, stride=2), nn.LeakyReLU(0.2), nn.Conv2d(4, 1, 3))
        self.teacher = nn.Conv2d(1, 1, 3, padding=1)
        self.crash_at, self.nan_from, self.nan_until = crash_at, nan_from, nan_until
        self.val_script, self.val_calls, self.val_snapshots = val_script, 0, {}
        self.on_step, self.amp_probe, self.seen_dtype = on_step, amp_probe, None
        self.ewma, self.pool, self.pool_size = 0.0, [], pool_size

    def modules(self):
        return {"gen": self.gen, "disc": self.disc, "teacher": self.teacher}

    def frozen_modules(self):
        return {"teacher"}

    def param_groups(self):
        return {"G": [{"params": self.gen[0].parameters()},
                      {"params": self.gen[3].parameters(), "lr": 2e-3, "weight_decay": 3e-4,
                       "name": "head"}],
                "D": [{"params": self.disc.parameters()}]}

    def hparams(self):
        return {"adv_weight": 0.01}

    def training_step(self, batch, step):
        if self.on_step is not None:
            self.on_step(step)
        if step == self.crash_at:
            raise RuntimeError("simulated kill")
        x = batch["x"]
        target = self.nets["teacher"](x)
        fake = self.nets["gen"](x)
        if self.amp_probe:
            self.seen_dtype = fake.dtype
        recon = F.mse_loss(fake.float(), target.float())
        adv = ((self.nets["disc"](fake) - 1) ** 2).mean()
        self.ewma = 0.9 * self.ewma + 0.1 * float(recon.detach())
        loss_g = recon + 0.01 * (1.0 + self.ewma) * adv
        if self.nan_from is not None and step >= self.nan_from and (self.nan_until is None or step < self.nan_until):
            loss_g = loss_g * float("nan")
        self.pool = (self.pool + [fake.detach().clone()])[-self.pool_size:]
        pick = self.pool[int(torch.randint(len(self.pool), ()))]

        def loss_d():
            disc = self.nets["disc"]
            return ((disc(target) - 1) ** 2).mean() + (disc(pick) ** 2).mean()

        return {"G": loss_g, "D": loss_d, "recon": recon.detach()}

    def validate(self, val_batches):
        errs = [F.mse_loss(self.nets["gen"](b["x"]), self.nets["teacher"](b["x"])).item() for b in val_batches]
        self.val_calls += 1
        if self.val_script is not None:
            value = self.val_script[self.val_calls - 1]
            self.val_snapshots[self.val_calls] = {k: v.clone() for k, v in self.gen.state_dict().items()}
            return {"mse": value, "real_mse": sum(errs) / len(errs)}
        return {"mse": sum(errs) / len(errs)}

    def extra_state(self):
        return {"ewma": self.ewma, "pool": list(self.pool)}

    def load_extra_state(self, state):
        self.ewma, self.pool = state["ewma"], list(state["pool"])


def make_cfg(**kw) -> TrainConfig:
    base = dict(seed=7, max_steps=8, batch_size=3, lr=1e-3, ckpt_every=2, log_every=1, device="cpu",
                schedule="step", step_at=[4], gamma=0.5, grad_clip=5.0)
    base.update(kw)
    return build(TrainConfig, base, "train")


def new_task(**kw) -> ToyGAN:
    seed_everything(0)
    return ToyGAN(**kw)


def states(task: ToyGAN) -> dict[str, torch.Tensor]:
    return {f"{m}.{k}": v for m, mod in task.modules().items() for k, v in mod.state_dict().items()}


class MemoryLogger:
    def __init__(self):
        self.rows: list[tuple[int, dict]] = []
        self.started = []

    def start(self, resume_step):
        self.started.append(resume_step)

    def log(self, values, step):
        self.rows.append((step, dict(values)))

    def end(self):
        pass


def sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ----------------------------------------------------------------------------- resume

def test_resume_after_kill_equals_uninterrupted_run(tmp_path):
    # log_every=3 with a checkpoint at step 4: the running log window must be restored too
    cfg = make_cfg(val_every=3, log_every=3, ckpt_every=4)
    val = ToyData(4, name="toy_val")
    full = new_task()
    Trainer(full, cfg, tmp_path / "full", ToyData(), val, progress=False).fit()

    killed = new_task(crash_at=6)
    with pytest.raises(RuntimeError, match="simulated kill"):
        Trainer(killed, cfg, tmp_path / "split", ToyData(), val, progress=False).fit()
    assert load_checkpoint(tmp_path / "split/checkpoints/last.pt")["step"] == 4
    resumed = new_task()  # a fresh process: new objects, weights re-initialised
    summary = Trainer(resumed, cfg, tmp_path / "split", ToyData(), val, resume=True, progress=False).fit()
    assert summary["start_step"] == 4 and summary["steps"] == 8

    a, b = states(full), states(resumed)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    ca = load_checkpoint(tmp_path / "full/checkpoints/last.pt")
    cb = load_checkpoint(tmp_path / "split/checkpoints/last.pt")
    for name in ("G", "D"):
        sa, sb = ca["optimizers"][name]["state"], cb["optimizers"][name]["state"]
        for i in sa:
            for k in ("exp_avg", "exp_avg_sq"):
                assert torch.equal(sa[i][k], sb[i][k])
    assert full.ewma == resumed.ewma
    assert ca["best"] == cb["best"]

    # the DVCLive step axis continues: each log step once, the step-6 row written before
    # the kill (never checkpointed) was replaced, and the values match the full run
    for name in ("train/G", "train/recon", "lr/G/head", "lr/D"):
        hist_full = read_history(tmp_path / "full/dvclive", name)
        hist_split = read_history(tmp_path / "split/dvclive", name)
        assert [s for s, _ in hist_split] == [3, 6, 8], name
        assert hist_split == hist_full, name
    assert [s for s, _ in read_history(tmp_path / "split/dvclive", "val/mse")] == [3, 6, 8]


def test_resume_true_without_checkpoint_starts_fresh_and_explicit_missing_path_fails(tmp_path):
    cfg = make_cfg(max_steps=2)
    s = Trainer(new_task(), cfg, tmp_path / "a", ToyData(), resume=True, logger="none", progress=False).fit()
    assert s["start_step"] == 0 and s["resumed_from"] is None
    missing = tmp_path / "nowhere" / "last.pt"
    with pytest.raises(CheckpointError, match=f"resume checkpoint not found: {missing}"):
        Trainer(new_task(), cfg, tmp_path / "b", ToyData(), resume=missing, logger="none",
                progress=False).fit()


def test_resume_refuses_incompatible_checkpoint(tmp_path):
    cfg = make_cfg(max_steps=2)
    Trainer(new_task(), cfg, tmp_path, ToyData(), logger="none", progress=False).fit()
    last = tmp_path / "checkpoints" / "last.pt"
    before = sha(last)
    with pytest.raises(CheckpointError, match=r"(?s)cannot resume from .*last\.pt.*gen\.0\.weight: shape "
                                              r"\(4, 1, 3, 3\) in the checkpoint, \(6, 1, 3, 3\)"):
        Trainer(new_task(width=6), cfg, tmp_path, ToyData(), resume=True, logger="none", progress=False).fit()
    with pytest.raises(CheckpointError, match=r"engine\.lr: 0\.001 in the checkpoint, 0\.002 now"):
        Trainer(new_task(), make_cfg(max_steps=2, lr=2e-3), tmp_path, ToyData(), resume=True,
                logger="none", progress=False).fit()
    task = new_task()
    task.hparams = lambda: {"adv_weight": 0.1}
    with pytest.raises(CheckpointError, match="task hparam adv_weight: 0.01 in the checkpoint, 0.1 now"):
        Trainer(task, cfg, tmp_path, ToyData(), resume=True, logger="none", progress=False).fit()
    assert sha(last) == before
    # keys that do not change the trajectory may change: train further with more steps
    s = Trainer(new_task(), make_cfg(max_steps=3, log_every=5, ckpt_every=1), tmp_path, ToyData(),
                resume=True, logger="none", progress=False).fit()
    assert (s["start_step"], s["steps"]) == (2, 3)


def test_resume_from_best_checkpoint_is_refused(tmp_path):
    cfg = make_cfg(max_steps=2)
    Trainer(new_task(), cfg, tmp_path, ToyData(), ToyData(2), logger="none", progress=False).fit()
    with pytest.raises(CheckpointError, match="'best' checkpoint"):
        Trainer(new_task(), cfg, tmp_path / "x", ToyData(), resume=tmp_path / "checkpoints/best.pt",
                logger="none", progress=False).fit()


# ----------------------------------------------------------------------------- non-finite losses

def test_nan_losses_skip_steps_then_fail_keeping_last_good_checkpoint(tmp_path):
    last = tmp_path / "checkpoints" / "last.pt"
    seen = {}

    def on_step(step):
        if step == 3:  # the checkpoint of step 2 is on disk: remember it
            seen["sha"] = sha(last)

    task = new_task(nan_from=3, on_step=on_step)
    cfg = make_cfg(max_steps=10, ckpt_every=2, max_bad_steps=3)
    with pytest.raises(NonFiniteLossError, match=r"loss 'G' was nan at step 5: 3 consecutive non-finite "
                                                 r"steps \(engine.max_bad_steps=3\)"):
        Trainer(task, cfg, tmp_path, ToyData(), logger="none", progress=False).fit()
    assert sha(last) == seen["sha"]
    assert load_checkpoint(last)["step"] == 2
    for v in states(task).values():
        assert torch.isfinite(v).all()


def test_isolated_nan_step_is_skipped_and_training_goes_on(tmp_path):
    task = new_task(dropout=0.0, nan_from=2, nan_until=3)
    logger = MemoryLogger()
    before = states(new_task(dropout=0.0))
    s = Trainer(task, make_cfg(max_steps=5), tmp_path, ToyData(), logger=logger, progress=False).fit()
    assert s["bad_steps"] == 1 and s["steps"] == 5
    after = states(task)
    assert not torch.equal(before["gen.0.weight"], after["gen.0.weight"])
    assert all(torch.isfinite(v).all() for v in after.values())
    bad = {step: row["train/bad_steps"] for step, row in logger.rows}
    assert bad[2] == 0 and bad[3] == 1 and bad[5] == 1
    assert "train/G" not in dict(logger.rows)[3]  # the skipped step leaves no loss mean


# ----------------------------------------------------------------------------- selection

@pytest.mark.parametrize("mode, script, best_call", [("min", [3.0, 1.0, 2.0], 2), ("max", [1.0, 3.0, 2.0], 2),
                                                     ("min", [1.0, 2.0, 0.5], 3)])
def test_best_checkpoint_follows_the_selection_metric(tmp_path, mode, script, best_call):
    task = new_task(val_script=script)
    task.selection_mode = mode
    s = Trainer(task, make_cfg(max_steps=6, val_every=2), tmp_path, ToyData(), ToyData(3, name="v"),
                logger="none", progress=False).fit()
    best = load_checkpoint(tmp_path / "checkpoints/best.pt")
    assert best["kind"] == "best" and best["step"] == 2 * best_call
    assert best["best"] == {"metric": "mse", "mode": mode, "value": script[best_call - 1], "step": 2 * best_call,
                            "validation": {"images": 3}}
    assert s["best"] == best["best"]
    for k, v in task.val_snapshots[best_call].items():
        assert torch.equal(best["modules"]["gen"][k], v)
    assert "optimizers" not in best


@pytest.mark.parametrize("same_set", [True, False])
def test_a_resume_on_another_validation_set_starts_the_best_score_afresh(tmp_path, same_set):
    # the first run's best (1.0, step 2) was measured on subset "a"; the resumed run scores worse
    first = Trainer(new_task(val_script=[1.0, 1.5]), make_cfg(max_steps=4, val_every=2), tmp_path, ToyData(),
                    ToyData(3, name="v"), logger="none", progress=False, val_settings={"subset": "a"}).fit()
    assert first["best"]["step"] == 2
    again = Trainer(new_task(val_script=[5.0, 4.0]), make_cfg(max_steps=8, val_every=2), tmp_path, ToyData(),
                    ToyData(3, name="v"), resume=True, logger="none", progress=False,
                    val_settings={"subset": "a" if same_set else "b"}).fit()
    best = load_checkpoint(tmp_path / "checkpoints/best.pt")
    if same_set:
        assert again["best"]["step"] == best["step"] == 2 and again["best"]["value"] == 1.0
    else:  # 4.0 on subset b is not compared with 1.0 on subset a
        assert again["best"] == best["best"] == {"metric": "mse", "mode": "min", "value": 4.0, "step": 8,
                                                 "validation": {"images": 3, "subset": "b"}}
        assert best["step"] == 8


def test_a_best_checkpoint_written_after_last_pt_is_kept_on_resume(tmp_path):
    # killed at step 6 after validating it (best.pt at 6) but before last.pt reached it (at 4): the
    # resumed run validates again only at 8, worse, so best.pt and the record both stay at step 6
    val = ToyData(3, name="v")
    with pytest.raises(RuntimeError, match="simulated kill"):
        Trainer(new_task(val_script=[2.0, 1.0], crash_at=6), make_cfg(val_every=3, ckpt_every=4), tmp_path,
                ToyData(), val, logger="none", progress=False).fit()
    assert load_checkpoint(tmp_path / "checkpoints/last.pt")["best"]["step"] == 3
    assert load_checkpoint(tmp_path / "checkpoints/best.pt")["step"] == 6
    s = Trainer(new_task(val_script=[3.0]), make_cfg(val_every=0, ckpt_every=4), tmp_path, ToyData(), val,
                resume=True, logger="none", progress=False).fit()
    best = load_checkpoint(tmp_path / "checkpoints/best.pt")
    assert s["best"] == best["best"] and best["step"] == s["best"]["step"] == 6 and s["best"]["value"] == 1.0


def test_a_resume_from_another_runs_last_pt_ignores_the_best_pt_in_out_dir(tmp_path):
    # out_dir holds an unrelated run's best.pt (0.1 at step 6); resuming run A's last.pt (step 4)
    # must not adopt it
    val = ToyData(3, name="v")
    Trainer(new_task(val_script=[1.0, 0.5, 0.1]), make_cfg(max_steps=6, val_every=2), tmp_path / "b", ToyData(), val,
            logger="none", progress=False).fit()
    Trainer(new_task(val_script=[1.0, 2.0]), make_cfg(max_steps=4, val_every=2), tmp_path / "a", ToyData(), val,
            logger="none", progress=False).fit()
    s = Trainer(new_task(val_script=[0.7, 0.6]), make_cfg(max_steps=8, val_every=2), tmp_path / "b", ToyData(), val,
                resume=tmp_path / "a/checkpoints/last.pt", logger="none", progress=False).fit()
    assert s["best"]["step"] == 8 and s["best"]["value"] == 0.6
    assert load_checkpoint(tmp_path / "b/checkpoints/best.pt")["step"] == 8


def test_a_resume_with_no_step_left_reports_the_finished_run(tmp_path):
    cfg = make_cfg(max_steps=4, val_every=2)
    done = Trainer(new_task(), cfg, tmp_path, ToyData(), ToyData(3, name="v"), logger="none", progress=False).fit()
    again = Trainer(new_task(), cfg, tmp_path, ToyData(), ToyData(3, name="v"), resume=True, logger="none",
                    progress=False).fit()
    assert again["start_step"] == again["steps"] == 4
    assert again["val_metrics"] == done["val_metrics"] is not None
    assert again["last_losses"] == done["last_losses"] and {"G", "D", "recon"} <= set(done["last_losses"])
    assert again["best"] == done["best"]


def test_selection_metric_missing_from_validation_is_an_error(tmp_path):
    task = new_task()
    task.selection_metric = "abs_rel"
    with pytest.raises(KeyError, match=r"selection metric 'abs_rel' is not among the validation metrics \['mse'\]"):
        Trainer(task, make_cfg(max_steps=2), tmp_path, ToyData(), ToyData(2), logger="none", progress=False).fit()


def test_validation_does_not_change_the_training_trajectory(tmp_path):
    a, b = new_task(), new_task()
    Trainer(a, make_cfg(max_steps=4), tmp_path / "a", ToyData(), logger="none", progress=False).fit()
    Trainer(b, make_cfg(max_steps=4, val_every=1), tmp_path / "b", ToyData(), ToyData(3), logger="none",
            progress=False).fit()
    for k, v in states(a).items():
        assert torch.equal(v, states(b)[k]), k


class CountingData(ToyData):
    """ToyData that counts its reads."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.reads = 0

    def __getitem__(self, i: int) -> dict:
        self.reads += 1
        return super().__getitem__(i)


@pytest.mark.parametrize("limit, reads", [(None, 3), (0, 4 * 3)])
def test_validation_set_is_read_once_when_it_fits_and_validates_the_same(tmp_path, monkeypatch, limit, reads):
    # the per-sample seeding makes each validation sample a fixed function of its index, so the
    # batches kept in memory after the first validation are those a fresh read would give
    from stages.training import engine

    ref_task, ref_val = new_task(), CountingData(3)
    monkeypatch.setattr(engine, "VALIDATION_CACHE_BYTES", 0)  # the reference reads every time
    ref_log = MemoryLogger()
    Trainer(ref_task, make_cfg(val_every=2), tmp_path / "ref", ToyData(), ref_val, logger=ref_log, progress=False).fit()
    if limit is None:
        monkeypatch.undo()
    task, val = new_task(), CountingData(3)
    log = MemoryLogger()
    Trainer(task, make_cfg(val_every=2), tmp_path / "run", ToyData(), val, logger=log, progress=False).fit()
    assert ref_val.reads == 4 * 3 and val.reads == reads  # four validations of three samples
    vals = [(s, r["val/mse"]) for s, r in log.rows if "val/mse" in r]
    assert len(vals) == 4 and vals == [(s, r["val/mse"]) for s, r in ref_log.rows if "val/mse" in r]
    for k, v in states(ref_task).items():
        assert torch.equal(v, states(task)[k]), k


class WritesIntoItsBatches(ToyGAN):
    """A task whose validation scales its batch in place after scoring it."""

    def validate(self, val_batches):
        def scaled():
            for b in val_batches:
                yield b
                b["x"].mul_(2.0)
        return super().validate(scaled())


def test_a_task_writing_into_its_validation_batches_does_not_change_later_validations(tmp_path, monkeypatch):
    from stages.training import engine

    logs = {}
    for name, limit in (("cached", engine.VALIDATION_CACHE_BYTES), ("read", 0)):
        monkeypatch.setattr(engine, "VALIDATION_CACHE_BYTES", limit)
        seed_everything(0)
        logs[name] = MemoryLogger()
        Trainer(WritesIntoItsBatches(), make_cfg(val_every=2), tmp_path / name, ToyData(), ToyData(3),
                logger=logs[name], progress=False).fit()
    vals = {k: [r["val/mse"] for _, r in v.rows if "val/mse" in r] for k, v in logs.items()}
    assert len(vals["cached"]) == 4 and vals["cached"] == vals["read"]


# ----------------------------------------------------------------------------- weight average

def test_ema_decay_warms_up_to_its_target():
    from stages.training.engine import ema_decay_at

    assert ema_decay_at(0.99, 1) == pytest.approx(0.1)
    assert ema_decay_at(0.99, 11) == pytest.approx(11 / 20)
    assert ema_decay_at(0.99, 10_000) == 0.99


def test_weight_average_known_values_and_swap_restores_bit_for_bit():
    from stages.training.engine import WeightAverage

    net = nn.Sequential(nn.Linear(2, 2), nn.BatchNorm1d(2))
    with torch.no_grad():
        net[0].weight.fill_(1.0)
    ema = WeightAverage({"net": net}, 0.5)
    start = {k: v.clone() for k, v in net.state_dict().items()}
    with torch.no_grad():
        net[0].weight.fill_(3.0)
    net[1].num_batches_tracked.fill_(7)
    ema.update()  # decay min(0.5, 1 / 10) = 0.1: 0.1 * 1 + 0.9 * 3
    assert torch.allclose(ema.shadow["net"]["0.weight"], torch.full((2, 2), 2.8))
    assert int(ema.shadow["net"]["1.num_batches_tracked"]) == 7  # integer buffers are copied
    assert torch.equal(ema.shadow["net"]["0.bias"], start["0.bias"])  # unchanged parameters stay
    trained = {k: v.clone() for k, v in net.state_dict().items()}
    with ema.swapped_in():
        assert torch.allclose(net[0].weight, torch.full((2, 2), 2.8))
    for k, v in net.state_dict().items():
        assert torch.equal(v, trained[k]), k
    with pytest.raises(ValueError, match="ema decay"):
        WeightAverage({"net": net}, 1.0)


def test_ema_best_checkpoint_holds_the_averaged_weights_and_resume_is_exact(tmp_path):
    cfg = make_cfg(val_every=2, ckpt_every=4, ema_decay=0.9)
    val = ToyData(4, name="toy_val")
    full = new_task(dropout=0.0)
    Trainer(full, cfg, tmp_path / "full", ToyData(), val, logger="none", progress=False).fit()
    last = load_checkpoint(tmp_path / "full/checkpoints/last.pt")
    assert last["ema"]["updates"] == 8 and set(last["ema"]["shadow"]) == {"gen", "disc"}  # not the frozen teacher
    # last.pt keeps both: the trained weights (to go on training) and their average
    assert not torch.equal(last["modules"]["gen"]["0.weight"], last["ema"]["shadow"]["gen"]["0.weight"])
    # one validation, at the end: best.pt is the average at that step, not the trained weights
    Trainer(new_task(dropout=0.0), make_cfg(max_steps=4, val_every=4, ema_decay=0.9), tmp_path / "once",
            ToyData(), val, logger="none", progress=False).fit()
    once_best = load_checkpoint(tmp_path / "once/checkpoints/best.pt")
    once_last = load_checkpoint(tmp_path / "once/checkpoints/last.pt")
    assert once_best["step"] == 4
    for n in ("gen", "disc"):
        for k, v in once_last["ema"]["shadow"][n].items():
            assert torch.equal(once_best["modules"][n][k], v), (n, k)
    assert not torch.equal(once_best["modules"]["gen"]["0.weight"], once_last["modules"]["gen"]["0.weight"])

    killed = new_task(dropout=0.0, crash_at=6)
    with pytest.raises(RuntimeError, match="simulated kill"):
        Trainer(killed, cfg, tmp_path / "split", ToyData(), val, logger="none", progress=False).fit()
    resumed = new_task(dropout=0.0)
    Trainer(resumed, cfg, tmp_path / "split", ToyData(), val, resume=True, logger="none", progress=False).fit()
    split = load_checkpoint(tmp_path / "split/checkpoints/last.pt")
    for n in ("gen", "disc"):
        for k, v in last["ema"]["shadow"][n].items():
            assert torch.equal(split["ema"]["shadow"][n][k], v), (n, k)
    assert split["best"] == last["best"]
    # a run with another ema_decay (here none) cannot resume it: the continuation would differ
    with pytest.raises(CheckpointError, match="ema_decay"):
        Trainer(new_task(dropout=0.0), make_cfg(val_every=2, ckpt_every=4, max_steps=10), tmp_path / "split",
                ToyData(), val, resume=True, logger="none", progress=False).fit()


# ----------------------------------------------------------------------------- schedules, config

def test_lr_factor_known_values():
    step = make_cfg(max_steps=10, schedule="step", step_at=[3, 6], gamma=0.5)
    assert [lr_factor(step, s) for s in range(8)] == [1, 1, 1, 0.5, 0.5, 0.5, 0.25, 0.25]
    cos = make_cfg(max_steps=10, schedule="cosine", step_at=[], warmup_steps=2, min_lr_ratio=0.1)
    assert lr_factor(cos, 0) == pytest.approx(0.5)
    assert lr_factor(cos, 1) == pytest.approx(1.0)
    assert lr_factor(cos, 2) == pytest.approx(1.0)
    assert lr_factor(cos, 6) == pytest.approx(0.1 + 0.9 * 0.5)  # half-way through the cosine
    assert lr_factor(cos, 10) == pytest.approx(0.1)
    const = make_cfg(schedule="constant", step_at=[])
    assert lr_factor(const, 0) == lr_factor(const, 999) == 1.0


def test_applied_learning_rates_follow_schedule_and_group_overrides(tmp_path):
    logger = MemoryLogger()
    Trainer(new_task(), make_cfg(max_steps=6, step_at=[2, 4]), tmp_path, ToyData(), logger=logger,
            progress=False).fit()
    rows = dict(logger.rows)
    # the value logged at step n (completed) is the lr used by step n - 1
    assert [rows[n]["lr/G/0"] for n in range(1, 7)] == pytest.approx([1e-3, 1e-3, 5e-4, 5e-4, 2.5e-4, 2.5e-4])
    assert [rows[n]["lr/G/head"] for n in range(1, 7)] == pytest.approx([2e-3, 2e-3, 1e-3, 1e-3, 5e-4, 5e-4])
    assert rows[6]["lr/D"] == pytest.approx(2.5e-4)
    ck = load_checkpoint(tmp_path / "checkpoints/last.pt")
    assert [g["weight_decay"] for g in ck["optimizers"]["G"]["param_groups"]] == [0.0, 3e-4]


def test_config_errors_name_the_key():
    with pytest.raises(ConfigError, match=r"train\.step_at: schedule 'step' needs at least one milestone"):
        build(TrainConfig, {"schedule": "step"}, "train")
    with pytest.raises(ConfigError, match=r"train\.step_at: \[5, 3\] must be strictly increasing"):
        build(TrainConfig, {"schedule": "step", "step_at": [5, 3]}, "train")
    with pytest.raises(ConfigError, match=r"train\.optimizer: 'sgd' is not one of"):
        build(TrainConfig, {"optimizer": "sgd"}, "train")
    with pytest.raises(ConfigError, match=r"train\.warmup_steps: 10 must be below max_steps \(10\)"):
        build(TrainConfig, {"warmup_steps": 10, "max_steps": 10}, "train")
    with pytest.raises(ConfigError, match=r"train\.max_steps: 0 must be greater than 0"):
        build(TrainConfig, {"max_steps": 0}, "train")


# ----------------------------------------------------------------------------- datasets, tasks

def test_empty_training_dataset_is_named_in_the_error(tmp_path):
    with pytest.raises(ValueError, match=r"training dataset 'night_train' \(ToyData\) is empty"):
        Trainer(new_task(), make_cfg(), tmp_path, ToyData(0, name="night_train"))
    with pytest.raises(ValueError, match=r"validation dataset 'night_val' \(ToyData\) is empty"):
        Trainer(new_task(), make_cfg(), tmp_path, ToyData(), ToyData(0, name="night_val"))


def test_frozen_module_stays_fixed_and_out_of_optimisers(tmp_path):
    task = new_task()
    teacher0 = {k: v.clone() for k, v in task.teacher.state_dict().items()}
    gen0 = task.gen[0].weight.detach().clone()
    Trainer(task, make_cfg(max_steps=3), tmp_path, ToyData(), logger="none", progress=False).fit()
    assert all(not p.requires_grad for p in task.teacher.parameters())
    assert not task.teacher.training and task.gen.training
    for k, v in task.teacher.state_dict().items():
        assert torch.equal(v, teacher0[k])
    assert not torch.equal(task.gen[0].weight, gen0)
    assert "teacher" in load_checkpoint(tmp_path / "checkpoints/last.pt")["modules"]

    bad = new_task()
    bad.param_groups = lambda: {"G": [{"params": bad.teacher.parameters()}]}
    with pytest.raises(ValueError, match=r"param group G\[0\] holds parameters of the frozen module 'teacher'"):
        Trainer(bad, make_cfg(), tmp_path / "b", ToyData(), logger="none", progress=False).fit()


def test_task_contract_errors(tmp_path):
    twice = new_task()
    twice.param_groups = lambda: {"G": [{"params": twice.gen.parameters()}],
                                  "D": [{"params": twice.gen[0].parameters()}]}
    with pytest.raises(ValueError, match="a parameter of module 'gen' is in optimiser 'G' and again in 'D'"):
        Trainer(twice, make_cfg(), tmp_path / "a", ToyData(), logger="none", progress=False).fit()

    no_d = new_task()
    step = no_d.training_step
    no_d.training_step = lambda b, s: {k: v for k, v in step(b, s).items() if k != "D"}
    with pytest.raises(KeyError, match=r"returned no loss for optimiser\(s\) \['D'\]"):
        Trainer(no_d, make_cfg(), tmp_path / "b", ToyData(), logger="none", progress=False).fit()

    with pytest.raises(TypeError, match="lacks"):
        Trainer(object(), make_cfg(), tmp_path / "c", ToyData())


def test_optimizer_skipped_with_none_is_not_updated(tmp_path):
    task = new_task()
    step = task.training_step
    task.training_step = lambda b, s: {**step(b, s), "D": None}
    d0 = {k: v.clone() for k, v in task.disc.state_dict().items()}
    Trainer(task, make_cfg(max_steps=2), tmp_path, ToyData(), logger="none", progress=False).fit()
    for k, v in task.disc.state_dict().items():
        assert torch.equal(v, d0[k])


# ----------------------------------------------------------------------------- precision, logs

def test_cpu_bfloat16_autocast_step(tmp_path, monkeypatch):
    from stages.depth import fused_inference

    monkeypatch.setattr(fused_inference, "bf16_supported", lambda: True)  # emulated where the CPU lacks it: slow, exact enough
    task = new_task(amp_probe=True)
    w0 = task.gen[0].weight.detach().clone()
    s = Trainer(task, make_cfg(max_steps=2, amp=True), tmp_path, ToyData(), logger="none", progress=False).fit()
    assert task.seen_dtype == torch.bfloat16
    assert task.gen[0].weight.dtype == torch.float32
    assert not torch.equal(task.gen[0].weight, w0)
    assert s["bad_steps"] == 0 and all(math.isfinite(v) for v in s["last_losses"].values())


def test_cpu_autocast_is_refused_without_native_bfloat16(tmp_path, monkeypatch):
    from stages.config import ConfigError
    from stages.depth import fused_inference

    monkeypatch.setattr(fused_inference, "bf16_supported", lambda: False)
    with pytest.raises(ConfigError, match=r"engine.amp: true .*no native.*set engine.amp=false"):
        Trainer(new_task(), make_cfg(max_steps=2, amp=True), tmp_path, ToyData(), logger="none", progress=False).fit()
    assert not (tmp_path / "checkpoints").exists()  # refused before anything was written


def test_dvclive_files_and_metric_names(tmp_path):
    Trainer(new_task(), make_cfg(max_steps=4, log_every=2, val_every=4), tmp_path, ToyData(), ToyData(2),
            progress=False).fit()
    live = tmp_path / "dvclive"
    metrics = (live / "metrics.json").read_text()
    assert '"step": 4' in metrics
    names = sorted(str(p.relative_to(live / "plots/metrics")) for p in (live / "plots/metrics").rglob("*.tsv"))
    assert names == sorted(["train/G.tsv", "train/D.tsv", "train/recon.tsv", "train/bad_steps.tsv",
                            "train/grad_norm/G.tsv", "train/grad_norm/D.tsv", "lr/G/0.tsv",
                            "lr/G/head.tsv", "lr/D.tsv", "val/mse.tsv"])
    assert (live / "plots/metrics/train/G.tsv").read_text().splitlines()[0] == "step\tG"
    assert [s for s, _ in read_history(live, "train/G")] == [2, 4]
    # a fresh (non-resumed) run in the same folder starts a new history
    Trainer(new_task(), make_cfg(max_steps=2, log_every=1), tmp_path, ToyData(), progress=False).fit()
    assert [s for s, _ in read_history(live, "train/G")] == [1, 2]


class ScaledTrainer(Trainer):
    """The CUDA float16 code path (GradScaler: scale, unscale, clip, step, update, state in
    the checkpoint) exercised on the CPU, without the float16 autocast itself."""

    def _make_scaler(self):
        return torch.amp.GradScaler("cpu", init_scale=2.0**10, growth_interval=2)


def test_gradscaler_path_matches_plain_steps_and_resumes(tmp_path):
    plain, scaled = new_task(dropout=0.0), new_task(dropout=0.0)
    cfg = make_cfg(max_steps=4, ckpt_every=2)
    Trainer(plain, cfg, tmp_path / "p", ToyData(), logger="none", progress=False).fit()
    ScaledTrainer(scaled, cfg, tmp_path / "s", ToyData(), logger="none", progress=False).fit()
    for k, v in states(plain).items():
        torch.testing.assert_close(states(scaled)[k], v, rtol=1e-5, atol=1e-6)
    ck = load_checkpoint(tmp_path / "s/checkpoints/last.pt")
    assert ck["scaler"]["scale"] == 2.0**12  # grown twice (every 2 finite steps)
    again = new_task(dropout=0.0)
    ScaledTrainer(again, make_cfg(max_steps=6, ckpt_every=2), tmp_path / "s", ToyData(), resume=True,
                  logger="none", progress=False).fit()
    assert load_checkpoint(tmp_path / "s/checkpoints/last.pt")["scaler"]["scale"] == 2.0**13


def test_fresh_start_removes_checkpoints_of_an_earlier_run(tmp_path):
    Trainer(new_task(), make_cfg(max_steps=2), tmp_path, ToyData(), ToyData(2), logger="none",
            progress=False).fit()
    assert (tmp_path / "checkpoints/best.pt").exists()
    crashing = new_task(crash_at=0)
    with pytest.raises(RuntimeError, match="simulated kill"):
        Trainer(crashing, make_cfg(max_steps=2), tmp_path, ToyData(), logger="none", progress=False).fit()
    assert not (tmp_path / "checkpoints/best.pt").exists()
    assert not (tmp_path / "checkpoints/last.pt").exists()


def test_deterministic_mode_is_switched_on_for_the_run_and_restored(tmp_path):
    seen = {}

    class Spy(ToyGAN):
        def training_step(self, batch, step):
            seen["deterministic"] = torch.are_deterministic_algorithms_enabled()
            seen["fill"] = torch.utils.deterministic.fill_uninitialized_memory
            return super().training_step(batch, step)

    before = (torch.are_deterministic_algorithms_enabled(), torch.utils.deterministic.fill_uninitialized_memory)
    seed_everything(0)
    Trainer(Spy(), make_cfg(max_steps=1, deterministic=True), tmp_path, ToyData(), logger="none", progress=False).fit()
    # deterministic kernels, but no NaN-fill of every new tensor (a debugging aid that costs ~8%)
    assert seen == {"deterministic": True, "fill": False}
    assert (torch.are_deterministic_algorithms_enabled(), torch.utils.deterministic.fill_uninitialized_memory) == before


def test_deterministic_mode_does_not_import_the_compiler(tmp_path):
    # torch.use_deterministic_algorithms imports torch._inductor (2.5-4 s per stage process)
    # only to set the compiler's flag; the engine sets the eager flag alone (same kernels)
    code = (
        "import sys, torch\n"
        "from stages.training.engine import set_deterministic_algorithms\n"
        "set_deterministic_algorithms(True, warn_only=True)\n"
        "assert torch.are_deterministic_algorithms_enabled()\n"
        "assert torch.is_deterministic_algorithms_warn_only_enabled()\n"
        "set_deterministic_algorithms(False, warn_only=False)\n"
        "assert not torch.are_deterministic_algorithms_enabled()\n"
        "print('inductor' if 'torch._inductor' in sys.modules else 'eager only')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parent.parent, check=True)
    assert out.stdout.strip() == "eager only"

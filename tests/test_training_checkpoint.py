"""Checkpoint files: atomic writes survive a crash mid-save, loads fail naming the file,
weights load into downstream modules, RNG states round-trip, DVCLive history truncation."""
from __future__ import annotations

import random

import numpy as np
import pytest
import torch
from torch import nn

from stages.training import CheckpointError, Trainer, load_checkpoint, load_weights, save_checkpoint
from stages.training.checkpoint import FORMAT, capture_rng, check_compatible, restore_rng
from stages.training.tracking import read_history, truncate_history
from test_training_engine import ToyData, make_cfg, new_task


def _state(value: float) -> dict:
    return {"format": FORMAT, "kind": "last", "step": 1, "modules": {"m": {"w": torch.full((3,), value)}}}


def _crashing_save():
    def fake(obj, f, *a, **kw):
        f.write(b"PK\x03\x04 half a checkpoint")
        raise OSError("disk full (simulated)")
    return fake


def test_crash_during_save_leaves_previous_file_intact(tmp_path, monkeypatch):
    path = tmp_path / "checkpoints" / "last.pt"
    save_checkpoint(path, _state(1.0))
    before = path.read_bytes()
    monkeypatch.setattr(torch, "save", _crashing_save())
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, _state(2.0))
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert [p.name for p in path.parent.iterdir()] == ["last.pt"]  # no temporary left behind
    assert torch.equal(load_checkpoint(path)["modules"]["m"]["w"], torch.ones(3))


def test_trainer_crash_during_checkpoint_keeps_last_good_one(tmp_path, monkeypatch):
    real = torch.save
    calls = {"n": 0}

    def second_save_crashes(obj, f, *a, **kw):
        calls["n"] += 1
        if calls["n"] == 2:
            f.write(b"partial")
            raise OSError("killed while saving (simulated)")
        return real(obj, f, *a, **kw)

    monkeypatch.setattr(torch, "save", second_save_crashes)
    with pytest.raises(OSError, match="killed while saving"):
        Trainer(new_task(), make_cfg(max_steps=6, ckpt_every=2), tmp_path, ToyData(), logger="none",
                progress=False).fit()
    monkeypatch.undo()
    assert load_checkpoint(tmp_path / "checkpoints/last.pt")["step"] == 2
    s = Trainer(new_task(), make_cfg(max_steps=6, ckpt_every=2), tmp_path, ToyData(), resume=True,
                logger="none", progress=False).fit()
    assert (s["start_step"], s["steps"]) == (2, 6)


def test_load_errors_name_the_file(tmp_path):
    missing = tmp_path / "none.pt"
    with pytest.raises(CheckpointError, match=f"checkpoint not found: {missing}"):
        load_checkpoint(missing)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(CheckpointError, match=f"corrupt or unreadable checkpoint {junk}"):
        load_checkpoint(junk)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(CheckpointError, match=f"{foreign} is not a nightsteps training checkpoint"):
        load_checkpoint(foreign)


def test_load_weights_into_downstream_modules(tmp_path):
    task = new_task()
    Trainer(task, make_cfg(max_steps=2), tmp_path, ToyData(), logger="none", progress=False).fit()
    gen = new_task().gen
    meta = load_weights(tmp_path / "checkpoints/last.pt", {"gen": gen})
    assert meta["step"] == 2
    for k, v in task.gen.state_dict().items():
        assert torch.equal(gen.state_dict()[k], v)
    with pytest.raises(CheckpointError, match=r"module 'depth' is not in the checkpoint \(it has \['disc', 'gen', 'teacher'\]\)"):
        load_weights(tmp_path / "checkpoints/last.pt", {"depth": nn.Linear(1, 1)})
    with pytest.raises(CheckpointError, match=r"gen\.0\.weight: shape \(4, 1, 3, 3\) in the checkpoint, \(5, 1, 3, 3\)"):
        load_weights(tmp_path / "checkpoints/last.pt", {"gen": new_task(width=5).gen})


def test_world_size_and_optimiser_mismatch_are_reported(tmp_path):
    state = {"modules": {"m": nn.Linear(2, 2).state_dict()}, "optimizers": {"G": {}}, "config": {},
             "task": {}, "world_size": 2}
    with pytest.raises(CheckpointError, match=r"(?s)optimisers \['G'\] in the checkpoint, \['D', 'G'\] here"
                                              r".*trained with world size 2, resumed with 1"):
        check_compatible(tmp_path / "x.pt", state, {"m": nn.Linear(2, 2)}, ["G", "D"], {}, (), {}, 1)


def test_rng_states_round_trip_through_a_weights_only_file(tmp_path):
    torch.manual_seed(5)
    np.random.seed(5)
    random.seed(5)
    np.random.randn()  # leaves a cached gaussian in numpy's legacy state
    save_checkpoint(tmp_path / "r.pt", {"format": FORMAT, "rng": capture_rng()})
    expected = (torch.rand(4), np.random.randn(4), [random.random() for _ in range(4)])
    restore_rng(load_checkpoint(tmp_path / "r.pt")["rng"])
    got = (torch.rand(4), np.random.randn(4), [random.random() for _ in range(4)])
    assert torch.equal(expected[0], got[0])
    assert np.array_equal(expected[1], got[1]) and expected[2] == got[2]


def test_truncate_history_drops_rows_after_the_step(tmp_path):
    d = tmp_path / "plots" / "metrics" / "train"
    d.mkdir(parents=True)
    (d / "G.tsv").write_text("step\tG\n1\t0.5\n2\t0.4\n3\t0.3\n")
    (d / "D.tsv").write_text("step\tD\n1\t0.9\n")
    assert truncate_history(tmp_path, 2) == 1
    assert read_history(tmp_path, "train/G") == [(1, 0.5), (2, 0.4)]
    assert read_history(tmp_path, "train/D") == [(1, 0.9)]
    assert truncate_history(tmp_path / "absent", 0) == 0

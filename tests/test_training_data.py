"""Data order of the training engine: a function of (seed, step, rank), restart-proof, the
same with or without worker processes, and sharded so the ranks' batches add up to the
single-process batch."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from stages.config import build
from stages.training import TrainConfig, build_loader, to_device
from stages.training.data import StepSampler, build_eval_loader, epoch_permutation


class Noisy(Dataset):
    """Sample i is (i, a random number drawn from the global torch RNG)."""

    def __init__(self, n: int):
        self.n = n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return {"i": i, "r": torch.rand(()), "np": float(np.random.rand())}


def cfg(**kw) -> TrainConfig:
    return build(TrainConfig, {"seed": 3, "batch_size": 2, "max_steps": 6, **kw}, "train")


def batches(loader):
    return [(b["i"].tolist(), b["r"].tolist(), b["np"].tolist()) for b in loader]


def test_epoch_permutation_is_a_function_of_seed_and_epoch():
    p = epoch_permutation(7, seed=1, epoch=0)
    assert sorted(p.tolist()) == list(range(7))
    assert np.array_equal(p, epoch_permutation(7, 1, 0))
    assert not np.array_equal(p, epoch_permutation(7, 1, 1))
    assert not np.array_equal(p, epoch_permutation(7, 2, 0))


def test_sampler_walks_concatenated_epoch_permutations():
    s = StepSampler(5, batch_size=2, seed=0, start_step=0, stop_step=5)
    items = list(s)
    assert len(items) == len(s) == 10
    assert [pos for pos, _ in items] == list(range(10))
    expected = np.concatenate([epoch_permutation(5, 0, 0), epoch_permutation(5, 0, 1)]).tolist()
    assert [i for _, i in items] == expected  # epoch 0 ends inside the batch of step 2


def test_ranks_share_out_the_single_process_batch():
    one = list(StepSampler(9, batch_size=6, seed=4, start_step=0, stop_step=3))
    r0 = list(StepSampler(9, batch_size=3, seed=4, start_step=0, stop_step=3, rank=0, world_size=2))
    r1 = list(StepSampler(9, batch_size=3, seed=4, start_step=0, stop_step=3, rank=1, world_size=2))
    for step in range(3):
        assert one[6 * step:6 * step + 6] == r0[3 * step:3 * step + 3] + r1[3 * step:3 * step + 3]
    with pytest.raises(ValueError, match="rank 2 outside world size 2"):
        StepSampler(9, 3, 0, 0, 1, rank=2, world_size=2)
    with pytest.raises(ValueError, match="at least one sample"):
        StepSampler(0, 3, 0, 0, 1)


def test_restarted_loader_continues_with_the_exact_batches_and_sample_randomness():
    full = batches(build_loader(Noisy(5), cfg()))
    assert len(full) == 6
    later = batches(build_loader(Noisy(5), cfg(), start_step=3))
    assert later == full[3:]
    # same index in another epoch gets other random draws (position, not index, seeds it)
    assert full[0] != batches(build_loader(Noisy(5), cfg(seed=4)))[0]


def test_worker_processes_give_the_same_batches():
    assert batches(build_loader(Noisy(5), cfg(num_workers=2))) == batches(build_loader(Noisy(5), cfg()))


def test_loading_in_the_main_process_leaves_global_rng_alone():
    torch.manual_seed(11)
    np.random.seed(11)
    expected = (torch.rand(3), np.random.rand(3))
    torch.manual_seed(11)
    np.random.seed(11)
    batches(build_loader(Noisy(5), cfg()))
    got = (torch.rand(3), np.random.rand(3))
    assert torch.equal(expected[0], got[0]) and np.array_equal(expected[1], got[1])


def test_eval_loader_is_in_order_and_complete():
    out = batches(build_eval_loader(Noisy(5), batch_size=2))
    assert [b[0] for b in out] == [[0, 1], [2, 3], [4]]
    assert out == batches(build_eval_loader(Noisy(5), batch_size=2))


def test_to_device_moves_tensors_and_keeps_strings():
    b = {"x": torch.zeros(2), "seq": ["a", "b"], "nest": (torch.ones(1), "f")}
    out = to_device(b, torch.device("cpu"))
    assert out["seq"] == ["a", "b"] and out["nest"][1] == "f" and isinstance(out["nest"], tuple)
    assert torch.equal(out["x"], b["x"])

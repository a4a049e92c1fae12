"""Deterministic, restart-proof data order for the training engine.

The training stream is the concatenation of per-epoch permutations of the dataset: stream
position ``p`` lies in epoch ``e = p // N`` at offset ``p % N`` and names sample
``perm(seed, e)[p % N]``, where ``perm`` is a permutation drawn from ``(seed, e)`` alone. Step
``s`` consumes the global batch of positions ``[s * G, (s + 1) * G)`` with ``G = batch_size *
world_size``; rank ``r`` takes the contiguous slice ``[s * G + r * B, s * G + (r + 1) * B)``.
So the batch at a step depends only on ``(seed, step, rank, world_size, batch_size, N)``: a
resumed job continues at the exact batch, and the union of the ranks' batches equals what one
process with batch ``G`` would see. Epochs may end mid-batch (no sample is ever dropped; the
next epoch's permutation fills the batch), so any dataset with at least one sample trains.

Per-sample randomness (random day frame for the GAN prior, augmentation) is made
restart-proof too: before ``dataset[i]`` is called the global torch / numpy / python RNGs are
seeded from ``(seed, stream position)``, so a sample's random draws do not depend on which
worker loaded it or how often the job was restarted. Datasets should therefore draw from those
global RNGs (``torch.rand``, ``np.random``, ``random``), not from a generator they created once.
In the main process (``num_workers=0``) the global RNG states are saved and restored around
each sample, so data loading never perturbs the training step's random stream.
"""
from __future__ import annotations

import random
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler, Subset, get_worker_info

from stages.training.streams import stream_seed

_ORDER_TAG = 0x0DA7A  # separates the permutation stream from the per-sample seed stream
_SAMPLE_TAG = 0x5EED
_CALIBRATION_TAG = 0xCA1B


def epoch_permutation(n: int, seed: int, epoch: int) -> np.ndarray:
    """The order of the ``n`` samples in ``epoch`` (int64 (n,)), a function of (seed, epoch)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, _ORDER_TAG, epoch]))
    return rng.permutation(n)


def calibration_indices(n: int, seed: int, count: int) -> list[int]:
    """``min(count, n)`` distinct sample indices of a dataset of ``n``, in increasing order, a
    function of (seed, n) alone (a stream of its own, apart from the training order): the
    fixed batches that precise BN averages over (:mod:`stages.training.batchnorm`)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, _CALIBRATION_TAG]))
    return sorted(int(i) for i in rng.permutation(n)[:count])


def sample_seed(seed: int, position: int) -> int:
    """A 63-bit seed for the sample at stream ``position``."""
    words = np.random.SeedSequence([seed, _SAMPLE_TAG, position]).generate_state(2, dtype=np.uint32)
    return (int(words[0]) << 31) ^ int(words[1])


class StepSampler(Sampler):
    """Yields ``(stream_position, dataset_index)`` for steps ``start_step .. stop_step - 1`` on
    one rank, ``batch_size`` items per step (see the module docstring for the order)."""

    def __init__(self, num_samples: int, batch_size: int, seed: int, start_step: int,
                 stop_step: int, rank: int = 0, world_size: int = 1):
        if num_samples < 1:
            raise ValueError("StepSampler needs a dataset with at least one sample")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world size {world_size}")
        if batch_size < 1 or start_step < 0 or stop_step < start_step:
            raise ValueError(f"bad sampler range: batch_size={batch_size}, "
                             f"steps {start_step}..{stop_step}")
        self.n, self.batch_size, self.seed = num_samples, batch_size, seed
        self.start_step, self.stop_step = start_step, stop_step
        self.rank, self.world_size = rank, world_size

    def __len__(self) -> int:
        return (self.stop_step - self.start_step) * self.batch_size

    def positions(self, step: int) -> range:
        """Stream positions of this rank's batch at ``step``."""
        first = step * self.batch_size * self.world_size + self.rank * self.batch_size
        return range(first, first + self.batch_size)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        cached_epoch, perm = -1, None
        for step in range(self.start_step, self.stop_step):
            for pos in self.positions(step):
                epoch = pos // self.n
                if epoch != cached_epoch:
                    cached_epoch, perm = epoch, epoch_permutation(self.n, self.seed, epoch)
                yield pos, int(perm[pos % self.n])


class SeededSamples(Dataset):
    """Wraps a map-style dataset; item ``(position, index)`` returns ``dataset[index]`` with the
    global RNGs seeded from ``(seed, position)``."""

    def __init__(self, dataset: Dataset, seed: int):
        self.dataset, self.seed = dataset, seed

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, item: tuple[int, int]) -> Any:
        position, index = item
        s = sample_seed(self.seed, position)
        in_main = get_worker_info() is None
        if in_main:
            saved = (torch.get_rng_state(), np.random.get_state(), random.getstate())
        try:
            torch.manual_seed(s)
            np.random.seed(s % 2**32)
            random.seed(s)
            return self.dataset[index]
        finally:
            if in_main:
                torch.set_rng_state(saved[0])
                np.random.set_state(saved[1])
                random.setstate(saved[2])


class _InOrder(Sampler):
    """Every index once, in order, as ``(index, index)`` (evaluation loaders)."""

    def __init__(self, n: int):
        self.n = n

    def __len__(self) -> int:
        return self.n

    def __iter__(self) -> Iterator[tuple[int, int]]:
        return ((i, i) for i in range(self.n))


def build_loader(dataset: Dataset, cfg: Any, rank: int = 0, world_size: int = 1,
                 start_step: int = 0, stop_step: int | None = None,
                 collate_fn: Callable | None = None, pin_memory: bool = False) -> DataLoader:
    """The training loader: batch ``k`` it yields is the batch of step ``start_step + k``.

    Args:
        dataset: map-style dataset with at least one sample.
        cfg: a :class:`~stages.training.engine.TrainConfig` (reads seed, batch_size,
            num_workers, max_steps).
        rank, world_size: this process's place in a distributed job.
        start_step, stop_step: step range (``stop_step`` defaults to ``cfg.max_steps``).
    """
    stop = cfg.max_steps if stop_step is None else stop_step
    # the order and the per-sample draws are separate named streams (stages/training/streams.py):
    # an A/A arm may draw one of them from another seed
    sampler = StepSampler(len(dataset), cfg.batch_size, stream_seed(cfg, "order"), start_step, stop,  # type: ignore[arg-type]
                          rank, world_size)
    # a private generator: creating the iterator must not draw from the global torch RNG,
    # or a resumed job (which creates it at another point of the stream) would diverge
    gen = torch.Generator().manual_seed(cfg.seed)
    return DataLoader(SeededSamples(dataset, stream_seed(cfg, "sample")), batch_size=cfg.batch_size, sampler=sampler,
                      num_workers=cfg.num_workers, collate_fn=collate_fn, generator=gen,
                      pin_memory=pin_memory, drop_last=False)


def build_eval_loader(dataset: Dataset, batch_size: int, num_workers: int = 0, seed: int = 0,
                      collate_fn: Callable | None = None) -> DataLoader:
    """Every sample once, in dataset order (validation)."""
    gen = torch.Generator().manual_seed(seed)
    return DataLoader(SeededSamples(dataset, seed), batch_size=batch_size,
                      sampler=_InOrder(len(dataset)), num_workers=num_workers,  # type: ignore[arg-type]
                      collate_fn=collate_fn, generator=gen, drop_last=False)


def build_calibration_loader(dataset: Dataset, batches: int, batch_size: int, seed: int, num_workers: int = 0,
                             collate_fn: Callable | None = None) -> DataLoader:
    """The ``batches`` fixed training batches of ``batch_size`` that precise BN averages over:
    the samples :func:`calibration_indices` picks, in order, each seeded as at validation (the
    engine's ``bn_recalibration_batches``; bench/bench_validation.py and scripts/diagnose_depth.py
    rebuild the same batches with it)."""
    subset = Subset(dataset, calibration_indices(len(dataset), seed, batches * batch_size))  # type: ignore[arg-type]
    return build_eval_loader(subset, batch_size, num_workers, seed, collate_fn)


def map_tensors(fn: Callable[[torch.Tensor], torch.Tensor], batch: Any) -> Any:
    """``batch`` with ``fn`` applied to every tensor inside nested dicts / lists / tuples;
    other values (strings such as "seq" and "frame") are returned as they are."""
    if isinstance(batch, torch.Tensor):
        return fn(batch)
    if isinstance(batch, dict):
        return {k: map_tensors(fn, v) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        mapped = [map_tensors(fn, v) for v in batch]
        if hasattr(batch, "_fields"):  # namedtuple
            return type(batch)(*mapped)
        return type(batch)(mapped)
    return batch


def to_device(batch: Any, device: torch.device, non_blocking: bool = False) -> Any:
    """Move every tensor of a (nested) batch to ``device`` (:func:`map_tensors`); on the
    device it is already on, the same tensors come back."""
    return map_tensors(lambda t: t.to(device, non_blocking=non_blocking), batch)


def clone_tensors(batch: Any) -> Any:
    """A (nested) batch whose tensors are private copies (:func:`map_tensors`): in ordinary
    memory even when they came from a DataLoader worker's shared memory."""
    return map_tensors(torch.Tensor.clone, batch)


def tensor_bytes(batch: Any) -> int:
    """Bytes held by the tensors inside nested dicts / lists / tuples (other values count 0)."""
    if isinstance(batch, torch.Tensor):
        return batch.numel() * batch.element_size()
    if isinstance(batch, dict):
        return sum(tensor_bytes(v) for v in batch.values())
    if isinstance(batch, (list, tuple)):
        return sum(tensor_bytes(v) for v in batch)
    return 0


def describe_dataset(dataset: Any, fallback: str) -> str:
    """A name for error messages: the dataset's ``name`` / ``split`` attribute, else ``fallback``."""
    parts = [str(getattr(dataset, a)) for a in ("name", "split") if getattr(dataset, a, None)]
    label = "/".join(parts) if parts else fallback
    return f"'{label}' ({type(dataset).__name__})"


__all__: Sequence[str] = ["StepSampler", "SeededSamples", "build_loader", "build_eval_loader", "tensor_bytes",
                          "map_tensors", "clone_tensors", "build_calibration_loader",
                          "calibration_indices", "epoch_permutation", "sample_seed", "to_device", "describe_dataset"]

"""Overhead of the training engine over a bare PyTorch loop, on a small conv net.

Both loops train the same network on the same data; the figure is the engine's seconds per
step divided by the bare loop's, measured in the same run (steady state: the clock runs from
the 4th step to the last, so setup and the final checkpoint are not counted).

    .venv/bin/python bench/bench_engine.py [--steps 20] [--height 64] [--width 192] [--batch 4]
"""
from __future__ import annotations

import argparse
import tempfile
import time

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader, Dataset

from stages.config import build
from stages.training import TaskBase, TrainConfig, Trainer, seed_everything

WARMUP = 3


class Frames(Dataset):
    def __init__(self, n: int, h: int, w: int):
        self.x = torch.rand(n, 3, h, w, generator=torch.Generator().manual_seed(0))

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return {"color": self.x[i], "seq": "s"}


def make_net() -> nn.Module:
    return nn.Sequential(nn.Conv2d(3, 16, 3, padding=1), nn.ReLU(), nn.Conv2d(16, 32, 3, stride=2, padding=1),
                         nn.ReLU(), nn.Conv2d(32, 32, 3, padding=1), nn.ReLU(),
                         nn.Upsample(scale_factor=2), nn.Conv2d(32, 3, 3, padding=1))


class Clock:
    def __init__(self, steps: int):
        self.steps, self.t0, self.t1 = steps, 0.0, 0.0

    def tick(self, step: int):
        if step == WARMUP:
            self.t0 = time.perf_counter()
        if step == self.steps - 1:
            self.t1 = time.perf_counter()

    def per_step(self) -> float:
        return (self.t1 - self.t0) / (self.steps - 1 - WARMUP)


class Task(TaskBase):
    def __init__(self, clock: Clock):
        super().__init__()
        self.net, self.clock = make_net(), clock

    def modules(self):
        return {"net": self.net}

    def param_groups(self):
        return {"G": [{"params": self.net.parameters()}]}

    def training_step(self, batch, step):
        self.clock.tick(step)
        x = batch["color"]
        return {"G": F.l1_loss(self.nets["net"](x), x)}


def bare(data: Dataset, steps: int, batch: int) -> float:
    seed_everything(0)
    net, clock = make_net(), Clock(steps)
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    loader = DataLoader(data, batch_size=batch, shuffle=True, drop_last=True)
    step = 0
    while step < steps:
        for b in loader:
            if step >= steps:
                break
            clock.tick(step)
            loss = F.l1_loss(net(b["color"]), b["color"])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
    return clock.per_step()


def engine(data: Dataset, steps: int, batch: int) -> float:
    seed_everything(0)
    clock = Clock(steps)
    cfg = build(TrainConfig, {"max_steps": steps, "batch_size": batch, "ckpt_every": 10**6,
                              "log_every": 10, "device": "cpu"}, "train")
    with tempfile.TemporaryDirectory() as out:
        Trainer(Task(clock), cfg, out, data, logger="none", progress=False).fit()
    return clock.per_step()


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--height", type=int, default=64)
    ap.add_argument("--width", type=int, default=192)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    data = Frames(4 * a.batch, a.height, a.width)
    b1 = bare(data, a.steps, a.batch)
    e = engine(data, a.steps, a.batch)
    b2 = bare(data, a.steps, a.batch)  # again, so drift of a shared machine shows
    base = (b1 + b2) / 2
    print(f"bare loop: {b1 * 1e3:.1f} / {b2 * 1e3:.1f} ms/step (before / after), engine: {e * 1e3:.1f} ms/step")
    print(f"engine / bare = {e / base:.3f}  ({a.height}x{a.width}, batch {a.batch}, {a.steps} steps, "
          f"{a.threads} thread(s))")


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))

"""Training throughput of every trained stage through the real engine: the night methods
(md2, he, rnw, steps; ``train_day`` is md2 on day frames, the same cost), ``pretrain_sie``
and ``train_denoiser``.

For each variant the stage config is the default profile's (``train_common`` merged with
``train_night.<variant>``, or with the ``pretrain_sie`` / ``train_denoiser`` section, from
profiles/default.yaml, or --profile), with
``init: scratch`` and a random day prior / SIE so that no checkpoint is needed (the weights do
not change the cost). Batches come from an in-memory synthetic dataset of the configured
size (textured frames, shifted sources, a day frame), so the figure is the optimisation step
itself (forward, backward, optimiser(s), MCIE/HE preprocessing, GAN pool), not PNG decoding.

Step time = the wall time between consecutive engine log calls (``log_every: 1``), median
over ``--steps`` steps after ``--warmup`` steps. The baseline of the same run is plain MD2:
each method's time is also given as a ratio to it, so figures from a noisy shared machine
stay comparable.

    .venv/bin/python bench/bench_train.py                     # CPU, 2 threads, default profile
    .venv/bin/python bench/bench_train.py --device cuda       # on a GPU when available
    .venv/bin/python bench/bench_train.py --height 64 --width 192 --batch 8
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import Dataset

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from stages.config import build, deep_merge, read_params  # noqa: E402
from stages.datasets.schema import scale_intrinsics  # noqa: E402
from stages.methods.common import build_depth_net, build_sie  # noqa: E402
from stages.methods.config import TrainStageConfig  # noqa: E402
from stages.methods.factory import build_task  # noqa: E402
from stages.methods.monodepth2 import Monodepth2Task  # noqa: E402
from stages.methods.rnw import RNWTask  # noqa: E402
from stages.methods.steps import STEPSTask  # noqa: E402
from stages.training import Trainer  # noqa: E402

VARIANTS = ("md2", "he", "rnw", "steps", "pretrain_sie", "train_denoiser")
STAGE_SECTIONS = ("pretrain_sie", "train_denoiser")  # variants that are whole stages


class SyntheticTriplets(Dataset):
    """Textured frames of the configured size: frame i is the texture shifted by i pixels."""

    def __init__(self, cfg: TrainStageConfig, n: int = 16):
        self.h, self.w, self.ids = cfg.data.height, cfg.data.width, cfg.data.frame_ids
        self.n, self.scales = n, cfg.model.num_scales
        K = torch.tensor([[0.6 * self.w, 0, (self.w - 1) / 2], [0, 0.6 * self.w, (self.h - 1) / 2], [0, 0, 1]]).double()
        self.K = torch.stack([torch.from_numpy(scale_intrinsics(K.numpy(), 0.5**s, 0.5**s)) for s in range(self.scales)]).float()

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        g = torch.Generator().manual_seed(i)
        base = torch.rand(3, self.h // 4 + 4, self.w // 4 + 4, generator=g)
        big = torch.nn.functional.interpolate(base[None], size=(self.h + 16, self.w + 16), mode="bilinear")[0] * 0.3
        frames = torch.stack([big[:, 8:8 + self.h, 8 + k:8 + k + self.w] for k in self.ids])
        gray = (frames * torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)).sum(1, keepdim=True)
        return {"color": frames, "gray": gray, "K": self.K, "day_color": big[:, :self.h, :self.w] / 0.3,
                "seq": "synthetic", "frame": f"{i:06d}"}


class StepClock:
    """A MetricLogger that only records when each step's logs arrive."""

    def __init__(self):
        self.times: list[float] = []

    def start(self, resume_step):
        pass

    def log(self, values, step):
        if any(k.startswith("train/") for k in values):
            self.times.append(time.perf_counter())

    def end(self):
        pass


def variant_config(params: dict, variant: str, args: argparse.Namespace) -> TrainStageConfig:
    section = params[variant] if variant in STAGE_SECTIONS else params["train_night"][variant]
    merged = deep_merge(params.get("train_common", {}), section)
    engine = {"max_steps": args.warmup + args.steps + 1, "log_every": 1, "ckpt_every": 10**6,
              "val_every": 0, "device": args.device, "num_workers": 0}
    if args.batch:
        engine["batch_size"] = args.batch
    data = {}
    if args.height:
        data["height"] = args.height
    if args.width:
        data["width"] = args.width
    merged = deep_merge(merged, {"init": "scratch", "sie_init": "scratch", "engine": engine, "data": data})
    if merged.get("denoise"):
        merged["denoise"] = False
    return build(TrainStageConfig, merged, f"train_night.{variant}")


def build_task_for(cfg: TrainStageConfig):
    if cfg.method in ("sie", "denoiser"):
        return build_task(cfg)
    if cfg.method == "md2":
        return Monodepth2Task(cfg)
    prior = build_depth_net(cfg.model)
    if cfg.method == "rnw":
        return RNWTask(cfg, day_prior=prior)
    return STEPSTask(cfg, day_prior=prior, sie=build_sie(cfg.sie))


def measure(cfg: TrainStageConfig, warmup: int) -> float:
    task = build_task_for(cfg)
    clock = StepClock()
    with tempfile.TemporaryDirectory() as tmp:
        Trainer(task, cfg.engine, tmp, SyntheticTriplets(cfg), logger=clock, progress=False).fit()
    diffs = [b - a for a, b in zip(clock.times, clock.times[1:])]
    return statistics.median(diffs[warmup:])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--profile", default=str(ROOT / "profiles" / "default.yaml"))
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda", "auto"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=5, help="timed steps per method")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--batch", type=int, default=0, help="override the batch size (0 = profile)")
    parser.add_argument("--height", type=int, default=0)
    parser.add_argument("--width", type=int, default=0)
    parser.add_argument("--variants", default=",".join(VARIANTS))
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        print("CUDA is not available", file=sys.stderr)
        return 2
    params = read_params(args.profile)
    rows = []
    for variant in args.variants.split(","):
        cfg = variant_config(params, variant, args)
        t = measure(cfg, args.warmup)
        rows.append((variant, cfg, t))
        print(f"  measured {variant}: {t * 1e3:.0f} ms/step", flush=True)
    base = next((t for v, _, t in rows if v == "md2"), rows[0][2])
    c0 = rows[0][1]
    device = torch.cuda.get_device_name() if args.device == "cuda" else f"CPU, {args.threads} threads"
    print(f"\ntraining throughput ({device}); {c0.data.height}x{c0.data.width}, batch {c0.engine.batch_size}, "
          f"ResNet-{c0.model.encoder_layers} x{c0.model.encoder_width} depth, ResNet-{c0.model.pose_layers} "
          f"x{c0.model.pose_width} pose, {c0.model.num_scales} scales; median of {args.steps} steps after "
          f"{args.warmup} warm-up")
    print(f"{'variant':<16}{'batch':>6}{'ms/step':>10}{'samples/s':>12}{'step time vs md2':>18}")
    for variant, cfg, t in rows:
        print(f"{variant:<16}{cfg.engine.batch_size:>6}{t * 1e3:>10.0f}{cfg.engine.batch_size / t:>12.2f}{t / base:>18.2f}")
    print("(the header's sizes are the first variant's; pretrain_sie and train_denoiser use their own batch "
          "and, with crop_size, crops)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

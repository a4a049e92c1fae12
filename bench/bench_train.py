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
    .venv/bin/python bench/bench_train.py --variants md2,steps --before --set loss.photometric_resolution=full
    .venv/bin/python bench/bench_train.py --profile profiles/paper_nuscenes.yaml --height 96 --width 320 \
        --batch 4 --variants steps --set sie.train_frames=all          # the paper-size step

Beside each figure: FLOP per step (``torch.utils.flop_counter`` over one whole step: forward
and backward of every network, G and D), executed GFLOP/s (FLOP / step time) and its share of
the fp32 matmul baseline (2048x2048, measured before and after the timed steps of this run;
the mean is used), and the reference figures of the step at 8c0daf8 measured on another host,
whose matmul baseline was 126 GFLOP/s (compare shares, not times).

``--before`` also times each variant with the photometric objective as it was before the
batched implementation (``tests/test_depth_loss_reference.py``: the per-scale, per-source
loops and kornia's box_blur SSIM), so the speed-up is a ratio within one run. That code has the
full-size loss only: with the default profile (``per_scale_sfm``) add ``--set
loss.photometric_resolution=full``. bench/bench_before_after.py times a whole earlier commit instead.
``--op-profile N`` prints torch.profiler's top-N ops by CPU time (with input shapes and FLOPs)
of one step per variant; ``--profile`` is the params profile, as in every bench script.

``--amp-pair`` times every variant a second time with ``engine.amp: true`` (bfloat16 autocast on
the CPU, the same FLOP; skipped on CPUs without native bfloat16, where the engine refuses it),
prints its step as a ratio to the fp32 step of the same run and its share of a bf16 matmul
baseline measured beside the fp32 one; for the paper-size STEPS step it chains that ratio onto
the same-host fp32 ratio to the release measured on 2026-12-24. Whether autocast learns
as fp32 does is a separate measurement (docs/performance.md#against-the-authors-release).

``--compile-pair`` times every variant a second time with each of its networks wrapped in
``torch.compile`` (inductor, CPU: it needs a C++ compiler at run time) and prints the compiled
step as a ratio to the eager one and the first step's wall time, which holds the compilation
(inductor's on-disk cache makes a second run's much shorter). Layout optimisation is off:
with it, torch 2.13's inductor fails an internal stride check in the backward of the depth
decoder's padding (docs/performance.md#what-did-not-pay).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
import yaml
from torch.utils.data import Dataset

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from stages.config import build, deep_merge, read_params  # noqa: E402
from stages.depth.fused_inference import bf16_supported  # noqa: E402
from stages.datasets.schema import scale_intrinsics  # noqa: E402
from stages.depth.geometry import full_size_intrinsics  # noqa: E402
from stages.methods.common import build_depth_net, build_sie  # noqa: E402
from stages.methods.train_stage_config import TrainStageConfig  # noqa: E402
from stages.methods.factory import build_task  # noqa: E402
from stages.methods.depth import md2 as md2_module  # noqa: E402
from stages.methods.depth.md2 import Monodepth2Task  # noqa: E402
from stages.methods.depth.rnw import RNWTask  # noqa: E402
from stages.methods.depth.steps import STEPSTask  # noqa: E402
from stages.training import Trainer  # noqa: E402

sys.path.insert(0, str(ROOT / "tests"))

# Reference figures (2 threads, fp32, a host whose 2048^2 fp32 matmul ran 126 GFLOP/s):
# (FLOP per step, seconds per step) of the step at REFERENCE_COMMIT, keyed by (variant, size).
REFERENCE_HOST_MATMUL = 126.0
#: the code those figures describe; bench_before_after.py's default ref
REFERENCE_COMMIT = "8c0daf8"
REFERENCE_STEPS = {("md2", "default"): (17.2e9, 1.48), ("steps", "default"): (36.3e9, 2.68),
                    ("steps", "paper"): (363e9, 12.8)}
# The authors' release, its official training_step at the paper size (96x320, batch 4, ResNet-50,
# every frame through the SIE), timed on the same host: FLOP per step and the range of
# seconds per step. The release is not on these machines, so a run here can only compare against
# this figure scaled by the two hosts' matmul baselines (a rough transfer: a step's small ops do
# not scale with matmul throughput; bench_before_after.py measures the step in one run instead).
RELEASE_REFERENCE = {("steps", "paper"): (475e9, 13.4, 15.5)}
RELEASE_TARGET = 0.5  # the target: at most half the release's step time
# ours (fp32) / the release's paper-size STEPS step, the two alternated on one Zen 5 host on 2026-12-24
# (docs/performance.md#against-the-authors-release): the only same-run ratio to the release; --amp-pair chains onto it
SAME_HOST_OURS_OVER_RELEASE = (0.66, 0.87)
AMP_LABEL = " (amp)"  # the label of --amp-pair's bf16 autocast rows
COMPILED_LABEL = " (compiled)"  # the label of --compile-pair's torch.compile rows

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
    """A MetricLogger that only records when each step's logs arrive (``created``: when it was
    made, so ``times[0] - created`` is the first step with the set-up before it)."""

    def __init__(self):
        self.created = time.perf_counter()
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
    # --engine K=V is --set engine.K=V; both are applied last, so they win over the bench's defaults
    for item in [f"engine.{e}" for e in args.engine] + args.set:
        merged = deep_merge(merged, dotted_override(item))
    if merged.get("denoise"):
        merged["denoise"] = False
    return build(TrainStageConfig, merged, f"train_night.{variant}")


def dotted_override(item: str) -> dict:
    """``"sie.train_frames=all"`` -> ``{"sie": {"train_frames": "all"}}`` (the value parsed as YAML)."""
    key, sep, value = item.partition("=")
    if not sep or not key:
        raise SystemExit(f"--set wants KEY=VALUE with a dotted KEY of the stage config, got {item!r}")
    out: dict = {}
    node = out
    *parents, leaf = key.split(".")
    for part in parents:
        node = node.setdefault(part, {})
    node[leaf] = yaml.safe_load(value)
    return out


def build_task_for(cfg: TrainStageConfig):
    if cfg.method in ("sie", "denoiser"):
        return build_task(cfg)
    if cfg.method == "md2":
        return Monodepth2Task(cfg)
    prior = build_depth_net(cfg.model)
    if cfg.method == "rnw":
        return RNWTask(cfg, day_prior=prior)
    return STEPSTask(cfg, day_prior=prior, sie=build_sie(cfg.sie))


def matmul_gflops(n: int = 2048, repeats: int = 5, dtype: torch.dtype = torch.float32) -> float:
    """GFLOP/s of an n x n matmul in ``dtype`` on this process's threads (best of ``repeats``)."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def pre_batching_mismatch(resolution: str, smoothness_order: int, mask_out_of_view: bool) -> str | None:
    """Why the pre-batching objective cannot stand in for this loss config, or None if it can.

    That code (tests/test_depth_loss_reference.py) is the full-size, first-order objective as it
    was before the batching; the options added since have no pre-batching version."""
    if (resolution, smoothness_order, mask_out_of_view) == ("full", 1, False):
        return None
    return ("--before: the pre-batching objective has only loss.photometric_resolution=full, loss.smoothness_order=1 "
            f"and loss.mask_out_of_view=false; this config has {resolution}, {smoothness_order}, {mask_out_of_view} "
            "(e.g. add --set loss.photometric_resolution=full)")


@contextlib.contextmanager
def reference_objective(enabled: bool):
    """Swap in the pre-batching photometric objective (tests/test_depth_loss_reference.py)."""
    if not enabled:
        yield
        return
    from test_depth_loss_reference import reference_loss

    def pre_batching_loss(target, sources, disps, poses, K, *, resolution="full", smoothness_order=1,
                          mask_out_of_view=False, **kwargs):
        problem = pre_batching_mismatch(resolution, smoothness_order, mask_out_of_view)
        if problem:
            raise ValueError(problem)
        return reference_loss(target, sources, disps, poses, full_size_intrinsics(K), **kwargs)

    saved = md2_module.multiscale_photometric_loss
    md2_module.multiscale_photometric_loss = pre_batching_loss
    try:
        yield
    finally:
        md2_module.multiscale_photometric_loss = saved


def compile_networks(task) -> None:
    """Make ``task`` train torch.compile'd copies of the networks the engine binds to it (the
    parameters are shared: the compiled module wraps the same nn.Module). Only each network's
    ``forward`` is compiled: a method called on the wrapper (a frozen feature net's ``stems``)
    runs eagerly."""
    bind = task.bind

    def compiled_bind(nets):
        bind({name: torch.compile(net, dynamic=False, options={"layout_optimization": False})
              for name, net in nets.items()})

    task.bind = compiled_bind


def fit(cfg: TrainStageConfig, logger, max_steps: int | None = None, compiled: bool = False) -> None:
    engine = cfg.engine if max_steps is None else dataclasses.replace(cfg.engine, max_steps=max_steps)
    task = build_task_for(cfg)
    if compiled:
        compile_networks(task)
    with tempfile.TemporaryDirectory() as tmp:
        Trainer(task, engine, tmp, SyntheticTriplets(cfg), logger=logger, progress=False).fit()


def measure(cfg: TrainStageConfig, warmup: int, compiled: bool = False) -> tuple[float, float]:
    """(median seconds per step after ``warmup`` steps, seconds to the first step's log)."""
    clock = StepClock()
    fit(cfg, clock, compiled=compiled)
    diffs = [b - a for a, b in zip(clock.times, clock.times[1:])]
    return statistics.median(diffs[warmup:]), clock.times[0] - clock.created


def step_flops(cfg: TrainStageConfig) -> int:
    """FLOP of one training step (all networks, forward and backward), torch.utils.flop_counter."""
    from torch.utils.flop_counter import FlopCounterMode
    counter = FlopCounterMode(display=False)
    with counter:
        fit(cfg, StepClock(), max_steps=1)
    return counter.get_total_flops()


def op_profile(cfg: TrainStageConfig, rows: int, compiled: bool = False) -> str:
    """torch.profiler's top ops by self CPU time over one step after two warm-up steps
    (``compiled``: of the torch.compile'd networks, as :func:`fit`)."""
    from torch.profiler import ProfilerActivity, profile, schedule

    class Profiled(StepClock):
        def __init__(self, prof):
            super().__init__()
            self.prof = prof

        def log(self, values, step):
            if any(k.startswith("train/") for k in values):
                self.prof.step()

    with profile(activities=[ProfilerActivity.CPU], record_shapes=True, with_flops=True,
                 schedule=schedule(wait=0, warmup=2, active=1, repeat=1)) as prof:
        fit(cfg, Profiled(prof), max_steps=4, compiled=compiled)
    return prof.key_averages(group_by_input_shape=False).table(sort_by="self_cpu_time_total", row_limit=rows,
                                                                max_name_column_width=40)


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
    parser.add_argument("--before", action="store_true",
                        help="also time md2/he/rnw/steps with the pre-batching objective (same run)")
    parser.add_argument("--op-profile", type=int, default=0, metavar="N",
                        help="print torch.profiler's top N ops (self CPU time) of one step per variant")
    parser.add_argument("--engine", action="append", default=[], metavar="KEY=VALUE",
                        help="override an engine key for every variant, e.g. deterministic=false")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override any key of every variant's stage config, dotted, e.g. sie.train_frames=all")
    parser.add_argument("--no-flops", action="store_true", help="skip the FLOP count (one extra step each)")
    parser.add_argument("--matmul-size", type=int, default=2048, metavar="N",
                        help="side of the square matmul timed as this run's baseline (default 2048; the tests "
                             "pass a tiny one, since an emulated bf16 matmul of 2048^2 takes minutes)")
    parser.add_argument("--amp-pair", action="store_true",
                        help="also time every variant with engine.amp=true (bfloat16 autocast on the CPU) in "
                             "the same run, and measure the bf16 matmul baseline beside the fp32 one")
    parser.add_argument("--compile-pair", action="store_true",
                        help="also time every variant with its networks torch.compile'd (inductor) in the same run")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        print("CUDA is not available", file=sys.stderr)
        return 2
    params = read_params(args.profile)
    if args.amp_pair and args.device != "cuda" and not bf16_supported():
        print("  --amp-pair skipped: this CPU has no native bfloat16 (AVX512-BF16 or AMX), and the engine "
              "refuses engine.amp there (oneDNN would emulate it)", flush=True)
        args.amp_pair = False
    if args.matmul_size < 1:
        parser.error(f"--matmul-size must be positive, got {args.matmul_size}")
    side = args.matmul_size
    peak_before = matmul_gflops(side)
    bf16_before = matmul_gflops(side, dtype=torch.bfloat16) if args.amp_pair and args.device != "cuda" else 0.0
    print(f"  fp32 matmul {side}^2 before: {peak_before:.0f} GFLOP/s"
          + (f"; bf16 {bf16_before:.0f}" if bf16_before else ""), flush=True)
    rows = []
    configs = {variant: variant_config(params, variant, args) for variant in args.variants.split(",")}
    if args.before:
        for variant, cfg in configs.items():
            problem = variant not in STAGE_SECTIONS and pre_batching_mismatch(
                cfg.loss.photometric_resolution, cfg.loss.smoothness_order, cfg.loss.mask_out_of_view)
            if problem:
                parser.error(f"{variant}: {problem}")
    for variant, cfg in configs.items():
        flops = 0 if args.no_flops else step_flops(cfg)
        runs = [("", False, cfg)] + ([(" (before)", True, cfg)] if args.before and variant not in STAGE_SECTIONS else [])
        if args.amp_pair and not cfg.engine.amp:
            # the same work in bfloat16 autocast: the flop counter counts the same ops in either dtype
            runs.append((AMP_LABEL, False, dataclasses.replace(cfg, engine=dataclasses.replace(cfg.engine, amp=True))))
        if args.compile_pair:
            runs.append((COMPILED_LABEL, False, cfg))
        for label, ref, run_cfg in runs:
            with reference_objective(ref):
                t, first = measure(run_cfg, args.warmup, compiled=label == COMPILED_LABEL)
                rows.append((variant + label, run_cfg, t, flops))
                counted = f", {flops / 1e9:.2f} GFLOP" if flops else ""  # none with --no-flops
                print(f"  measured {variant}{label}: {t * 1e3:.0f} ms/step{counted}; first step "
                      f"{first:.1f} s after the set-up began", flush=True)
                if args.op_profile:
                    print(f"\n--- torch.profiler, {variant}{label}: one step, top {args.op_profile} ops by self CPU")
                    print(op_profile(run_cfg, args.op_profile, compiled=label == COMPILED_LABEL), flush=True)
    peak_after = matmul_gflops(side)
    peak = (peak_before + peak_after) / 2
    bf16_peak = (bf16_before + matmul_gflops(side, dtype=torch.bfloat16)) / 2 if bf16_before else 0.0
    base = next((t for v, _, t, _ in rows if v == "md2"), rows[0][2])
    c0 = rows[0][1]
    device = torch.cuda.get_device_name() if args.device == "cuda" else f"CPU, {args.threads} threads"
    size = "default" if (c0.data.height, c0.data.width, c0.engine.batch_size) == (64, 192, 4) else \
        "paper" if (c0.data.height, c0.data.width, c0.engine.batch_size, c0.model.encoder_layers) == (96, 320, 4, 50) \
        else None
    print(f"\ntraining throughput ({device}); {c0.data.height}x{c0.data.width}, batch {c0.engine.batch_size}, "
          f"ResNet-{c0.model.encoder_layers} x{c0.model.encoder_width} depth, ResNet-{c0.model.pose_layers} "
          f"x{c0.model.pose_width} pose, {c0.model.num_scales} scales; median of {args.steps} steps after "
          f"{args.warmup} warm-up; fp32 matmul baseline of this run {peak:.0f} GFLOP/s "
          f"({peak_before:.0f} before, {peak_after:.0f} after)")
    print(f"{'variant':<26}{'batch':>6}{'GFLOP/step':>12}{'ms/step':>10}{'samples/s':>11}{'GFLOP/s':>9}"
          f"{'of matmul':>11}{'vs md2':>8}   reference at 8c0daf8 (host matmul {REFERENCE_HOST_MATMUL:.0f})")
    for variant, cfg, t, flops in rows:
        rate = flops / t / 1e9
        ref = REFERENCE_STEPS.get((variant.split(" ")[0], size)) if size else None
        ref_txt = (f"{ref[0] / 1e9:.1f} G, {ref[1] * 1e3:.0f} ms, {ref[0] / ref[1] / 1e9:.1f} GFLOP/s, "
                   f"{ref[0] / ref[1] / 1e9 / REFERENCE_HOST_MATMUL:.2f} of matmul") if ref else ""
        print(f"{variant:<26}{cfg.engine.batch_size:>6}{flops / 1e9:>12.2f}{t * 1e3:>10.0f}"
              f"{cfg.engine.batch_size / t:>11.2f}{rate:>9.1f}{rate / peak:>11.3f}{t / base:>8.2f}   {ref_txt}")
    for variant, cfg, t, flops in rows:
        release = RELEASE_REFERENCE.get((variant, size)) if size else None
        if release:
            fl, lo, hi = release
            scale = REFERENCE_HOST_MATMUL / peak  # the release's seconds moved to this run's matmul speed
            ours_then = REFERENCE_STEPS[(variant, size)][1]  # our step at REFERENCE_COMMIT on the release's host, s
            print(f"{variant} against the authors' release (reference: {fl / 1e9:.0f} G, {lo:.1f}-{hi:.1f} s per step "
                  f"on a host with matmul {REFERENCE_HOST_MATMUL:.0f}; scaled to this run's {peak:.0f}: "
                  f"{lo * scale:.1f}-{hi * scale:.1f} s): ours / release {t / (hi * scale):.2f}-{t / (lo * scale):.2f} "
                  f"(target <= {RELEASE_TARGET}; scaled reference, not a same-run measurement, and a poor one: "
                  f"the reference host ran {REFERENCE_COMMIT}'s steps 1.6-2.2x slower than its matmul predicts. The better "
                  f"transfer is the reference host's same-host ratio at {REFERENCE_COMMIT}, {ours_then / hi:.2f}-{ours_then / lo:.2f}, times "
                  f"today's step over {REFERENCE_COMMIT}'s in one run: bench/bench_before_after.py; the release itself, "
                  f"timed alternately with this script on one host on 2026-12-24: ours / release "
                  f"{SAME_HOST_OURS_OVER_RELEASE[0]:.2f}-{SAME_HOST_OURS_OVER_RELEASE[1]:.2f}, "
                  f"docs/performance.md#against-the-authors-release)")
    step_of = {variant: t for variant, _, t, _ in rows}
    for variant, cfg, t, flops in rows:
        if variant.endswith(COMPILED_LABEL):
            print(f"{variant}: {t / step_of[variant.removesuffix(COMPILED_LABEL)]:.2f}x the eager step of this run")
    for variant, cfg, t, flops in rows:
        plain = variant.removesuffix(AMP_LABEL)
        if plain == variant:
            continue
        t32 = step_of[plain]
        share = (f"; {flops / t / 1e9 / bf16_peak:.3f} of this run's bf16 matmul ({bf16_peak:.0f} GFLOP/s)"
                 if bf16_peak and flops else "")  # no share without a FLOP count (--no-flops)
        line = f"{variant}: {t / t32:.2f}x the fp32 step of this run{share}"
        if plain == "steps" and size == "paper":
            lo, hi = SAME_HOST_OURS_OVER_RELEASE
            line += (f"; times the same-host fp32 ours / release of 2026-12-24 ({lo:.2f}-{hi:.2f}): about "
                     f"{lo * t / t32:.2f}-{hi * t / t32:.2f} of the release's step (a chained estimate, not a "
                     f"same-run measurement)")
        print(line)
    print("(the header's sizes are the first variant's; pretrain_sie and train_denoiser use their own batch "
          "and, with crop_size, crops; '(before)' rows use the pre-batching objective and share the FLOP "
          "count of their variant)")
    return 0


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))

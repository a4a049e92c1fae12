"""Depth-network inference latency: the plain eval forward (all scales, as used in training)
against the optimised inference copy (:meth:`stages.depth.nets.DepthNet.fuse_for_inference`:
BatchNorm folded, channels-last, scale 0 only, sub-pixel up-convolutions).

For each encoder (ResNet-18 width 0.5 = CPU profile, ResNet-18, ResNet-50 = the paper) and
input size, prints the median latency over repeats after warm-up, frames per second, FLOPs
per call (torch.utils.flop_counter), achieved GFLOP/s and, as the in-run baseline, the fp32
matmul throughput of this machine measured in the same run (2048x2048 torch.mm on the same
threads, before and after the network timings). Ratios printed: optimised vs plain, achieved
vs matmul, and fps vs the authors' release (~7 fps at 96x320, ~0.68 fps at 384x768, for
enhancement + ResNet-50 depth; these networks are depth only).

The paths are timed in alternating blocks (5 calls of plain, 5 of train, 5 of optimised,
5 of the STEPS pipeline, then again) so that load from other processes hits all alike, while
each block measures the steady state of back-to-back calls, as in video inference (timing
single calls interleaved measured the switch between networks too: ResNet-50 96x320, optimised
74 ms interleaved against 51 ms back to back, idle machine). The machine is shared, so figures
are noisy: rerun, compare the ratios, and look at the load average printed at the start and
the end.

"steps" is the whole STEPS inference path of :class:`stages.methods.predictor.Predictor`
(grayscale, SIE stage-1 illumination, enhancement I / x, optimised depth net): the figure to
compare with the release's frame rate, which includes its enhancer.

OpenMP wait policy: unless the environment sets ``OMP_WAIT_POLICY``, this script sets it to
PASSIVE before importing torch. With the default (spinning) policy and 2 threads on a 2-core
machine where other processes run, every parallel region waits for a descheduled thread, and
the networks measured about 4x slower (ResNet-50 at 96x320, optimised path: 853 ms with the
default policy against 197 ms with PASSIVE, this script, load average 2-3 from other jobs).
``--omp-wait-policy default`` keeps the library default.

    .venv/bin/python bench/bench_depth_latency.py                 # 2 threads, CPU
    .venv/bin/python bench/bench_depth_latency.py --large         # also 384x768 for ResNet-50
    .venv/bin/python bench/bench_depth_latency.py --only r50 --sizes 96x320 --repeats 30
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path


def _early_wait_policy(argv: list[str]) -> str:
    """Apply --omp-wait-policy before torch loads its OpenMP runtime (which reads it once)."""
    value = "passive"
    for i, arg in enumerate(argv):
        if arg == "--omp-wait-policy" and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith("--omp-wait-policy="):
            value = arg.split("=", 1)[1]
    if value != "default":
        os.environ.setdefault("OMP_WAIT_POLICY", value.upper())
    return os.environ.get("OMP_WAIT_POLICY", "default (unset)")


_WAIT_POLICY = _early_wait_policy(sys.argv[1:])
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

from stages.depth.fused_inference import bf16_supported  # noqa: E402
from stages.depth.nets import DepthNet  # noqa: E402

CONFIGS = {  # name: (layers, width)
    "r18w0.5": (18, 0.5),
    "r18": (18, 1.0),
    "r50": (50, 1.0),
}
# The authors' release (enhancement + ResNet-50 depth), frames per second on this class of machine.
RELEASE_FPS = {(96, 320): 7.0, (384, 768): 0.68}


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def matmul_gflops(device: torch.device, n: int = 2048, repeats: int = 10) -> float:
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    for _ in range(3):
        torch.mm(a, b)
    sync(device)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        torch.mm(a, b)
        sync(device)
        times.append(time.perf_counter() - t)
    return 2 * n**3 / statistics.median(times) / 1e9


def count_flops(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def transposed_border_flops(inference_net, x) -> int:
    """FlopCounterMode counts a transposed conv as kernel x *padded input* positions; the
    sub-pixel up-convs pad the input by 1 and crop, so the border positions produce nothing.
    Returns the FLOPs counted for those positions (to subtract)."""
    from stages.depth.fused_inference import FusedConv

    extra = []

    def hook(module, args):
        _, cin, h, w = args[0].shape
        cout = module.weight.shape[1]
        kh, kw = module.weight.shape[-2:]
        extra.append(2 * cin * cout * kh * kw * ((h + 2) * (w + 2) - h * w))

    handles = [m.register_forward_pre_hook(hook) for m in inference_net.modules()
               if isinstance(m, FusedConv) and m.transposed]
    try:
        inference_net(x)
    finally:
        for h in handles:
            h.remove()
    return sum(extra)


def blocked_medians(fns, device, warmup: int, repeats: int, block: int = 5) -> list[float]:
    """Median seconds per call of each of ``fns``, timed in alternating blocks of ``block``
    back-to-back calls until each has ``repeats`` timings (see the module docstring)."""
    for fn in fns:
        for _ in range(warmup):
            fn()
    sync(device)
    times: list[list[float]] = [[] for _ in fns]
    while len(times[0]) < repeats:
        for i, fn in enumerate(fns):
            for _ in range(min(block, repeats - len(times[i]))):
                t = time.perf_counter()
                fn()
                sync(device)
                times[i].append(time.perf_counter() - t)
    return [statistics.median(t) for t in times]


def steps_predictor(net: DepthNet, inference_net, layers: int, width: float, h: int, w: int, device):
    """The STEPS inference path (:class:`Predictor`, no M_uc) at h x w around ``inference_net``
    (the optimised copy of ``net``), with an untrained SIE (the weights do not change the cost)."""
    from stages.config import build
    from stages.methods.common import build_sie
    from stages.methods.train_stage_config import TrainStageConfig
    from stages.methods.predictor import Predictor

    cfg = build(TrainStageConfig, {"method": "steps", "init": "scratch", "sie_init": "scratch",
                                   "model": {"encoder_layers": layers, "encoder_width": width},
                                   "data": {"height": h, "width": w}}, "bench")
    pred = Predictor(cfg, net, build_sie(cfg.sie), device=device, fast=False, with_mask=False)
    pred.depth = inference_net  # the same optimised copy as the "fast" column
    return pred


def train_step_bench(names, sizes, device, args) -> int:
    """Forward + backward of DepthNet in train mode: the release's literal up-convs against
    the default exact sub-pixel form (same parameters)."""
    print(f"device {device}, threads {torch.get_num_threads()}, OMP_WAIT_POLICY {_WAIT_POLICY}, "
          f"load average {os.getloadavg()[0]:.2f}; batch {args.train_step}, loss = sum of disparity means")
    print(f"{'net':8s} {'size':>8s} | {'literal ms':>10s} | {'subpixel ms':>11s} | {'speedup':>7s}")
    for name in names:
        layers, width = CONFIGS[name]
        literal = DepthNet(layers, width=width, num_scales=5, subpixel_upconv=False).to(device).train()
        fast = DepthNet(layers, width=width, num_scales=5, subpixel_upconv=True).to(device).train()
        fast.load_state_dict(literal.state_dict())
        for h, w in sizes:
            x = torch.rand(args.train_step, 3, h, w, device=device)

            def step(net):
                def run():
                    net.zero_grad(set_to_none=True)
                    sum(d.mean() for d in net(x)).backward()
                return run

            t_lit, t_fast = blocked_medians([step(literal), step(fast)], device, args.warmup, args.repeats)
            print(f"{name:8s} {h:>3d}x{w:<4d} | {t_lit * 1e3:10.1f} | {t_fast * 1e3:11.1f} | {t_lit / t_fast:6.2f}x",
                  flush=True)
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu",
                    help="cpu or cuda (default: cuda if available)")
    ap.add_argument("--sizes", default="96x320,192x640", help="comma-separated HxW list")
    ap.add_argument("--large", action="store_true", help="also 384x768 for ResNet-50")
    ap.add_argument("--only", default=",".join(CONFIGS), help=f"subset of {list(CONFIGS)}")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--omp-wait-policy", default="passive", choices=["passive", "active", "default"],
                    help="OpenMP wait policy unless OMP_WAIT_POLICY is set (default passive)")
    ap.add_argument("--no-prepack", action="store_true",
                    help="optimised path without the prepacked oneDNN convolutions")
    ap.add_argument("--bf16", action="store_true",
                    help="also time the STEPS path with the depth net in bfloat16 (Predictor precision bf16; "
                         "a CPU with native bfloat16, AVX512-BF16 or AMX, or a GPU)")
    ap.add_argument("--train-step", type=int, default=0, metavar="B",
                    help="instead: time forward+backward of the depth net (all scales) at batch B, "
                         "literal vs sub-pixel up-convs")
    args = ap.parse_args(argv)

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",") if s]
    names = [n for n in args.only.split(",") if n]
    for n in names:
        if n not in CONFIGS:
            ap.error(f"--only: unknown config {n!r}; choose from {list(CONFIGS)}")

    if args.train_step:
        return train_step_bench(names, sizes, device, args)
    if args.bf16 and device.type == "cpu" and not bf16_supported():
        ap.error("--bf16: this CPU has no native bfloat16 (AVX512-BF16 or AMX); bfloat16 would be emulated")
    load0 = os.getloadavg()
    peak0 = matmul_gflops(device)
    print(f"device {device}, threads {torch.get_num_threads()}, torch {torch.__version__}, "
          f"OMP_WAIT_POLICY {_WAIT_POLICY}, load average {load0[0]:.2f}")
    print(f"fp32 matmul 2048^3: {peak0:.0f} GFLOP/s (in-run baseline)")
    header = (f"{'net':8s} {'size':>8s} | {'plain ms':>9s} {'fps':>6s} {'GFLOP':>6s} {'GF/s':>5s} | "
              f"{'train ms':>8s} | {'fast ms':>8s} {'fps':>6s} {'GFLOP':>6s} {'GF/s':>5s} {'eqGF/s':>6s} | "
              f"{'speedup':>7s} | {'steps ms':>8s} {'fps':>6s} {'vs rel.':>7s}")
    print(header)
    print("-" * len(header))
    rows = []
    for name in names:
        layers, width = CONFIGS[name]
        net_sizes = list(sizes) + ([(384, 768)] if args.large and name == "r50" else [])
        # plain: the release's forward computed literally (upsample, then conv), all scales;
        # train: the default training form (exact low-resolution up-convs), all scales.
        net = DepthNet(layers, width=width, num_scales=5, subpixel_upconv=False).to(device).eval()
        train_form = DepthNet(layers, width=width, num_scales=5, subpixel_upconv=True).to(device).eval()
        train_form.load_state_dict(net.state_dict())
        fast = net.fuse_for_inference(scales=(0,), channels_last=True, prepack=not args.no_prepack)
        # The prepacked oneDNN ops are invisible to FlopCounterMode; the unpacked twin runs
        # the same convolutions through aten ops, so count on it.
        twin = net.fuse_for_inference(scales=(0,), channels_last=True, prepack=False)
        for h, w in net_sizes:
            x = torch.rand(1, 3, h, w, device=device)

            def plain():
                with torch.inference_mode():
                    return net(x)

            def train():
                with torch.inference_mode():
                    return train_form(x)

            def optimised():
                return fast(x)

            predictor = steps_predictor(net, fast, layers, width, h, w, device)

            def steps_path():
                return predictor(x)

            paths = [plain, train, optimised, steps_path]
            if args.bf16:
                predictor16 = steps_predictor(net, net.fuse_for_inference(
                    scales=(0,), channels_last=True, prepack=not args.no_prepack, dtype=torch.bfloat16),
                    layers, width, h, w, device)
                paths.append(lambda: predictor16(x))

            with torch.inference_mode():
                err = float((plain()[0] - optimised()[0]).abs().max())
            f_plain = count_flops(plain)
            f_fast = count_flops(lambda: twin(x)) - transposed_border_flops(twin, x)
            t_plain, t_train, t_fast, t_steps, *t_bf16 = blocked_medians(paths, device, args.warmup, args.repeats)
            gf_plain, gf_fast = f_plain / t_plain / 1e9, f_fast / t_fast / 1e9
            with torch.inference_mode():
                out = predictor(x)
                assert torch.equal(out["disp"], fast(out["enhanced"])[0])
            release = RELEASE_FPS.get((h, w)) if name == "r50" else None
            vs_release = f"{(1 / t_steps) / release:6.2f}x" if release else "      -"
            print(f"{name:8s} {h:>3d}x{w:<4d} | {t_plain * 1e3:9.1f} {1 / t_plain:6.2f} {f_plain / 1e9:6.2f} "
                  f"{gf_plain:5.0f} | {t_train * 1e3:8.1f} | {t_fast * 1e3:8.1f} {1 / t_fast:6.2f} {f_fast / 1e9:6.2f} "
                  f"{gf_fast:5.0f} {f_plain / t_fast / 1e9:6.0f} | {t_plain / t_fast:6.2f}x | "
                  f"{t_steps * 1e3:8.1f} {1 / t_steps:6.2f} {vs_release}"
                  f"   (max |diff| {err:.1e})", flush=True)
            if t_bf16:
                with torch.inference_mode():
                    d32, d16 = predictor(x)["disp"], predictor16(x)["disp"]
                rel = float(((d16 - d32).abs() / d32.abs().clamp(min=1e-6)).max())
                print(f"{'':8s} {'':8s}   steps, depth net bf16: {t_bf16[0] * 1e3:.1f} ms, {1 / t_bf16[0]:.2f} fps, "
                      f"{t_steps / t_bf16[0]:.2f}x the fp32 steps path (max relative disparity difference "
                      f"{rel:.1e})", flush=True)
            rows.append((name, h, w, gf_fast))
    peak1 = matmul_gflops(device)
    load1 = os.getloadavg()
    peak = max(peak0, peak1)
    print(f"fp32 matmul after: {peak1:.0f} GFLOP/s; load average at the end {load1[0]:.2f}")
    print("optimised GF/s over the best matmul figure of this run (" + f"{peak:.0f} GFLOP/s): " + ", ".join(
        f"{n} {h}x{w} {g / peak:.2f}" for n, h, w, g in rows))
    print("plain: release forward computed literally, all 5 scales; train: DepthNet default "
          "(exact sub-pixel up-convs), all scales; fast: fuse_for_inference(), scale 0. GF/s: FLOPs "
          "executed per second; eqGF/s: the plain network's FLOPs per second of the fast path; "
          "steps: the STEPS inference path (SIE stage 1 + enhancement + fast depth, the Predictor); "
          "vs rel.: its fps over the release's (which includes the enhancer).")
    return 0


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))

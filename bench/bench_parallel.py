"""How to spend the cores on training steps: threads per process, OpenMP's wait policy, and
independent processes side by side (the seeds of a method are independent runs).

Each configuration runs ``bench_train.py`` (the real engine and training step of one variant,
default profile, synthetic in-memory batches) in fresh processes and reports the *aggregate*
samples per second of all processes that ran at once, with its ratio to the first
configuration of the same run (one process, ``--threads`` threads, ``OMP_WAIT_POLICY=PASSIVE``,
the Makefile's default). Every configuration is timed ``--repeats`` times, interleaved, and the
median is printed, so that a host whose speed drifts during the run affects all of them alike.

    .venv/bin/python bench/bench_parallel.py                    # md2, 2 cores
    .venv/bin/python bench/bench_parallel.py --variant steps --repeats 3

Configurations (P processes x T threads, policy):

* ``1x2 PASSIVE``: one run, two OpenMP threads that sleep while they wait (Makefile default);
* ``1x2 ACTIVE``: the same, the waiting thread spins (faster when nothing else runs, slower
  when another process wants the core);
* ``1x1``: one run, one thread (no OpenMP waits at all);
* ``2x1``: two runs side by side, one thread each, started together; their samples per second
  are added (how seeds could share two cores).

Beside the samples per second: the step's FLOP (``torch.utils.flop_counter``, as in
bench_train.py), each configuration's aggregate executed GFLOP/s and its share of the fp32
matmul baseline of *all* the cores the configurations use (2048^2 on as many threads as the
largest configuration's processes x threads, measured before and after the configurations,
the mean used): the figure for the machine as a whole, so that ``2x1``, the way `make repro`
runs two stages at once, is judged against the same peak as ``1x2``.

The figures are ratios within one run on one host; say which host (``lscpu``) when quoting them.
"""
from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

CONFIGS = (("1x2 PASSIVE", 1, 2, "PASSIVE"), ("1x2 ACTIVE", 1, 2, "ACTIVE"), ("1x1", 1, 1, "PASSIVE"),
           ("2x1", 2, 1, "PASSIVE"))


def samples_per_s(output: str, variant: str) -> float:
    """The samples/s column of ``variant``'s row in bench_train.py's table."""
    for line in output.splitlines():
        fields = line.split()
        if fields and fields[0] == variant and len(fields) >= 5 and re.fullmatch(r"[0-9.]+", fields[4]):
            return float(fields[4])
    raise RuntimeError(f"no row for {variant!r} in bench_train.py's output:\n{output[-3000:]}")


def run_config(processes: int, threads: int, policy: str, variant: str, steps: int, profile: str) -> float:
    """Aggregate samples/s of ``processes`` bench_train.py runs started together."""
    cmd = [sys.executable, str(HERE / "bench_train.py"), "--variants", variant, "--threads", str(threads),
           "--steps", str(steps), "--warmup", "2", "--no-flops", "--profile", profile]
    env = {**os.environ, "OMP_WAIT_POLICY": policy}
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for _ in range(processes)]
    outputs = [p.communicate()[0] for p in procs]
    for p, out in zip(procs, outputs):
        if p.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}):\n{out[-3000:]}")
    return sum(samples_per_s(out, variant) for out in outputs)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", default="md2", help="md2, he, rnw or steps")
    parser.add_argument("--steps", type=int, default=8, help="timed steps per process")
    parser.add_argument("--repeats", type=int, default=2, help="interleaved repeats per configuration")
    parser.add_argument("--profile", default=str(HERE.parent / "profiles" / "default.yaml"))
    parser.add_argument("--no-flops", action="store_true", help="skip the FLOP count and the matmul baseline")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.steps < 1:
        parser.error("--repeats and --steps must be >= 1")
    cores = max(processes * threads for _, processes, threads, _ in CONFIGS)
    flops = batch = peak = None
    if not args.no_flops:
        flops, batch = step_cost(args.variant, args.profile)
        peak_before = machine_matmul(cores)
        print(f"  {args.variant}: {flops / 1e9:.2f} GFLOP per step of batch {batch}; "
              f"fp32 matmul 2048^2 on {cores} threads before: {peak_before:.0f} GFLOP/s", flush=True)
    found: dict[str, list[float]] = {name: [] for name, *_ in CONFIGS}
    for r in range(args.repeats):
        for name, processes, threads, policy in CONFIGS:
            rate = run_config(processes, threads, policy, args.variant, args.steps, args.profile)
            found[name].append(rate)
            print(f"  repeat {r + 1}: {name:<12} {rate:6.2f} samples/s", flush=True)
    if not args.no_flops:
        peak_after = machine_matmul(cores)
        peak = (peak_before + peak_after) / 2
    base = statistics.median(found[CONFIGS[0][0]])
    print(f"\n{args.variant} training step, default-profile size, aggregate samples/s (median of {args.repeats}), "
          f"{os.cpu_count()} CPUs" + ("" if peak is None else
          f"; fp32 matmul baseline on {cores} threads {peak:.0f} GFLOP/s ({peak_before:.0f} before, "
          f"{peak_after:.0f} after)"))
    print(f"{'processes x threads, policy':<30}{'samples/s':>10}{'vs 1x2 PASSIVE':>16}"
          + ("" if peak is None else f"{'GFLOP/s':>9}{'of matmul':>11}"))
    for name, *_ in CONFIGS:
        rate = statistics.median(found[name])
        row = f"{name:<30}{rate:>10.2f}{rate / base:>16.2f}"
        if peak is not None:
            executed = rate / batch * flops / 1e9  # steps per second x FLOP per step
            row += f"{executed:>9.1f}{executed / peak:>11.3f}"
        print(row)
    return 0


def step_cost(variant: str, profile: str) -> tuple[int, int]:
    """(FLOP of one training step, its batch size) of ``variant`` as bench_train.py counts it."""
    import bench_train
    import torch

    torch.set_num_threads(1)
    ns = argparse.Namespace(warmup=0, steps=1, batch=0, height=0, width=0, device="cpu", engine=[], set=[])
    cfg = bench_train.variant_config(bench_train.read_params(profile), variant, ns)
    return bench_train.step_flops(cfg), cfg.engine.batch_size


def machine_matmul(threads: int) -> float:
    """fp32 2048^2 matmul GFLOP/s on ``threads`` threads of this process (no training runs meanwhile)."""
    import bench_train
    import torch

    torch.set_num_threads(threads)
    try:
        return bench_train.matmul_gflops()
    finally:
        torch.set_num_threads(1)


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))

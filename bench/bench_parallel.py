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
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.steps < 1:
        parser.error("--repeats and --steps must be >= 1")
    found: dict[str, list[float]] = {name: [] for name, *_ in CONFIGS}
    for r in range(args.repeats):
        for name, processes, threads, policy in CONFIGS:
            rate = run_config(processes, threads, policy, args.variant, args.steps, args.profile)
            found[name].append(rate)
            print(f"  repeat {r + 1}: {name:<12} {rate:6.2f} samples/s", flush=True)
    base = statistics.median(found[CONFIGS[0][0]])
    print(f"\n{args.variant} training step, default-profile size, aggregate samples/s (median of {args.repeats}), "
          f"{os.cpu_count()} CPUs")
    print(f"{'processes x threads, policy':<30}{'samples/s':>10}{'vs 1x2 PASSIVE':>16}")
    for name, *_ in CONFIGS:
        rate = statistics.median(found[name])
        print(f"{name:<30}{rate:>10.2f}{rate / base:>16.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

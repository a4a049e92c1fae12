"""`make bench`: every benchmark script with modest settings, one after the other.

Each script prints its own figures next to a baseline measured in the same run (these
machines are noisy: compare ratios, not absolute times). Pass --quick for a shorter run.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
RUNS = {
    "generate": (["bench_generate.py", "--profile", "default", "--frames", "20"],
                 ["bench_generate.py", "--profile", "smoke", "--frames", "10"]),
    "depth latency": (["bench_depth_latency.py", "--repeats", "9"],
                      ["bench_depth_latency.py", "--only", "r18w0.5,r50", "--sizes", "96x320", "--repeats", "5"]),
    "training throughput": (["bench_train.py"], ["bench_train.py", "--steps", "3", "--warmup", "1"]),
    "engine overhead": (["bench_engine.py"], ["bench_engine.py", "--steps", "10"]),
    "threads, wait policy, processes": (["bench_parallel.py"], ["bench_parallel.py", "--steps", "3", "--repeats", "1"]),
    "validation of a night run": (["bench_validation.py", "--data", str(HERE.parent / "data/synthnight")],
                                  ["bench_validation.py", "--data", str(HERE.parent / "data/synthnight"), "--rounds", "1"]),
}
#: runs that read the dataset `make repro` renders; skipped (and said so) before it exists
NEEDS = {"validation of a night run": HERE.parent / "data/synthnight/dataset.json"}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="shorter settings")
    args = parser.parse_args(argv)
    env = {**os.environ, "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "PASSIVE")}
    failed = []
    for name, (full, quick) in RUNS.items():
        cmd = [sys.executable, str(HERE / (quick if args.quick else full)[0]), *(quick if args.quick else full)[1:]]
        print(f"\n===== {name}: {' '.join(cmd[1:])}", flush=True)
        if name in NEEDS and not NEEDS[name].is_file():
            print(f"skipped: {NEEDS[name]} is missing (run `make repro` first)", flush=True)
            continue
        if subprocess.run(cmd, env=env).returncode != 0:
            failed.append(name)
    if failed:
        print(f"\nfailed: {failed}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))

"""The before/after table in one sitting: the training step of an earlier commit against
this checkout's, alternated round by round on the same host, beside the fp32 matmul baseline of
the same run.

The earlier commit (default ``8c0daf8``, the code of the reference step figures in bench_train.py) is
unpacked with ``git archive`` into a temporary folder and its own ``bench/bench_train.py`` runs
there with this interpreter, so both sides use the same torch, the same threads and the same
OpenMP wait policy (inherited from the environment), and each side its own default profile.
Three arms per round, in this order:

* ``ref``: the earlier commit's step (its profile: the full-size photometric loss);
* ``now``: this checkout's step on its default profile (the per-scale loss,
  ``loss.photometric_resolution: per_scale_sfm``: another objective, docs/method.md);
* ``now, full loss``: this checkout's step with ``loss.photometric_resolution=full``, the ref's
  objective computed by today's code (the same loss and gradients up to float rounding:
  tests/test_depth_loss_reference.py), the arm that answers "the same work, how much faster".

Each arm is one ``bench_train.py --variants ... --steps N --warmup W`` process; its median ms
per step is read from the ``measured <variant>: <ms> ms/step`` line both versions print. The
table gives, per arm and variant, the median over rounds (and the range), samples per second,
executed GFLOP/s (FLOP per step from this checkout's ``torch.utils.flop_counter``; the ref arm
takes the full-loss arm's count, the same objective) and its share of the median matmul baseline
measured between the arms, and the speed-up over ``ref``.

    .venv/bin/python bench/bench_before_after.py                       # 2 threads, 3 rounds
    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/bench_before_after.py --threads 1
    .venv/bin/python bench/bench_before_after.py --ref 8f5cc10 --rounds 5 --variants md2
    .venv/bin/python bench/bench_before_after.py --profile profiles/paper_nuscenes.yaml --height 96 --width 320 \
        --variants steps --set sie.train_frames=all --rounds 2 --steps 3 --warmup 1   # the paper-size step

``--set`` applies to the ``now`` arms only: at 8c0daf8 the paper profile ran the SIE on every frame
(``sie.train_frames: all``, the release's own work), which today's profile leaves to that override.
"""
from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tarfile
import tempfile
from io import BytesIO
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

from bench_train import REFERENCE_COMMIT, matmul_gflops  # noqa: E402

MEASURED = re.compile(r"measured (\S+): (\d+) ms/step(?:, ([\d.]+) GFLOP)?")


def unpack(ref: str, dest: Path) -> Path:
    """Write the tree of commit ``ref`` into ``dest`` (``git archive``; nothing in this checkout changes)."""
    try:
        blob = subprocess.run(["git", "archive", "--format=tar", ref], cwd=ROOT, capture_output=True, check=True).stdout
    except subprocess.CalledProcessError as err:
        raise SystemExit(f"bench_before_after: git archive {ref!r} failed: {err.stderr.decode().strip()}") from None
    with tarfile.open(fileobj=BytesIO(blob)) as tar:
        tar.extractall(dest, filter="data")
    if not (dest / "bench" / "bench_train.py").is_file():
        raise SystemExit(f"bench_before_after: commit {ref} has no bench/bench_train.py to time")
    return dest


def run_arm(tree: Path, args: argparse.Namespace, extra: list[str]) -> dict[str, tuple[float, float | None]]:
    """One bench_train.py process in ``tree``: {variant: (ms per step, GFLOP per step or None)}."""
    cmd = [sys.executable, str(tree / "bench" / "bench_train.py"), "--threads", str(args.threads),
           "--variants", args.variants, "--steps", str(args.steps), "--warmup", str(args.warmup),
           "--batch", str(args.batch), "--height", str(args.height), "--width", str(args.width),
           "--profile", str(tree / args.profile), *extra]
    proc = subprocess.run(cmd, cwd=tree, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(tree)})
    if proc.returncode != 0:
        raise SystemExit(f"bench_before_after: {' '.join(cmd)} failed in {tree}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    found = {m.group(1): (float(m.group(2)), float(m.group(3)) if m.group(3) else None) for m in MEASURED.finditer(proc.stdout)}
    missing = [v for v in args.variants.split(",") if v not in found]
    if missing:
        raise SystemExit(f"bench_before_after: no 'measured' line for {missing} in the output of {' '.join(cmd)}")
    return found


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ref", default=REFERENCE_COMMIT, help="the earlier commit (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=2, help="threads of every arm (the reference figures used 2)")
    parser.add_argument("--rounds", type=int, default=3, help="alternations of the three arms")
    parser.add_argument("--variants", default="md2,steps")
    parser.add_argument("--steps", type=int, default=5, help="timed steps per arm and variant")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--batch", type=int, default=4, help="batch of every arm (both default profiles: 4)")
    parser.add_argument("--height", type=int, default=64, help="frame height of every arm (both default profiles: 64)")
    parser.add_argument("--width", type=int, default=192, help="frame width of every arm (both default profiles: 192)")
    parser.add_argument("--profile", default="profiles/default.yaml",
                        help="params profile, relative to each tree (each side reads its own version of it)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override for the two 'now' arms (bench_train.py --set; the ref's bench may predate it)")
    args = parser.parse_args(argv)
    if min(args.rounds, args.steps, args.batch, args.height, args.width) < 1:
        parser.error("--rounds, --steps, --batch, --height and --width must be at least 1")
    torch.set_num_threads(args.threads)
    now_sets = [arg for item in args.set for arg in ("--set", item)]
    arms = {"ref": [], "now": now_sets, "now, full loss": [*now_sets, "--set", "loss.photometric_resolution=full"]}
    times: dict[str, dict[str, list[float]]] = {arm: {} for arm in arms}
    flops: dict[str, dict[str, float]] = {arm: {} for arm in arms}
    baselines = [matmul_gflops()]
    policy = os.environ.get("OMP_WAIT_POLICY", "library default")
    with tempfile.TemporaryDirectory(prefix="bench_before_after_") as tmp:
        old = unpack(args.ref, Path(tmp))
        print(f"ref {args.ref} unpacked in {old}; {args.threads} thread(s), OMP_WAIT_POLICY {policy}; "
              f"fp32 matmul 2048^2 {baselines[0]:.0f} GFLOP/s", flush=True)
        for r in range(args.rounds):
            for arm, extra in arms.items():
                tree = old if arm == "ref" else ROOT
                for variant, (ms, gflop) in run_arm(tree, args, extra).items():
                    times[arm].setdefault(variant, []).append(ms)
                    if gflop is not None:
                        flops[arm][variant] = gflop
                baselines.append(matmul_gflops())
                print(f"  round {r + 1}/{args.rounds} {arm}: "
                      + ", ".join(f"{v} {times[arm][v][-1]:.0f} ms" for v in args.variants.split(","))
                      + f"; matmul {baselines[-1]:.0f} GFLOP/s", flush=True)
    flops["ref"] = dict(flops["now, full loss"])  # the ref's objective is the full-size loss
    peak = statistics.median(baselines)
    print(f"\ntraining step {args.height}x{args.width}, batch {args.batch}, ref {args.ref}, {args.threads} thread(s), "
          f"OMP_WAIT_POLICY {policy}, median of {args.rounds} rounds "
          f"(range), {args.steps} steps each after {args.warmup} warm-up; fp32 matmul baseline {peak:.0f} GFLOP/s "
          f"(median of {len(baselines)}, {min(baselines):.0f}-{max(baselines):.0f})")
    print(f"{'arm':<16}{'variant':<9}{'ms/step':>9}{'range':>13}{'samples/s':>11}{'GFLOP/step':>12}"
          f"{'GFLOP/s':>9}{'of matmul':>11}{'vs ref':>8}")
    for arm in arms:
        for variant, series in times[arm].items():
            ms = statistics.median(series)
            gflop = flops[arm].get(variant)
            rate = gflop / (ms / 1e3) if gflop else float("nan")
            speedup = statistics.median(times["ref"][variant]) / ms
            print(f"{arm:<16}{variant:<9}{ms:>9.0f}{f'{min(series):.0f}-{max(series):.0f}':>13}"
                  f"{args.batch * 1e3 / ms:>11.2f}{gflop or float('nan'):>12.2f}{rate:>9.1f}{rate / peak:>11.3f}{speedup:>7.2f}x")
    return 0


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))

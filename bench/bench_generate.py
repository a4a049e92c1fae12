"""Benchmark SynthNight rendering and the generate stage.

Prints frames rendered per second (day, night, night + matched day, each with LiDAR; median
time per frame) at the profile's resolution on one core, and the wall time and total CPU time
of ``stages.dag.generate.run`` on the profile, next to a baseline measured in the same run: the
time to draw one frame's Gaussian noise (H x W x 3 float32) with numpy, so figures from noisy,
shared machines can be compared as ratios.

    .venv/bin/python bench/bench_generate.py --profile default
    .venv/bin/python bench/bench_generate.py --profile smoke --frames 10 --skip-run
    .venv/bin/python bench/bench_generate.py --profile default --frames 10 --skip-run --dispatch host

Render rates are measured in this process, by default pinned to the x86-64 baseline as
generate's render processes are (stages/datasets/synthnight/determinism.py); ``--dispatch host``
measures them with the host's SIMD dispatch, for the cost of the pinning.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from stages.config import build  # noqa: E402
from stages.datasets.synthnight import looks  # noqa: E402
from stages.datasets.synthnight.determinism import baseline_environment, pin_render_process  # noqa: E402
from stages.datasets.synthnight.sequence import build_renderer  # noqa: E402
from stages.dag.generate import SMOKE, GenerateConfig, plan, run  # noqa: E402


def baseline_seconds(height: int, width: int, repeats: int = 50) -> float:
    """Median time of one frame's worth of Gaussian noise."""
    rng = np.random.default_rng(0)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        rng.standard_normal((height, width, 3), dtype=np.float32)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def render_rate(cfg: GenerateConfig, condition: str, look: str, with_day: bool, frames: int) -> tuple[float, float]:
    """Median seconds per Renderer.render call on one core (world building excluded), and
    the median baseline time measured between the frames (so both see the same load)."""
    job = next(j for j in plan(cfg) if j.condition == condition and (condition == "day" or j.look == look))
    job = type(job)(**{**job.__dict__, "frames": max(job.frames, frames)})
    renderer = build_renderer(job)
    night = looks.NIGHT_LOOKS.get(look)
    renderer.render(0, condition, night, looks.DAY, np.random.default_rng(0), with_day=with_day)  # warm-up
    times, base = [], []
    for i in range(1, frames + 1):
        t0 = time.perf_counter()
        renderer.render(i, condition, night, looks.DAY, np.random.default_rng(i), with_day=with_day)
        times.append(time.perf_counter() - t0)
        base.append(baseline_seconds(cfg.height, cfg.width, repeats=5))
    return float(np.median(times)), float(np.median(base))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--profile", choices=("smoke", "default"), default="default")
    parser.add_argument("--frames", type=int, default=30, help="frames per rate measurement")
    parser.add_argument("--skip-run", action="store_true", help="only measure render rates")
    parser.add_argument("--workers", type=int, default=None, help="override generate.workers for the run")
    parser.add_argument("--dispatch", choices=("pinned", "host"), default="pinned",
                        help="render rates with the render processes' baseline code (pinned, what generate runs) "
                             "or with this host's SIMD dispatch (host)")
    args = parser.parse_args(argv)
    if args.dispatch == "pinned" and os.environ.get("NPY_DISABLE_CPU_FEATURES") != \
            baseline_environment()["NPY_DISABLE_CPU_FEATURES"]:
        # numpy and libm read their dispatch settings at start: run again in the pinned environment
        os.execve(sys.executable, [sys.executable, *sys.argv], {**os.environ, **baseline_environment()})
    if args.dispatch == "pinned":
        pin_render_process()
    cv2.setNumThreads(1)
    overrides = dict(SMOKE) if args.profile == "smoke" else {}
    if args.workers is not None:
        overrides["workers"] = args.workers
    cfg = build(GenerateConfig, overrides, "generate")
    base = baseline_seconds(cfg.height, cfg.width)
    print(f"profile {args.profile}: {cfg.height}x{cfg.width}, cpu count {os.cpu_count()}, dispatch {args.dispatch}")
    print(f"baseline: one frame of Gaussian noise {base * 1e3:.2f} ms")
    for label, condition, look, with_day in (("day", "day", "", False), ("night nuscenes", "night", "nuscenes", False),
                                             ("night robotcar", "night", "robotcar", False),
                                             ("night + matched day", "night", "robotcar", True)):
        sec, base_here = render_rate(cfg, condition, look, with_day, args.frames)
        print(f"{label:22s} {1 / sec:6.1f} frames/s  ({1e3 * sec:6.1f} ms/frame = {sec / base_here:6.1f} x baseline "
              f"of {base_here * 1e3:.2f} ms measured between the frames)")
    if args.skip_run:
        return
    frames = sum(j.frames for j in plan(cfg))
    with tempfile.TemporaryDirectory() as tmp:
        cpu0 = _cpu_seconds()
        t0 = time.perf_counter()
        result = run(cfg, Path(tmp) / "data", Path(tmp) / "figures")
        wall = time.perf_counter() - t0
        cpu = _cpu_seconds() - cpu0
    base_after = baseline_seconds(cfg.height, cfg.width)
    print(f"generate.run ({args.profile}, workers={cfg.workers}): {frames} frames in {wall:.1f} s wall, "
          f"{cpu:.1f} s CPU over all processes ({1e3 * cpu / frames:.1f} ms CPU/frame); baseline after the run "
          f"{base_after * 1e3:.2f} ms; realism within range: {result['realism_within']}")


def _cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children."""
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))

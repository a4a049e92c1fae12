"""How often do the report's two intervals cover a zero difference, given this benchmark's
seed-to-seed and image-to-image spread? A simulation calibrated on two scored methods.

The report gives, for two methods trained with the same seeds, the paired two-level bootstrap
over images and seeds and the Student-t interval over the per-seed differences
(:func:`stages.evaluation.statistics.paired_bootstrap`, :func:`~stages.evaluation.statistics.seed_t_interval`).
This script reads the evaluate stage's per-image files of methods A and B, splits their per-image
AbsRel differences D (seeds x images) into a seed level (each seed's mean difference, whose sample
std is sigma_seed) and the residuals within a seed, and draws ``--trials`` synthetic benchmarks
with a true difference of zero:

    D*[s, i] = alpha_s + R[s', j_i],   alpha_s ~ N(0, sigma_seed^2),

with ``--seeds`` seeds (default: as many as the runs have), the images j resampled from the
observed ones and the residual rows R taken from the observed seeds in turn. Each synthetic
benchmark gets both intervals at 95%; the printed coverage is the share that contains 0 (a
correct 95% interval covers 95% of the time; the share that excludes 0 is the rate of
false "significant" differences). Each trial draws new images as well as new seed effects, so
the t interval, which takes the test images as given, covers less where the seed-level spread
is small beside the images' sampling error, and the bootstrap covers less where it is large.

    .venv/bin/python scripts/seed_interval_coverage.py artifacts/metrics/synthnight steps rnw
    .venv/bin/python scripts/seed_interval_coverage.py artifacts/metrics/synthnight steps rnw --seeds 6

(after ``make repro``; docs/diagnostics.md section 21 has the figures.)
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from stages.evaluation.tables_and_figures import load_per_image, seeded_runs  # noqa: E402
from stages.evaluation.statistics import paired_bootstrap, seed_image_matrices, seed_t_interval  # noqa: E402


def paired_differences(metrics_dir: Path, a: str, b: str, split: str = "night_test", gt_kind: str = "dense",
                       key: str = "abs_rel") -> np.ndarray:
    """(S, N) per-image ``key`` differences A - B on the images and seeds both methods share,
    rows in A's seed order.

    Raises:
        ValueError: a method without per-image files in ``metrics_dir``, or the two methods
            trained with different seeds (the seed-level interval needs paired seeds).
    """
    runs = seeded_runs(load_per_image(metrics_dir), split, gt_kind, key)
    for m in (a, b):
        if m not in runs:
            raise ValueError(f"{metrics_dir}/per_image/{m}.json: no seeded per-image {key} on {split} / {gt_kind}"
                             f" (methods with seeds there: {sorted(runs)})")
    _, ma, mb, paired = seed_image_matrices(runs[a], runs[b])
    if not paired:
        raise ValueError(f"{a} ran seeds {sorted(runs[a])} and {b} {sorted(runs[b])}: they must be the same seeds"
                         " (two or more)")
    return ma - mb


def coverage(d: np.ndarray, seeds: int, trials: int, n_boot: int, rng: np.random.Generator
             ) -> dict[str, float]:
    """Coverage of 0 by the bootstrap and the t interval over ``trials`` null benchmarks
    calibrated on the (S, N) differences ``d`` (module docstring); also ``sigma_seed``."""
    if d.shape[0] < 2:
        raise ValueError(f"coverage: needs two or more seeds to estimate the seed-level spread, got {d.shape[0]}")
    if seeds < 2:
        raise ValueError(f"coverage: --seeds must be >= 2, got {seeds}")
    seed_means = d.mean(axis=1)
    sigma_seed = float(seed_means.std(ddof=1))
    residuals = d - seed_means[:, None]
    covered_boot = covered_t = 0
    zeros = np.zeros((seeds, d.shape[1]))
    for trial in tqdm(range(trials), desc="null benchmarks", unit="trial"):
        alpha = rng.normal(0.0, sigma_seed, seeds)
        images = rng.integers(0, d.shape[1], d.shape[1])
        rows = residuals[np.arange(seeds) % d.shape[0]][:, images]
        sim = alpha[:, None] + rows
        boot = paired_bootstrap(sim, zeros, paired_seeds=True, n_boot=n_boot, seed=trial)
        low, high = seed_t_interval(sim, zeros)
        covered_boot += boot.low <= 0.0 <= boot.high
        covered_t += low <= 0.0 <= high
    return {"bootstrap": covered_boot / trials, "t": covered_t / trials, "sigma_seed": sigma_seed}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("metrics_dir", type=Path, help="the evaluate stage's artifacts/metrics/<dataset>")
    parser.add_argument("a", help="method A (a variant trained with seeds)")
    parser.add_argument("b", help="method B, trained with the same seeds")
    parser.add_argument("--split", default="night_test")
    parser.add_argument("--gt-kind", default="dense")
    parser.add_argument("--seeds", type=int, default=0, help="seeds per synthetic benchmark (0: as many as the runs)")
    parser.add_argument("--trials", type=int, default=400, help="synthetic benchmarks")
    parser.add_argument("--n-boot", type=int, default=1000, help="bootstrap replicates per benchmark")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulation")
    args = parser.parse_args(argv)
    d = paired_differences(args.metrics_dir, args.a, args.b, args.split, args.gt_kind)
    seeds = args.seeds or d.shape[0]
    found = coverage(d, seeds, args.trials, args.n_boot, np.random.default_rng(args.seed))
    # a coverage estimated from `trials` draws has a binomial standard error
    se = np.sqrt(0.95 * 0.05 / args.trials)
    print(f"{args.a} - {args.b} on {args.split} / {args.gt_kind}: observed per-seed differences "
          f"{np.round(d.mean(axis=1), 4).tolist()}, sigma_seed {found['sigma_seed']:.4f}, {d.shape[1]} images")
    print(f"null benchmarks with {seeds} seeds, {args.trials} trials (a 95% interval: 0.950 +- {se:.3f}):")
    print(f"  paired bootstrap over images and seeds covers 0 in {found['bootstrap']:.3f}")
    print(f"  t interval over the seeds covers 0 in          {found['t']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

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

(after ``make repro``; docs/findings.md#seeds-and-intervals has the figures.)

The benchmark's own statistic (docs/benchmark_design.md: the chain mean with SE^2 = sigma^2 / n +
tau^2 / n_seq, sigma pooled over the run's pairs, t quantiles) is checked the same way by
:func:`chain_coverage`, which resamples both levels it claims to cover: each null benchmark
draws ``--seeds`` chains (chain effects from N(0, sigma^2), sigma the SD of the observed d_s,
within-chain residual rows from the observed chains in turn) and ``n_seq`` test sequences with
replacement from the observed ones (a sequence keeps its frames; the difference is centred so
that its true value is 0). ``--pairs`` such null pairs are drawn per benchmark and their sigma
pooled, as the run pools over its pairs (nu = pairs * (seeds - 1)); every pair is an A/A row,
so the share of intervals that exclude 0 is the A/A false-positive rate. A second pass adds the
benchmarks' mean MDE to every difference and prints the share of intervals that exclude 0, the
power at the MDE (80% by construction when the SE is right). ``--synthetic SIGMA TAU`` draws the
observed differences themselves (4 sequences of 50 frames, image SD 0.05, 3 chains) instead of
reading a run:

    .venv/bin/python scripts/seed_interval_coverage.py artifacts/metrics/synthnight md2 md2_aa --chain
    .venv/bin/python scripts/seed_interval_coverage.py --synthetic 0.016 0.012 --chain --seeds 8
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from stages.config import InputError  # noqa: E402
from stages.evaluation.tables_and_figures import load_per_image, seeded_runs  # noqa: E402
from stages.evaluation.statistics import (ChainDifference, chain_differences, paired_bootstrap,  # noqa: E402
                                         pooled_sigma, seed_image_matrices, seed_t_interval, sequence_tau)


class CoverageError(InputError, ValueError):
    """Score files that cannot be paired, or too few chains; the message names the file or option."""


def paired_differences(metrics_dir: Path, a: str, b: str, split: str = "night_test", gt_kind: str = "dense",
                       key: str = "abs_rel") -> np.ndarray:
    """(S, N) per-image ``key`` differences A - B on the images and seeds both methods share,
    rows in A's seed order.

    Raises:
        CoverageError: a method without per-image files in ``metrics_dir``, or the two methods
            trained with different seeds (the seed-level interval needs paired seeds).
    """
    runs = seeded_runs(load_per_image(metrics_dir), split, gt_kind, key)
    for m in (a, b):
        if m not in runs:
            raise CoverageError(f"{metrics_dir}/per_image/{m}.json: no seeded per-image {key} on {split} / {gt_kind}"
                             f" (methods with seeds there: {sorted(runs)})")
    _, ma, mb, paired = seed_image_matrices(runs[a], runs[b])
    if not paired:
        raise CoverageError(f"{a} ran seeds {sorted(runs[a])} and {b} {sorted(runs[b])}: they must be the same seeds"
                         " (two or more)")
    return ma - mb


def coverage(d: np.ndarray, seeds: int, trials: int, n_boot: int, rng: np.random.Generator
             ) -> dict[str, float]:
    """Coverage of 0 by the bootstrap and the t interval over ``trials`` null benchmarks
    calibrated on the (S, N) differences ``d`` (module docstring); also ``sigma_seed``."""
    if d.shape[0] < 2:
        raise CoverageError(f"coverage: needs two or more seeds to estimate the seed-level spread, got {d.shape[0]}")
    if seeds < 2:
        raise CoverageError(f"coverage: --seeds must be >= 2, got {seeds}")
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


def paired_differences_with_keys(metrics_dir: Path, a: str, b: str, split: str = "night_test",
                                 gt_kind: str = "dense", key: str = "abs_rel") -> tuple[np.ndarray, list[str]]:
    """:func:`paired_differences` and the image keys ``"<seq>/<frame>"`` of its columns."""
    runs = seeded_runs(load_per_image(metrics_dir), split, gt_kind, key)
    d = paired_differences(metrics_dir, a, b, split, gt_kind, key)
    keys, _, _, _ = seed_image_matrices(runs[a], runs[b])
    return d, keys


def synthetic_differences(sigma: float, tau: float, rng: np.random.Generator, chains: int = 3, n_seq: int = 4,
                          frames: int = 50, image_sd: float = 0.05) -> tuple[np.ndarray, list[str]]:
    """(chains, n_seq * frames) per-image differences with chain effects N(0, sigma^2), sequence
    effects N(0, tau^2) and per-image noise N(0, image_sd^2) (shared by the chains, as the same
    test image is hard for every chain, plus a tenth of it per chain), and their keys."""
    seq = np.repeat(rng.normal(0.0, tau, n_seq), frames)
    image = rng.normal(0.0, image_sd, n_seq * frames)
    d = (rng.normal(0.0, sigma, chains)[:, None] + (seq + image)[None, :]
         + rng.normal(0.0, image_sd / 10, (chains, n_seq * frames)))
    keys = [f"s{i // frames}/{i % frames:03d}" for i in range(n_seq * frames)]
    return d, keys


def _null_pair(d: np.ndarray, codes: np.ndarray, n_seq: int, seeds: int, sigma_chain: float,
               rng: np.random.Generator) -> tuple[np.ndarray, list[str]]:
    """One null benchmark's (seeds, N*) differences and keys (:func:`chain_coverage`)."""
    per_image = d.mean(axis=0)
    centred = per_image - per_image.mean()
    residuals = d - d.mean(axis=1, keepdims=True) - (per_image - per_image.mean())[None, :]
    drawn = rng.integers(0, n_seq, n_seq)
    cols = np.concatenate([np.flatnonzero(codes == q) for q in drawn])
    keys = [f"q{k}/{c}" for k, q in enumerate(drawn) for c in np.flatnonzero(codes == q)]
    alpha = rng.normal(0.0, sigma_chain, seeds)
    rows = residuals[np.arange(seeds) % d.shape[0]][:, cols]
    return alpha[:, None] + centred[cols][None, :] + rows, keys


def chain_coverage(d: np.ndarray, keys: list[str], seeds: int, pairs: int, trials: int, n_boot: int,
                   rng: np.random.Generator) -> dict[str, float]:
    """Coverage of 0 by the chain statistic's 95% interval, the A/A false-positive rate and the
    power at the MDE over ``trials`` null benchmarks calibrated on the (S, N) differences ``d``
    with image keys ``keys`` (module docstring). Returns coverage (of the first pair),
    aa_false_positive (over every pair), power_at_mde, mde (mean over the null benchmarks), nu,
    sigma_chain and n_seq."""
    if d.shape[0] < 2 or seeds < 2 or pairs < 1:
        raise CoverageError(f"chain_coverage: needs two or more observed chains ({d.shape[0]}), --seeds >= 2 "
                         f"({seeds}) and --pairs >= 1 ({pairs})")
    seqs = [k.split("/", 1)[0] for k in keys]
    names = list(dict.fromkeys(seqs))
    codes = np.array([names.index(q) for q in seqs])
    sigma_chain = float(chain_differences(d, np.zeros_like(d)).std(ddof=1))

    def benchmarks(shift: float) -> list[list[ChainDifference]]:
        out = []
        for _ in tqdm(range(trials), desc=f"null benchmarks (shift {shift:+.4f})", unit="trial"):
            found = []
            for p in range(pairs):
                sim, sim_keys = _null_pair(d, codes, len(names), seeds, sigma_chain, rng)
                sim = sim + shift
                zeros = np.zeros_like(sim)
                dd = chain_differences(sim, zeros)
                tau, n_seq = sequence_tau(sim, zeros, sim_keys, n_boot=n_boot, seed=int(rng.integers(2**31)))
                found.append(ChainDifference(f"p{p}", "null", float(dd.mean()), float(dd.std(ddof=1)), seeds, tau,
                                             n_seq, sim.shape[1]))
            pooled = pooled_sigma([(x.sigma, x.n) for x in found])
            out.append([x.with_pooled(*pooled) for x in found])
        return out

    null = benchmarks(0.0)
    coverage_first = float(np.mean([not b[0].detected for b in null]))
    false_positive = float(np.mean([x.detected for b in null for x in b]))
    mde = float(np.mean([b[0].mde for b in null]))
    power = float(np.mean([b[0].detected for b in benchmarks(mde)]))
    return {"coverage": coverage_first, "aa_false_positive": false_positive, "power_at_mde": power, "mde": mde,
            "nu": null[0][0].nu, "sigma_chain": sigma_chain, "n_seq": len(names)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("metrics_dir", type=Path, nargs="?", help="the evaluate stage's artifacts/metrics/<dataset>")
    parser.add_argument("a", nargs="?", help="method A (a variant trained with seeds)")
    parser.add_argument("b", nargs="?", help="method B, trained with the same seeds")
    parser.add_argument("--chain", action="store_true", help="check the chain statistic (docs/benchmark_design.md)")
    parser.add_argument("--pairs", type=int, default=6, help="--chain: null pairs pooled per benchmark")
    parser.add_argument("--synthetic", type=float, nargs=2, metavar=("SIGMA", "TAU"),
                        help="--chain: draw the observed differences (chain SD, sequence SD) instead of reading a run")
    parser.add_argument("--split", default="night_test")
    parser.add_argument("--gt-kind", default="dense")
    parser.add_argument("--seeds", type=int, default=0, help="seeds per synthetic benchmark (0: as many as the runs)")
    parser.add_argument("--trials", type=int, default=400, help="synthetic benchmarks")
    parser.add_argument("--n-boot", type=int, default=1000, help="bootstrap replicates per benchmark")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulation")
    args = parser.parse_args(argv)
    if args.chain:
        return _main_chain(args)
    if args.metrics_dir is None or args.b is None:
        parser.error("give metrics_dir, a and b (or --chain --synthetic SIGMA TAU)")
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


def _main_chain(args) -> int:
    rng = np.random.default_rng(args.seed)
    if args.synthetic is not None:
        d, keys = synthetic_differences(*args.synthetic, rng)
        what = f"synthetic differences (sigma {args.synthetic[0]}, tau {args.synthetic[1]})"
    else:
        if args.metrics_dir is None or args.b is None:
            raise SystemExit("seed_interval_coverage: --chain needs metrics_dir, a and b, or --synthetic SIGMA TAU")
        d, keys = paired_differences_with_keys(args.metrics_dir, args.a, args.b, args.split, args.gt_kind)
        what = f"{args.a} - {args.b} on {args.split} / {args.gt_kind}"
    seeds = args.seeds or d.shape[0]
    found = chain_coverage(d, keys, seeds, args.pairs, args.trials, args.n_boot, rng)
    se = np.sqrt(0.95 * 0.05 / args.trials)
    print(f"{what}: {d.shape[0]} chains, {d.shape[1]} images, {found['n_seq']} sequences, "
          f"sigma over chains {found['sigma_chain']:.4f}")
    print(f"null benchmarks with {seeds} chains, {args.pairs} pooled pairs (nu {found['nu']}), {args.trials} trials "
          f"(a 95% interval: 0.950 +- {se:.3f}):")
    print(f"  chain statistic's interval covers 0 in {found['coverage']:.3f}")
    print(f"  A/A false-positive rate               {found['aa_false_positive']:.3f}")
    print(f"  mean MDE {found['mde']:.4f}; power at the MDE {found['power_at_mde']:.3f} (target 0.80)")
    return 0


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))

"""What each candidate benchmark design buys: CPU-minutes of the DAG against the minimum
detectable effect (MDE) of a paired difference, from the spreads a run measured. Runs nothing
unless asked: it only does the arithmetic of the fixed statistic (docs/benchmark_design.md).

The spreads come from the evaluate stage's ``differences.json`` (sigma pooled over every pair of
the run and its A/A rows with its nu, tau of each pair, n_seq) or from ``--sigma/--tau/--n-seq``.
A candidate (``--candidates``, a JSON list) says how it differs from the measured run::

    [{"name": "8 chains", "chains": 8},
     {"name": "CRN, 8 chains", "chains": 8, "sigma_factor": 0.7},
     {"name": "test 32 x 20", "chains": 8, "n_seq": 32, "tau": 0.030},
     {"name": "night x2 + EMA", "chains": 6, "minutes_per_chain": 26.0, "sigma_factor": 0.8}]

``chains`` (n), ``n_seq``, ``tau`` (per-sequence spread of the difference), ``sigma_factor`` (its
sigma as a multiple of the measured one: a guess until a run of that design measures it, and
printed as such), ``minutes_per_chain`` (CPU-minutes of one chain's training and scoring; default
the measured run's ``--minutes-per-chain``) and ``fixed_minutes`` (what does not grow with the
chains: generate, install; default ``--fixed-minutes``). The pooled nu of a candidate is
``pairs * (chains - 1)`` with ``--pairs`` the number of pairs pooled (default: the measured run's
nu / (n - 1)).

    .venv/bin/python bench/design_study.py --differences artifacts/metrics/synthnight/differences.json
    .venv/bin/python bench/design_study.py --sigma 0.016 --tau 0.012 --n-seq 4 --chains 3 --pairs 8 \\
        --minutes-per-chain 25 --candidates '[{"name": "22 chains", "chains": 22}]'
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from stages.evaluation.statistics import chain_se, minimum_detectable_effect  # noqa: E402

DEFAULT_CANDIDATES = [
    {"name": "today (as measured)"},
    {"name": "8 chains", "chains": 8},
    {"name": "22 chains", "chains": 22},
]


def measured(path: Path, split: str, kind: str, pair: str) -> dict:
    """sigma, nu, tau, n_seq and n of ``pair`` (or of the first pair) in a differences.json."""
    node = json.loads(path.read_text())[split][kind]
    pairs = node["pairs"]
    if not pairs:
        raise SystemExit(f"design_study: {path} has no pairs on {split} / {kind}")
    rec = pairs.get(pair) or next(iter(pairs.values()))
    if node["pooled"]["sigma"] is None:
        raise SystemExit(f"design_study: {path} has no pooled sigma on {split} / {kind} (one chain)")
    return {"sigma": node["pooled"]["sigma"], "nu": node["pooled"]["nu"], "tau": rec["tau"],
            "n_seq": rec["n_seq"], "chains": rec["n"]}


def evaluate(base: dict, candidate: dict, pairs: int, minutes_per_chain: float, fixed_minutes: float) -> dict:
    """One candidate's row: chains, n_seq, nu, sigma, tau, SE, MDE and CPU-minutes."""
    n = int(candidate.get("chains", base["chains"]))
    n_seq = int(candidate.get("n_seq", base["n_seq"]))
    tau = float(candidate.get("tau", base["tau"]))
    sigma = base["sigma"] * float(candidate.get("sigma_factor", 1.0))
    nu = pairs * (n - 1)
    se = chain_se(sigma, n, tau, n_seq)
    minutes = float(candidate.get("fixed_minutes", fixed_minutes)) + n * float(
        candidate.get("minutes_per_chain", minutes_per_chain))
    return {"name": candidate.get("name", "?"), "chains": n, "n_seq": n_seq, "nu": nu, "sigma": sigma, "tau": tau,
            "se": se, "mde": minimum_detectable_effect(se, nu) if nu >= 1 else float("nan"),
            "cpu_minutes": minutes, "guessed": any(k in candidate for k in ("sigma_factor", "tau", "n_seq"))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--differences", type=Path, help="the evaluate stage's differences.json")
    parser.add_argument("--split", default="night_test")
    parser.add_argument("--gt-kind", default="dense")
    parser.add_argument("--pair", default="md2-md2_aa", help="the pair whose tau and n_seq are used")
    parser.add_argument("--sigma", type=float, help="pooled SD of d_s (instead of --differences)")
    parser.add_argument("--nu", type=int, default=0, help="its degrees of freedom (with --sigma)")
    parser.add_argument("--tau", type=float, help="per-sequence spread of the difference")
    parser.add_argument("--n-seq", type=int, help="test sequences")
    parser.add_argument("--chains", type=int, help="seed chains of the measured run")
    parser.add_argument("--pairs", type=int, default=0, help="pairs pooled (0: measured nu / (chains - 1))")
    parser.add_argument("--minutes-per-chain", type=float, default=25.0,
                        help="CPU-minutes per seed chain of the measured run (2 cores x wall minutes / chains)")
    parser.add_argument("--fixed-minutes", type=float, default=8.0, help="CPU-minutes that do not grow with chains")
    parser.add_argument("--candidates", default="", help="JSON list of candidates (module docstring)")
    args = parser.parse_args(argv)
    if args.differences is not None:
        base = measured(args.differences, args.split, args.gt_kind, args.pair)
    elif None in (args.sigma, args.tau, args.n_seq, args.chains):
        parser.error("give --differences, or --sigma, --tau, --n-seq and --chains")
    else:
        base = {"sigma": args.sigma, "nu": args.nu, "tau": args.tau, "n_seq": args.n_seq, "chains": args.chains}
    pairs = args.pairs or max(1, base["nu"] // max(base["chains"] - 1, 1))
    try:
        candidates = json.loads(args.candidates) if args.candidates else DEFAULT_CANDIDATES
    except json.JSONDecodeError as exc:
        raise SystemExit(f"design_study: --candidates is not JSON: {exc}") from None
    print(f"measured: sigma {base['sigma']:.4f}, tau {base['tau']:.4f}, {base['n_seq']} test sequences, "
          f"{base['chains']} chains, {pairs} pooled pairs")
    print(f"{'design':32s} {'chains':>6s} {'n_seq':>5s} {'nu':>4s} {'sigma':>7s} {'tau':>7s} {'SE':>7s} "
          f"{'MDE':>7s} {'CPU-min':>8s}")
    for c in candidates:
        row = evaluate(base, c, pairs, args.minutes_per_chain, args.fixed_minutes)
        mark = "  (sigma/tau assumed, not measured)" if row["guessed"] else ""
        print(f"{row['name'][:32]:32s} {row['chains']:6d} {row['n_seq']:5d} {row['nu']:4d} {row['sigma']:7.4f} "
              f"{row['tau']:7.4f} {row['se']:7.4f} {row['mde']:7.4f} {row['cpu_minutes']:8.1f}{mark}")
    return 0


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))

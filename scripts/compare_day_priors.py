"""Is one arm of day priors better than another? A paired comparison over images and seeds.

Each run's ``checkpoints/best.pt`` is scored as the DAG's ``score_day`` stage scores a day
prior (:func:`stages.dag.evaluate.score` with the ``evaluate`` section of ``--params``: dense
GT, the cap, median scaling), as row ``day`` (the test frames as they are: day_test is the
day prior's own test) and row ``oracle_day_views`` (night_test's matched day renderings: the
ceiling of the night methods). The k-th candidate run is paired with the k-th baseline run
(the same seed), and :func:`stages.evaluation.statistics.paired_bootstrap` gives the mean
AbsRel difference (candidate - baseline) with its 95% interval over images and seeds.

    .venv/bin/python scripts/compare_day_priors.py data/synthnight /tmp/compare \\
        --candidate /tmp/sc5/seed1024 /tmp/sc5/seed1 /tmp/sc5/seed2 \\
        --baseline artifacts/train_day/seed1024 artifacts/train_day/seed1 artifacts/train_day/seed2

Scores are written to ``<out>/<arm>/<row>/run<k>/`` (``per_image.json``, ``metrics.json``) and
reused when they are already there, so an interrupted comparison resumes and a second
candidate against the same baseline scores only the candidate (use another ``<out>`` after
retraining a run in place). The decision rule of docs/findings.md#the-day-prior-and-its-bounds reads off the
printed table: adopt when day_test improves with an interval that excludes zero and the day
views of night_test are not significantly worse.

Any training output folder works, not only train_day's: for two arms of a night method (e.g.
``train_night --variant rnw`` with and without an option, docs/findings.md#the-day-prior-and-its-bounds) the
last row, night_test's night frames, is the night method's own test.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from stages.config import build, read_params  # noqa: E402
from stages.dag.evaluate import EvaluateConfig, score  # noqa: E402
from stages.evaluation.statistics import paired_bootstrap, sequence_differences  # noqa: E402

# (row scored, split read, what it measures)
COMPARISONS = (("day", "day_test", "day_test"),
               ("oracle_day_views", "night_test", "night_test day views"),
               ("day", "night_test", "night_test (night frames)"))


def run_seed(run: Path) -> int:
    """The engine seed a train_day output folder was trained with (its config.json)."""
    try:
        return int(json.loads((run / "config.json").read_text())["engine"]["seed"])
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise SystemExit(f"compare_day_priors: cannot read engine.seed from {run / 'config.json'}: {exc}") from exc


def scored(cfg: EvaluateConfig, data_dir: Path, run: Path, out: Path, row: str) -> dict:
    """The per_image.json of ``run``'s best.pt as ``row``, scored into ``out`` unless there."""
    per_image = out / "per_image.json"
    if not per_image.is_file():
        checkpoint = run / "checkpoints" / "best.pt"
        if not checkpoint.is_file():
            raise SystemExit(f"compare_day_priors: {checkpoint} does not exist (a train_day output folder has checkpoints/best.pt)")
        score(cfg, data_dir, checkpoint, out, row, run_seed(run))
    return json.loads(per_image.read_text())


def per_image_abs_rel(per_image: dict, split: str, source: Path) -> tuple[list[tuple[str, str]], np.ndarray]:
    """(image keys, AbsRel per image) of ``split``'s dense GT rows."""
    if split not in per_image:
        raise SystemExit(f"compare_day_priors: {source} has no split {split!r} (evaluate.splits must list it)")
    rows = per_image[split]["dense"]
    return [(r["seq"], r["frame"]) for r in rows], np.array([r["abs_rel"] for r in rows])


def per_run(values: np.ndarray) -> str:
    """``"0.268 (0.285, 0.256, 0.265)"``: the mean over runs and images, then each run's mean."""
    return f"{values.mean():.3f} ({', '.join(f'{x:.3f}' for x in values.mean(axis=1))})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("data_dir", type=Path, help="dataset root (the one the day priors trained on)")
    parser.add_argument("out", type=Path, help="folder for the scores (reused when present)")
    parser.add_argument("--candidate", type=Path, nargs="+", required=True, help="train_day output folders, one per seed")
    parser.add_argument("--baseline", type=Path, nargs="+", required=True, help="the same seeds' baseline folders, same order")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"), help="params file whose evaluate section is the protocol")
    args = parser.parse_args(argv)
    if len(args.candidate) != len(args.baseline):
        parser.error(f"--candidate has {len(args.candidate)} runs and --baseline {len(args.baseline)}: pair them seed by seed")
    for c, b in zip(args.candidate, args.baseline):  # before any scoring, where the runs are here
        if (c / "config.json").is_file() and (b / "config.json").is_file() and run_seed(c) != run_seed(b):
            parser.error(f"{c} (seed {run_seed(c)}) is paired with {b} (seed {run_seed(b)}): "
                         "the k-th --candidate and --baseline must share a seed")
    cfg = build(EvaluateConfig, read_params(args.params).get("evaluate"), "evaluate")

    arms = {"candidate": args.candidate, "baseline": args.baseline}
    print("AbsRel (dense GT), candidate - baseline, paired over images and seeds; runs:")
    for k, (c, b) in enumerate(zip(args.candidate, args.baseline)):
        print(f"  {k}: {c}  vs  {b}")
    print("| split | candidate (per run) | baseline (per run) | difference [95% interval] | per sequence |")
    print("|---|---|---|---|---|")
    for row, split, label in COMPARISONS:
        values: dict[str, list[np.ndarray]] = {}
        seeds: dict[str, list] = {}
        keys = None
        for arm, runs in arms.items():
            for k, run in enumerate(runs):
                out = args.out / arm / row / f"run{k}"
                per_image = scored(cfg, args.data_dir, run, out, row)
                seeds.setdefault(arm, []).append(per_image.get("seed"))
                image_keys, abs_rel = per_image_abs_rel(per_image, split, out)
                if keys is not None and image_keys != keys:
                    raise SystemExit(f"compare_day_priors: {out} scored other images of {split} than the first run")
                keys = image_keys
                values.setdefault(arm, []).append(abs_rel)
        unpaired = [f"run {k}: candidate {c} seed {sc}, baseline {bl} seed {sb}"
                    for k, (c, bl, sc, sb) in enumerate(zip(args.candidate, args.baseline, seeds["candidate"], seeds["baseline"]))
                    if sc != sb]
        if unpaired:  # the interval pairs the k-th runs as one seed's two arms
            raise SystemExit("compare_day_priors: the k-th --candidate and --baseline must share a seed; "
                             + "; ".join(unpaired))
        a, b = np.stack(values["candidate"]), np.stack(values["baseline"])
        diff = paired_bootstrap(a, b, paired_seeds=True)
        sequences = sequence_differences(a, b, [f"{seq}/{frame}" for seq, frame in keys])
        diff = dataclasses.replace(diff, sequences=sequences)
        print(f"| {label} | {per_run(a)} | {per_run(b)} | {diff.format()} | {diff.format_sequences()} |")
    return 0


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))

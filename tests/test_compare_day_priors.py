"""scripts/compare_day_priors.py: pairing of runs, the interval it prints, resuming from
written scores and the errors that name what is wrong."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fixtures_scripts import load_script


@pytest.fixture(scope="module")
def compare():
    return load_script("compare_day_priors")


def _write_scores(out: Path, arm: str, k: int, offset: float, seed: int | None = None) -> None:
    """per_image.json files of run ``k`` as stages.dag.evaluate.score writes them, for rows day
    and oracle_day_views: two sequences of 10 frames, AbsRel 0.2 + noise + ``offset``; the run's
    seed is ``k`` unless given."""
    rng = np.random.default_rng([k, len(arm)])  # the arms differ by noise as well as by the offset
    for row in ("day", "oracle_day_views"):
        per_image = {"method": row, "seed": k if seed is None else seed, "dataset": "tiny"}
        for split in ("day_test", "night_test"):
            rows = [{"seq": f"{split}_{q:03d}", "frame": f"{f:06d}", "abs_rel": float(0.2 + 0.01 * rng.standard_normal() + offset)}
                    for q in range(2) for f in range(10)]
            per_image[split] = {"dense": rows}
        folder = out / arm / row / f"run{k}"
        folder.mkdir(parents=True)
        (folder / "per_image.json").write_text(json.dumps(per_image))


def test_a_better_arm_gets_a_negative_interval_from_written_scores(compare, tmp_path, capsys):
    for k in range(2):
        _write_scores(tmp_path / "out", "candidate", k, offset=-0.05)
        _write_scores(tmp_path / "out", "baseline", k, offset=0.0)
    runs = [str(tmp_path / f"run{k}") for k in range(2)]  # never read: the scores are there
    assert compare.main([str(tmp_path / "data"), str(tmp_path / "out"), "--candidate", *runs, "--baseline", *runs]) == 0
    printed = capsys.readouterr().out
    day_test = next(line for line in printed.splitlines() if line.startswith("| day_test |"))
    cells = [c.strip() for c in day_test.split("|")]
    difference, low, high = (float(x) for x in cells[4].replace("[", "").replace("]", "").replace(",", "").split()[:3])
    assert difference == pytest.approx(-0.05, abs=0.01) and low < difference < high < 0
    assert "not significant" not in cells[4] and "A lower in 2 of 2" in cells[5]


def test_unpaired_arms_and_missing_checkpoints_are_named(compare, tmp_path, capsys):
    with pytest.raises(SystemExit):
        compare.main([str(tmp_path), str(tmp_path / "out"), "--candidate", "a", "b", "--baseline", "a"])
    assert "pair them seed by seed" in capsys.readouterr().err
    _write_scores(tmp_path / "swapped", "candidate", 0, offset=0.0, seed=0)
    _write_scores(tmp_path / "swapped", "baseline", 0, offset=0.0, seed=1)
    with pytest.raises(SystemExit, match=r"must share a seed; run 0: candidate a seed 0, baseline b seed 1"):
        compare.main([str(tmp_path), str(tmp_path / "swapped"), "--candidate", "a", "--baseline", "b"])
    for name, seed in (("s1", 1), ("s2", 2)):  # the runs' own configs, checked before scoring
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text(json.dumps({"engine": {"seed": seed}}))
    with pytest.raises(SystemExit):
        compare.main([str(tmp_path), str(tmp_path / "out"), "--candidate", str(tmp_path / "s1"), "--baseline", str(tmp_path / "s2")])
    assert "(seed 1) is paired with" in capsys.readouterr().err
    run = tmp_path / "no_run"
    with pytest.raises(SystemExit, match=r"no_run/checkpoints/best\.pt does not exist"):
        compare.main([str(tmp_path), str(tmp_path / "out"), "--candidate", str(run), "--baseline", str(run)])

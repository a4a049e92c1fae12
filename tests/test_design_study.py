"""bench/design_study.py: the MDE arithmetic of each candidate design, from a differences.json."""
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))

import design_study  # noqa: E402
from stages.evaluation.statistics import chain_se, minimum_detectable_effect  # noqa: E402


def test_candidates_from_a_measured_run(tmp_path, capsys):
    path = tmp_path / "differences.json"
    path.write_text(json.dumps({"night_test": {"dense": {
        "pooled": {"sigma": 0.016, "nu": 16},
        "pairs": {"md2-md2_aa": {"tau": 0.012, "n_seq": 4, "n": 3}}}}}))
    base = design_study.measured(path, "night_test", "dense", "md2-md2_aa")
    assert base == {"sigma": 0.016, "nu": 16, "tau": 0.012, "n_seq": 4, "chains": 3}
    row = design_study.evaluate(base, {"name": "8 chains", "chains": 8}, pairs=8, minutes_per_chain=25.0,
                                fixed_minutes=8.0)
    se = chain_se(0.016, 8, 0.012, 4)
    assert row["nu"] == 56 and row["cpu_minutes"] == pytest.approx(208.0)
    assert row["mde"] == pytest.approx(minimum_detectable_effect(se, 56)) and not row["guessed"]
    assert design_study.evaluate(base, {"chains": 8, "sigma_factor": 0.5}, 8, 25.0, 8.0)["guessed"]
    assert design_study.main(["--differences", str(path), "--candidates", '[{"name": "22 chains", "chains": 22}]']) == 0
    out = capsys.readouterr().out
    assert "22 chains" in out and "8 pooled pairs" in out
    with pytest.raises(SystemExit, match="not JSON"):
        design_study.main(["--differences", str(path), "--candidates", "[nope"])

"""scripts/seed_interval_coverage.py: the null benchmarks it draws and the coverage it prints."""
import json
from pathlib import Path

import numpy as np
import pytest

from fixtures_scripts import load_script


@pytest.fixture(scope="module")
def script():
    return load_script("seed_interval_coverage")


def write_per_image(folder: Path, method: str, values: np.ndarray, seeds) -> None:
    """The evaluate stage's per_image/<method>.json layout for a seeded variant."""
    runs = {}
    for seed, row in zip(seeds, values):
        rows = [{"seq": f"s{i % 2}", "frame": f"{i:03d}", "abs_rel": float(v)} for i, v in enumerate(row)]
        runs[str(seed)] = {"method": method, "seed": seed, "night_test": {"dense": rows}}
    (folder / "per_image").mkdir(parents=True, exist_ok=True)
    (folder / "per_image" / f"{method}.json").write_text(json.dumps({"method": method, "seeds": runs}))


def test_seed_effects_make_the_bootstrap_cover_less_than_the_t_interval(tmp_path, script, capsys):
    rng = np.random.default_rng(0)
    base = rng.uniform(0.2, 0.4, 60)
    b = np.stack([base + rng.normal(0, 0.002, 60) for _ in range(3)])
    a = b + np.array([-0.02, 0.0, 0.02])[:, None]  # a seed-level spread of 0.02, no image noise
    write_per_image(tmp_path, "a", a, [1, 2, 3])
    write_per_image(tmp_path, "b", b, [1, 2, 3])
    d = script.paired_differences(tmp_path, "a", "b")
    assert d.shape == (3, 60) and np.allclose(d.mean(axis=1), [-0.02, 0.0, 0.02])
    found = script.coverage(d, 3, trials=150, n_boot=200, rng=np.random.default_rng(1))
    assert found["sigma_seed"] == pytest.approx(0.02)
    # three seeds: the bootstrap's seed level is too narrow, the t interval is about right
    assert found["bootstrap"] < 0.85 and found["t"] > 0.88 and found["t"] > found["bootstrap"] + 0.08
    assert script.main([str(tmp_path), "a", "b", "--trials", "20", "--n-boot", "100"]) == 0
    out = capsys.readouterr().out
    assert "sigma_seed 0.0200" in out and "t interval over the seeds covers 0" in out


def test_unpaired_seeds_and_missing_methods_are_refused(tmp_path, script):
    values = np.full((2, 5), 0.3)
    write_per_image(tmp_path, "a", values, [1, 2])
    write_per_image(tmp_path, "c", values, [7, 8])
    with pytest.raises(ValueError, match="must be the same seeds"):
        script.paired_differences(tmp_path, "a", "c")
    with pytest.raises(ValueError, match="per_image/zz.json"):
        script.paired_differences(tmp_path, "a", "zz")
    with pytest.raises(ValueError, match="two or more seeds"):
        script.coverage(values[:1], 3, 10, 100, np.random.default_rng(0))


def test_chain_statistic_covers_zero_and_flags_aa_rows_at_about_five_percent(script, capsys):
    rng = np.random.default_rng(3)
    d, keys = script.synthetic_differences(0.016, 0.012, rng)
    assert d.shape == (3, 200) and keys[50] == "s1/000"
    found = script.chain_coverage(d, keys, seeds=3, pairs=6, trials=60, n_boot=100, rng=np.random.default_rng(4))
    assert found["nu"] == 12 and found["n_seq"] == 4
    # 60 trials: a binomial SE of about 0.03 around 0.95 / 0.05 / 0.80
    assert found["coverage"] >= 0.85 and found["aa_false_positive"] <= 0.12
    assert 0.5 <= found["power_at_mde"] <= 0.97 and found["mde"] > 0
    assert script.main(["--synthetic", "0.016", "0.012", "--chain", "--trials", "5", "--n-boot", "100"]) == 0
    assert "A/A false-positive rate" in capsys.readouterr().out

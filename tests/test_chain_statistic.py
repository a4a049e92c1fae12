"""The chain statistic of a paired difference (stages/evaluation/statistics.py): d_s, sigma, the
sequence bootstrap's tau, t quantiles, the pooled sigma and its nu, the interval and the MDE, on
small examples computed by hand."""
import numpy as np
import pytest

from stages.dag.evaluate import EvaluateConfig, difference_pairs, differences
from stages.evaluation.statistics import (ChainDifference, chain_comparisons, chain_difference, chain_differences,
                                         chain_se, minimum_detectable_effect, pooled_sigma, sequence_tau,
                                         shows_target, t_quantile, with_aa_pairs)

# 3 chains x 4 images: sequences s0 (frames 0, 1) and s1 (frames 2, 3)
A = np.array([[0.01, 0.03, 0.02, 0.04],
              [0.00, 0.02, 0.01, 0.01],
              [0.02, 0.04, 0.05, 0.05]])
B = np.zeros_like(A)
KEYS = ["s0/000", "s0/001", "s1/002", "s1/003"]


def as_runs(m: np.ndarray) -> dict:
    return {str(seed): dict(zip(KEYS, row.tolist())) for seed, row in zip((1024, 1, 2), m)}


def test_chain_differences_and_their_sd_by_hand():
    d = chain_differences(A, B)
    assert d == pytest.approx([0.025, 0.01, 0.04])
    assert d.std(ddof=1) == pytest.approx(0.015)
    with pytest.raises(ValueError, match="same chains and images"):
        chain_differences(A, B[:2])


def test_sequence_tau_tends_to_the_spread_of_the_sequence_means():
    # chain-averaged per-image differences: s0 mean 0.02, s1 mean 0.03; with two sequences
    # the bootstrap mean is 0.02, 0.025 or 0.03 with chances 1/4, 1/2, 1/4: variance
    # 0.5 * 0.005^2, so tau = sqrt(2 * variance) = 0.005
    tau, n_seq = sequence_tau(A, B, KEYS, n_boot=20000)
    assert n_seq == 2 and tau == pytest.approx(0.005, rel=0.03)
    assert sequence_tau(A, B, KEYS) == sequence_tau(A, B, KEYS)  # fixed seed: deterministic
    assert sequence_tau(A, B, ["s0/0", "s0/1", "s0/2", "s0/3"]) == (0.0, 1)


def test_t_quantiles_pooled_nu_and_the_mde():
    assert t_quantile(0.975, 2) == pytest.approx(4.302653, abs=1e-5)
    assert t_quantile(0.80, 2) == pytest.approx(1.060660, abs=1e-5)
    assert t_quantile(0.975, 10) == pytest.approx(2.228139, abs=1e-5)
    # two pairs of three chains (2 df each) and one of a single chain (none): nu = 4
    sigma, nu = pooled_sigma([(0.015, 3), (0.03, 3), (0.5, 1)])
    assert nu == 4 and sigma == pytest.approx(np.sqrt((2 * 0.015**2 + 2 * 0.03**2) / 4))
    assert pooled_sigma([(0.1, 1)]) == (None, 0)
    se = chain_se(0.015, 3, 0.005, 2)
    assert se == pytest.approx(np.sqrt(0.015**2 / 3 + 0.005**2 / 2))
    assert minimum_detectable_effect(se, 2) == pytest.approx((4.302653 + 1.060660) * se, rel=1e-5)
    # one pair's sigma from three chains cannot show a target; ten pooled df can
    assert not shows_target(2) and shows_target(10)


def test_chain_difference_record_interval_and_wording():
    d = chain_difference(as_runs(A), as_runs(B), ("steps", "md2"), n_boot=4000)
    assert (d.mean, d.n, d.n_seq, d.images) == (pytest.approx(0.025), 3, 2, 4)
    assert d.sigma == pytest.approx(0.015) and d.mde is None and d.interval is None  # no pooled sigma yet
    own = d.with_pooled(d.sigma, 2)
    half = 4.302653 * chain_se(0.015, 3, own.tau, 2)
    assert own.interval == pytest.approx((0.025 - half, 0.025 + half), rel=1e-5)
    rec = own.record()
    assert set(rec) >= {"mean", "lo", "hi", "mde", "nu", "sigma", "tau", "n"}
    assert rec["nu"] == 2 and rec["shows_target"] is False
    # the interval contains 0 here: the wording is by the MDE, never "no effect"
    assert not own.detected and f"no effect larger than {own.mde:.3f}" in own.format()
    assert "cannot show a target" in own.format_mde()
    big = ChainDifference("md2", "oracle_md2", 0.06, 0.005, 3, 0.002, 4, 200).with_pooled(0.005, 12)
    assert big.detected and "no effect" not in big.format() and big.format_mde().endswith("(nu 12)")


def test_comparisons_pool_every_pair_and_the_aa_row():
    rng = np.random.default_rng(0)
    noise = {m: A + rng.normal(0, 0.01, A.shape) for m in ("md2", "he", "md2_aa")}
    runs = {m: as_runs(v) for m, v in noise.items()}
    assert with_aa_pairs([("he", "md2")], list(runs)) == [("he", "md2"), ("md2", "md2_aa")]
    found = chain_comparisons(runs, [("he", "md2"), ("steps", "md2")], n_boot=200)
    assert list(found) == ["he-md2", "md2-md2_aa"] and found["md2-md2_aa"].is_aa
    sigma, nu = pooled_sigma([(d.sigma, d.n) for d in found.values()])
    assert nu == 4 and all(d.nu == 4 and d.sigma_pooled == pytest.approx(sigma) for d in found.values())


def test_evaluate_writes_the_differences_of_every_pair_and_table_ii_steps():
    cfg = EvaluateConfig()
    assert difference_pairs(cfg, ["rnw", "steps_nomask", "steps"])[-2:] == [("steps_nomask", "rnw"),
                                                                             ("steps", "steps_nomask")]
    rows = {}
    for m, shift in (("md2", 0.0), ("oracle_md2", -0.05), ("steps", 0.01), ("md2_aa", 0.001)):
        rows[m] = {str(s): {"night_test": {"dense": [{"seq": k.split("/")[0], "frame": k.split("/")[1],
                                                      "abs_rel": float(v) + shift}
                                                     for k, v in zip(KEYS, row)]}}
                   for s, row in zip((1024, 1, 2), A)}
    found = differences(cfg, rows, [("night_test", ["dense"])])["night_test"]["dense"]
    assert sorted(found["pairs"]) == ["md2-md2_aa", "md2-oracle_md2", "steps-md2"]
    pen = found["pairs"]["md2-oracle_md2"]
    assert pen["mean"] == pytest.approx(0.05) and pen["n"] == 3 and pen["nu"] == found["pooled"]["nu"] == 6

import numpy as np
import pytest

from stages.evaluation.statistics import (align_images, compare_methods, gap_closed, paired_bootstrap, seed_summary,
                                         seed_t_interval)


def test_seed_summary_mean_and_sample_std():
    s = seed_summary([0.2, 0.3, 0.4])
    assert s.mean == pytest.approx(0.3) and s.std == pytest.approx(0.1) and s.n == 3
    assert s.format() == "0.300 ± 0.100"
    one = seed_summary([0.25])
    assert one.std == 0.0 and one.format() == "0.250"
    with pytest.raises(ValueError, match="no values"):
        seed_summary([])
    with pytest.raises(ValueError, match="non-finite"):
        seed_summary([0.1, float("nan")])


def test_paired_bootstrap_detects_a_consistent_per_image_gain_hidden_by_image_spread():
    rng = np.random.default_rng(1)
    base = rng.uniform(0.1, 0.6, size=200)  # image difficulty: spread 0.5, far above the gain
    a = np.stack([base + 0.01 + rng.normal(0, 0.002, 200) for _ in range(3)])
    b = np.stack([base + rng.normal(0, 0.002, 200) for _ in range(3)])
    d = paired_bootstrap(a, b)
    assert d.difference == pytest.approx(0.01, abs=1e-3)
    assert 0 < d.low < d.difference < d.high
    assert d.significant and "not significant" not in d.format()
    assert (d.seeds_a, d.seeds_b, d.images) == (3, 3, 200)


def test_paired_bootstrap_seed_noise_makes_the_difference_not_significant():
    rng = np.random.default_rng(2)
    base = rng.uniform(0.1, 0.6, size=200)
    # each training seed shifts every image by +-0.03; the methods differ by 0.005 only
    a = np.stack([base + 0.005 + s for s in (-0.03, 0.0, 0.03)])
    b = np.stack([base + s for s in (0.03, -0.03, 0.0)])
    images_only = paired_bootstrap(a[:1] - a[:1].mean() + a.mean(), b[:1] - b[:1].mean() + b.mean())
    assert images_only.significant  # over images alone the shift looks certain ...
    d = paired_bootstrap(a, b)
    assert not d.significant and d.format().endswith("not significant")  # ... not over seeds


def test_paired_seeds_remove_a_shift_that_both_methods_share():
    # a seeded chain: seed s of both methods starts from the same day prior, which shifts every
    # image of both by the same +-0.03; A is better by 0.005 in every seed
    rng = np.random.default_rng(4)
    base = rng.uniform(0.1, 0.6, size=200)
    shifts = (-0.03, 0.0, 0.03)
    a = np.stack([base - 0.005 + s + rng.normal(0, 0.001, 200) for s in shifts])
    b = np.stack([base + s + rng.normal(0, 0.001, 200) for s in shifts])
    unpaired = paired_bootstrap(a, b)
    paired = paired_bootstrap(a, b, paired_seeds=True)
    assert not unpaired.significant and not unpaired.paired_seeds
    assert paired.significant and paired.paired_seeds and paired.high < 0
    assert paired.difference == unpaired.difference
    with pytest.raises(ValueError, match="as many seeds"):
        paired_bootstrap(a, b[:2], paired_seeds=True)


def test_compare_methods_pairs_seeds_only_when_both_ran_the_same_ones():
    from stages.evaluation.statistics import per_image_values

    rows = lambda shift: [{"seq": "s", "frame": f"{i:03d}", "abs_rel": 0.2 + 0.1 * (i % 5) + shift} for i in range(40)]
    # B's seeds in another order: pairing follows the seed names, not the order
    same = {"a": {"1": per_image_values(rows(0.03)), "2": per_image_values(rows(-0.03))},
            "b": {"2": per_image_values(rows(-0.028)), "1": per_image_values(rows(0.032))}}
    (_, _, d), = compare_methods(same, [("a", "b")])
    assert d.paired_seeds and d.significant and d.difference == pytest.approx(-0.002, abs=1e-9)
    other = {"a": same["a"], "b": {"2": same["b"]["2"], "7": same["b"]["1"]}}
    (_, _, d), = compare_methods(other, [("a", "b")])
    assert not d.paired_seeds and not d.significant


def test_paired_bootstrap_is_deterministic_and_checks_its_input():
    a, b = np.random.default_rng(3).random((2, 2, 50))
    assert paired_bootstrap(a, b) == paired_bootstrap(a, b)
    with pytest.raises(ValueError, match="same images"):
        paired_bootstrap(a, b[:, :40])
    with pytest.raises(ValueError, match="non-finite"):
        paired_bootstrap(np.full(50, np.nan), b)
    with pytest.raises(ValueError, match="level"):
        paired_bootstrap(a, b, level=1.5)


def test_align_images_keeps_common_images_in_one_order():
    keys, m = align_images({"s1": {"x": 1.0, "y": 2.0, "z": 3.0}, "s2": {"y": 20.0, "x": 10.0}})
    assert keys == ["x", "y"] and m.tolist() == [[1.0, 2.0], [10.0, 20.0]]
    with pytest.raises(ValueError, match="not scored for every seed"):
        align_images({"s1": {"x": 1.0}}, keys=["x", "q"])
    with pytest.raises(ValueError, match="share no"):
        align_images({"s1": {"x": 1.0}, "s2": {"y": 1.0}})


def test_gap_closed():
    assert gap_closed(0.30, floor=0.30, ceiling=0.20) == pytest.approx(0.0)
    assert gap_closed(0.25, floor=0.30, ceiling=0.20) == pytest.approx(0.5)
    assert gap_closed(0.35, floor=0.30, ceiling=0.20) == pytest.approx(-0.5)
    assert gap_closed(0.25, floor=0.20, ceiling=0.20) is None


def test_compare_methods_pairs_on_common_images_and_skips_absent_methods():
    from stages.evaluation.statistics import compare_methods, per_image_values

    rows = lambda shift: [{"seq": "s", "frame": f"{i:03d}", "abs_rel": 0.2 + 0.1 * (i % 5) + shift} for i in range(60)]
    runs = {"md2": {"1": per_image_values(rows(0.02)), "2": per_image_values(rows(0.021))},
            "steps": {"1": per_image_values(rows(0.0)), "2": per_image_values(rows(0.001)[:50])}}
    (a, b, d), = compare_methods(runs, [("md2", "steps"), ("md2", "rnw")])
    assert (a, b) == ("md2", "steps") and d.images == 50 and d.significant
    assert d.difference == pytest.approx(0.02, abs=1e-6)
    with pytest.raises(KeyError, match="abs_rel"):
        per_image_values([{"seq": "s", "frame": "1"}])


def test_per_image_values_of_a_region_leave_out_images_without_it():
    from stages.evaluation.statistics import per_image_values

    rows = [{"seq": "s", "frame": "0", "abs_rel": 0.3, "regions": {"under": {"abs_rel": 0.2}, "normal": {"abs_rel": 0.4}}},
            {"seq": "s", "frame": "1", "abs_rel": 0.5, "regions": {"normal": {"abs_rel": 0.5}}}]
    assert per_image_values(rows, "regions.under.abs_rel") == {"s/0": 0.2}
    assert per_image_values(rows, "regions.normal.abs_rel") == {"s/0": 0.4, "s/1": 0.5}
    with pytest.raises(KeyError, match="regions.under.rmse"):
        per_image_values(rows, "regions.under.rmse")


def test_sequence_differences_show_a_gain_that_one_scene_carries():
    # 30 frames of scene "a" where A is better by 0.1, 30 of "b" and "c" where A is worse by
    # 0.01: the interval over images excludes 0, the per-sequence column shows one scene of three
    keys = [f"{q}/{i:03d}" for q in "abc" for i in range(30)]
    rng = np.random.default_rng(0)
    b = 0.3 + 0.01 * rng.standard_normal((2, 90))
    a = b + np.where(np.arange(90) < 30, -0.1, 0.01)[None]
    runs = {"A": {str(s): dict(zip(keys, a[s])) for s in range(2)},
            "B": {str(s): dict(zip(keys, b[s])) for s in range(2)}}
    (_, _, d), = compare_methods(runs, [("A", "B")])
    assert d.significant and d.high < 0
    assert [q for q, _ in d.sequences] == ["a", "b", "c"]
    assert np.allclose([v for _, v in d.sequences], [-0.1, 0.01, 0.01])
    assert d.format_sequences() == "A lower in 1 of 3: -0.100, +0.010, +0.010"
    assert paired_bootstrap(a, b).format_sequences() == "-"


def test_seed_t_interval_is_wider_than_the_bootstrap_with_three_seeds():
    rng = np.random.default_rng(3)
    base = rng.uniform(0.1, 0.6, size=200)
    # the difference is +0.01, +0.02, +0.03 in the three seeds (paired), images add little noise
    a = np.stack([base + shift + rng.normal(0, 0.001, 200) for shift in (0.01, 0.02, 0.03)])
    b = np.stack([base + rng.normal(0, 0.001, 200) for _ in range(3)])
    d = (a - b).mean(axis=1)
    low, high = seed_t_interval(a, b)
    half = 4.302653 * d.std(ddof=1) / np.sqrt(3)  # t_{0.975, 2} = 4.302653
    assert (low, high) == pytest.approx((d.mean() - half, d.mean() + half))
    boot = paired_bootstrap(a, b, paired_seeds=True)
    assert boot.significant and boot.difference == pytest.approx(d.mean())
    assert low < 0 < high  # the seed-level interval does not call three seeds certain
    assert (high - low) > 2.5 * (boot.high - boot.low)
    with pytest.raises(ValueError, match="two or more paired seeds"):
        seed_t_interval(a[:1], b[:1])
    with pytest.raises(ValueError, match="same seeds and images"):
        seed_t_interval(a, b[:2])
    with pytest.raises(ValueError, match="seed_t_interval: a has non-finite"):
        seed_t_interval(np.full((2, 3), np.nan), np.zeros((2, 3)))


def test_compare_methods_gives_the_seed_t_interval_only_for_paired_seeds():
    images = {f"s/{i:03d}": 0.2 + 0.01 * i for i in range(20)}
    shifted = {seed: {k: v + shift for k, v in images.items()} for seed, shift in (("1", 0.01), ("2", 0.03))}
    runs = {"a": shifted, "b": {"1": images, "2": images}, "c": {"7": images, "8": images}}
    (_, _, paired), (_, _, unpaired) = compare_methods(runs, [("a", "b"), ("a", "c")])
    assert paired.paired_seeds and paired.seed_t is not None
    assert paired.seed_t[0] < 0.02 < paired.seed_t[1]
    assert paired.format_seed_t().endswith("not significant")  # two seeds: t_{0.975, 1} = 12.7
    assert not unpaired.paired_seeds and unpaired.seed_t is None and unpaired.format_seed_t() == "-"

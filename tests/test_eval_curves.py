"""Learning curves from DVCLive histories (stages/evaluation/curves.py) and the report's
"Learning curves" section."""
import math

import pytest

from stages import io
from stages.evaluation import curves


def write_history(live, metric: str, points):
    """A DVCLive-style TSV: <live>/plots/metrics/<metric>.tsv with columns step, <name>."""
    name = metric.rsplit("/", 1)[-1]
    rows = "".join(f"{s}\t{v}\n" for s, v in points)
    io.write_text(live / "plots" / "metrics" / f"{metric}.tsv", f"step\t{name}\n{rows}")
    return live


def test_flattening_is_the_relative_change_of_the_last_two_points():
    flat = curves.flattening([(40, 0.40), (80, 0.300), (120, 0.297)])
    assert flat["steps"] == (80, 120) and flat["change"] == pytest.approx(-0.01) and flat["flat"]
    rising = curves.flattening([(40, 0.30), (80, 0.315)])
    assert rising["change"] == pytest.approx(0.05) and not rising["flat"]
    assert curves.flattening([(40, 0.3)]) is None
    assert curves.flattening([(1, 1.0), (2, 1.03)], tolerance=0.05)["flat"]


def test_table_and_figure_over_variants_and_seeds(tmp_path):
    a = write_history(tmp_path / "a1", "val/abs_rel", [(40, 0.32), (80, 0.30), (120, 0.299)])
    b = write_history(tmp_path / "a2", "val/abs_rel", [(40, 0.32), (80, 0.30), (120, 0.28)])
    sie = write_history(tmp_path / "sie", "val/loss", [(50, 0.5), (100, 0.45)])
    one = write_history(tmp_path / "one", "val/abs_rel", [(40, 0.3)])
    runs = {"md2": {1024: a, 1: b}, "sie": {None: sie}, "rnw": {2: one}, "none": {3: tmp_path / "missing"}}
    table = curves.flattening_table(runs)
    assert "| md2 | 1024 | val/abs_rel | 0.300 (step 80) | 0.299 (step 120) | -0.3% | yes |" in table
    assert "| md2 | 1 | val/abs_rel | 0.300 (step 80) | 0.280 (step 120) | -6.7% | no |" in table
    assert "| sie | - | val/loss | 0.500 (step 50) | 0.450 (step 100) | -10.0% | no |" in table
    assert "| rnw | 2 | val/abs_rel | - | - | - | fewer than 2 points |" in table
    assert "| none | 3 | - |" in table
    curves.draw_curves(runs, tmp_path / "c.png", title="t")
    assert io.read_png(tmp_path / "c.png").shape[0] > 100


def test_report_section_reads_the_runs_of_the_metrics_files(tmp_path):
    from stages.dag.report import learning_curves

    runs = tmp_path / "artifacts"
    for seed in (1024, 1):  # one day prior per seed
        write_history(runs / "train_day" / f"seed{seed}" / "dvclive", "val/abs_rel", [(100, 0.33), (200, 0.30)])
    for seed in (1024, 1):
        write_history(runs / "train_night" / "steps" / f"seed{seed}" / "dvclive", "val/abs_rel",
                      [(40, 0.31), (80, 0.30)])
    metrics = {"steps": {"kind": "method", "seeds": [1024, 1]}, "day": {"kind": "prior", "seeds": [1024, 1]},
               "oracle_day_views": {"kind": "oracle", "seeds": [1024, 1]}, "sanity_constant": {"kind": "sanity"}}
    text = learning_curves(metrics, runs, tmp_path / "figures")
    assert "figures/curves_day.png" in text and "figures/curves_night.png" in text
    assert "curves_sie" not in text  # no SIE run under runs_dir
    assert "| steps | 1024 |" in text and "| steps | 1 |" in text and "| day | 1024 |" in text and "| day | 1 |" in text
    assert "oracle_day_views |" not in text  # the oracle is the day prior: no run of its own
    assert (tmp_path / "figures" / "curves_night.png").is_file()
    # one SIE per seed: drawn once each seed of the chain has its run
    write_history(runs / "pretrain_sie" / "seed1024" / "dvclive", "val/loss", [(50, 0.5), (100, 0.45)])
    assert "curves_sie" not in learning_curves(metrics, runs, tmp_path / "figures")  # seed 1 has none
    write_history(runs / "pretrain_sie" / "seed1" / "dvclive", "val/loss", [(50, 0.4), (100, 0.39)])
    text = learning_curves(metrics, runs, tmp_path / "figures")
    assert "figures/curves_sie.png" in text and "| sie | 1024 | val/loss |" in text and "| sie | 1 | val/loss |" in text


def test_learning_rate_drops_are_found_and_drawn(tmp_path):
    live = write_history(tmp_path / "night", "lr/G/depth_pose", [(10, 2e-4), (150, 2e-4), (160, 2e-4), (170, 2e-5)])
    write_history(live, "lr/D", [(10, 1e-4), (170, 1e-6)])  # not the rate the figure follows
    assert curves.lr_drops(live) == [(160, pytest.approx(0.1))]
    warm = write_history(tmp_path / "day", "lr/G", [(10, 1e-5), (20, 5e-4), (400, 5e-4), (410, 5e-5), (450, 5e-5)])
    assert curves.lr_drops(warm) == [(400, pytest.approx(0.1))]  # the warm-up rise is no drop
    assert curves.lr_drops(tmp_path / "missing") == []
    # a cosine schedule decays at every log: no step of it is a drop
    cosine = [(s, 2e-4 * 0.5 * (1 + math.cos(math.pi * s / 160))) for s in range(10, 161, 10)]
    assert curves.lr_drops(write_history(tmp_path / "cos", "lr/G", cosine)) == []
    write_history(live, "val/abs_rel", [(80, 0.3), (160, 0.29), (240, 0.28)])
    write_history(warm, "val/abs_rel", [(200, 0.3), (400, 0.29), (500, 0.28)])
    fig = curves.draw_curves({"steps": {1024: live}, "day": {None: warm}}, tmp_path / "c.png")
    ax = fig.axes[0]
    vertical = sorted(line.get_xdata()[0] for line in ax.lines if line.get_linestyle() == ":")
    assert vertical == [160, 400]
    assert sorted(t.get_text() for t in ax.texts) == ["lr x0.1", "lr x0.1"]


def test_each_seed_keeps_its_line_style_across_variants_and_is_named(tmp_path):
    runs = {}
    for variant in ("md2", "steps"):
        runs[variant] = {seed: write_history(tmp_path / variant / str(seed), "val/abs_rel", [(40, 0.3), (80, 0.29)])
                         for seed in (1024, 1, 2)}
    fig = curves.draw_curves(runs, tmp_path / "c.png")
    ax = fig.axes[0]
    drawn = list(ax.lines)
    assert len(drawn) == 6
    # md2's three seeds, then steps's: the same seed, the same style; three seeds, three styles
    assert [line.get_linestyle() for line in drawn[:3]] == [line.get_linestyle() for line in drawn[3:]]
    assert [line.get_linestyle() for line in drawn[:3]] == ["-", "--", "-."]
    assert ":" not in {line.get_linestyle() for line in drawn}, "dotted is the learning-rate drops'"
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["md2 (val/abs_rel)", "steps (val/abs_rel)", "seed 1024", "seed 1", "seed 2"]
    # one seed: no seed entries
    fig = curves.draw_curves({"md2": {1024: runs["md2"][1024]}}, tmp_path / "d.png")
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == ["md2 (val/abs_rel)"]

import numpy as np
import pytest

from fixtures_tiny import make_tiny_dataset
from stages.dag import baselines, evaluate
from stages import io
from stages.config import ConfigError, build
from stages.evaluation import tables_and_figures as rep
from stages.evaluation.metrics import DepthProtocol
from stages.dag.report import ReportConfig, run


def fake_result(abs_rel, cap=40.0, kind="dense"):
    return {
        **{k: abs_rel for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")},
        "regions": {"normal": {"rmse": 1.0, "abs_rel": 0.1, "n_images": 2},
                    "under": {"rmse": 2.5, "abs_rel": 0.25, "n_images": 1},
                    "over": {"rmse": None, "abs_rel": None, "n_images": 0}},
        "protocol": {"cap_m": cap, "min_depth_m": 1e-5, "median_scaling": True, "resize": "nearest", "crop": None,
                     "clip": True, "gt_kind": kind, "split": "night_test", "dataset": "d", "n_images": 2,
                     "method": "x", "region_source": "labels"},
    }


def test_fmt_and_markdown_table():
    assert rep.fmt(0.12345) == "0.123" and rep.fmt(2) == "2" and rep.fmt(None) == "-"
    assert rep.fmt(float("nan")) == "-" and rep.fmt(True) == "true"
    assert rep.markdown_table(["a", "b"], [["x", 1.0], ["y", None]]) == (
        "| a | b |\n|---|---|\n| x | 1.000 |\n| y | - |\n"
    )


def test_order_methods():
    names = ["sanity_constant", "zeta", "steps", "sanity_noisy_gt", "rnw"]
    assert rep.order_methods(names) == ["rnw", "steps", "zeta", "sanity_noisy_gt", "sanity_constant"]
    assert rep.order_methods(names, ["steps", "missing"]) == ["steps", "rnw", "zeta", "sanity_noisy_gt",
                                                            "sanity_constant"]


def test_tables_from_metrics():
    metrics = {
        "steps": {"method": "steps", "night_test": {"dense": fake_result(0.2), "sparse": fake_result(0.3, kind="sparse")}},
        "rnw": {"method": "rnw", "night_test": {"dense": fake_result(0.25)}},
    }
    table = rep.metrics_table(metrics, "night_test", "dense")
    lines = table.splitlines()
    assert lines[0] == "| Method | AbsRel | SqRel | RMSE | RMSElog | a1 | a2 | a3 | images | seeds |"
    assert lines[2] == "| rnw | 0.250 | 0.250 | 0.250 | 0.250 | 0.250 | 0.250 | 0.250 | 2 | - |"
    assert lines[3].startswith("| steps | 0.200 |")
    ds = rep.dense_sparse_table(metrics, "night_test").splitlines()
    assert ds[2].startswith("| rnw | dense |") and ds[4].startswith("| steps | sparse | 0.300 |")
    reg = rep.region_table(metrics, "night_test", "dense").splitlines()
    assert reg[2] == "| rnw | 1.000 | 0.100 | 2 | 2.500 | 0.250 | 1 | - | - | 0 |"
    assert "No results" in rep.metrics_table(metrics, "day_test", "dense")
    assert "valid 1e-05 < gt < 40 m" in rep.protocol_summary(metrics, "night_test", "dense")
    metrics["rnw"]["night_test"]["dense"] = fake_result(0.25, cap=60.0)
    assert "different protocols" in rep.protocol_summary(metrics, "night_test", "dense")


def test_depth_and_error_images():
    depth = np.array([[1.0, 10.0], [0.0, 40.0]])
    img = rep.depth_to_rgb(depth, cap_m=40.0)
    assert img.shape == (2, 2, 3) and img.dtype == np.uint8
    assert img[1, 0].tolist() == [0, 0, 0]  # unknown is black
    assert img[0, 0].sum() > img[0, 1].sum() > img[1, 1].sum()  # near is bright
    gt = np.array([[10.0, 10.0], [10.0, 0.0]])
    pred = np.array([[10.0, 10.0], [15.0, 5.0]])
    err = rep.error_to_rgb(pred, gt, DepthProtocol(median_scaling=False), "x", vmax=0.5)
    assert err.shape == (2, 2, 3)
    assert err[1, 0].sum() > err[0, 0].sum()  # 0.5 error brighter than none


def test_image_grid_writes_png(tmp_path):
    cell = np.zeros((10, 20, 3), np.uint8)
    rep.image_grid([[("a", cell), ("b", None)], [("c", cell)]], tmp_path / "g.png", title="t", cell_width=40)
    png = io.read_png(tmp_path / "g.png")
    assert png.shape[1] == 2 * (40 + 4)
    with pytest.raises(ValueError, match="nothing to draw"):
        rep.image_grid([[("a", None)]], tmp_path / "h.png")

def test_seed_spread_headroom_and_significance_tables():
    seeded = fake_result(0.2)
    seeded["seed_std"] = {"abs_rel": 0.01}
    metrics = {
        "md2": {"method": "md2", "kind": "method", "seeds": [1, 2], "night_test": {"dense": fake_result(0.3)}},
        "steps": {"method": "steps", "kind": "method", "seeds": [1, 2], "night_test": {"dense": seeded}},
        "oracle_day_views": {"method": "oracle_day_views", "kind": "oracle", "night_test": {"dense": fake_result(0.1)}},
    }
    table = rep.metrics_table(metrics, "night_test", "dense", ["md2", "steps"]).splitlines()
    assert table[3].startswith("| steps | 0.200 ± 0.010 | 0.200 |") and table[3].endswith("| 2 | 2 |")
    head = rep.headroom_table(metrics, "night_test", "dense", "md2", "oracle_day_views", ["md2", "steps"])
    assert "md2 0.300 against oracle_day_views 0.100 (AbsRel), +200%" in head
    assert "| steps | 0.200 ± 0.010 | 50% |" in head and "| md2 | 0.300 | 0% |" in head
    assert "oracle_day_views |" not in head.split("\n\n", 1)[1]
    assert "Needs both" in rep.headroom_table(metrics, "night_test", "dense", "rnw", "oracle_day_views")

    def runs(shift, seeds):
        rows = [{"seq": "s", "frame": f"{i:03d}", "abs_rel": 0.2 + 0.05 * (i % 4) + shift} for i in range(40)]
        return {"seeds": {str(k): {"night_test": {"dense": rows}} for k in seeds}}

    per_image = {"md2": runs(0.05, [1, 2]), "steps": runs(0.0, [1, 2]), "day": {"method": "day", "night_test": {}}}
    sig = rep.significance_table(per_image, "night_test", "dense", [("steps", "md2"), ("rnw", "md2")])
    # no spread over the two chains and one sequence: the chain statistic's SE is 0; its nu of 1
    # cannot show a target
    assert ("| steps - md2 | -0.050 [-0.050, -0.050] | 0.000 (nu 1), cannot show a target | -0.050 [-0.050, -0.050] | "
            "[-0.050, -0.050] | 2 | 2 | 40 | A lower in 1 of 1: -0.050 |") in sig
    assert "rnw" not in sig
    assert "No per-image" in rep.significance_table(per_image, "day_test", "dense", [("steps", "md2")])
    abl = rep.ablation_table(metrics, per_image, "night_test", "dense",
                             [("MD2", "md2"), ("missing", "steps_mh"), ("STEPS", "steps")]).splitlines()
    assert abl[2] == "| MD2 | md2 | 0.300 | - | - | - | - | - |"
    assert abl[3] == ("| STEPS | steps | 0.200 ± 0.010 | -0.050 [-0.050, -0.050] | 0.000 (nu 1), cannot show a target | "
                      "-0.050 [-0.050, -0.050] | [-0.050, -0.050] | A lower in 1 of 1: -0.050 |")
    head = rep.headroom_table(metrics, "night_test", "dense", "md2", "oracle_day_views", ["md2", "steps"],
                              per_image=per_image, pooled=(0.02, 12))
    # the pooled sigma of the run: 0.02 over two chains, nu 12 -> SE 0.02 / sqrt(2)
    se = 0.02 / np.sqrt(2)
    mde = (2.178813 + 0.872609) * se
    assert f"| steps | 0.200 ± 0.010 | 50% | -0.050 [{-0.05 - 2.178813 * se:+.3f}, {-0.05 + 2.178813 * se:+.3f}] | {mde:.3f} (nu 12) |" in head


def test_region_significance_table_pairs_each_region_on_its_images():
    def runs(under_shift, seeds):
        rows = []
        for i in range(40):
            regions = {"normal": {"abs_rel": 0.3 + 0.01 * (i % 3)}}
            if i % 2 == 0:  # the under-exposed region has GT in half of the images
                regions["under"] = {"abs_rel": 0.2 + 0.02 * (i % 5) + under_shift}
            rows.append({"seq": f"s{i % 2 + 2 * (i >= 20)}", "frame": f"{i:03d}", "abs_rel": 0.3, "regions": regions})
        return {"seeds": {str(k): {"night_test": {"dense": rows}} for k in seeds}}

    per_image = {"rnw": runs(0.04, [1, 2]), "steps": runs(0.0, [1, 2])}
    table = rep.region_significance_table(per_image, "night_test", "dense", [("steps", "rnw"), ("steps", "steps_nomask")])
    # under-exposed GT only in the even frames, i.e. in sequences s0 and s2
    assert ("| steps - rnw | under | -0.040 [-0.040, -0.040] | [-0.040, -0.040] | 20 | "
            "A lower in 2 of 2: -0.040, -0.040 |") in table
    assert ("| steps - rnw | normal | +0.000 [+0.000, +0.000] not significant | [+0.000, +0.000] not significant | 40 | "
            "A lower in 0 of 4: +0.000, +0.000, +0.000, +0.000 |") in table
    assert "| over |" not in table and "steps_nomask" not in table
    assert "No per-image region" in rep.region_significance_table(per_image, "night_test", "dense", [("rnw", "md2")])


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rep")
    root = make_tiny_dataset(tmp / "tiny")
    baselines.run(build(baselines.BaselinesConfig, {"max_images": 1, "figure_frames": 1,
                                                    "methods": ["none", "clahe"]}, "baselines"), root, tmp / "b")
    cfg = build(evaluate.EvaluateConfig, {"max_images": 2, "save_predictions": 2}, "evaluate")
    evaluate.run(cfg, root, tmp / "metrics", {"good": lambda b: b["depth_gt"] * 3}, tmp / "pred")
    return tmp, root


def test_report_run(pipeline):
    tmp, root = pipeline
    cfg = build(ReportConfig, {"figure_frames": 2, "method_order": ["good"]}, "report")
    out = run(cfg, tmp / "metrics", tmp / "b", root, tmp / "out", predictions_dir=tmp / "pred")
    text = (tmp / "out" / "results.md").read_text()
    data = io.read_json(tmp / "metrics" / "sanity_ground_plane.json")["night_test"]["dense"]
    row = "| sanity_ground_plane | " + " | ".join(rep.fmt(data[k]) for k in
                                                 ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"))
    assert row in text
    assert text.index("| good |") < text.index("| sanity_noisy_gt |")
    for heading in ("(Table I)", "Headroom on night_test", "Are the differences real?", "(Table II)", "Dense vs sparse", "Per exposure region", "Depth on day_test", "Enhancement: classical baselines and the pretrained SIE"):
        assert heading in text
    assert "| clahe |" in text and "![classical enhancement](../b/enhancement.png)" in text
    assert set(out["figures"]) == {"good", "sanity_noisy_gt", "sanity_ground_plane", "sanity_constant"}
    png = io.read_png(tmp / "out" / "figures" / "good.png")
    assert png.shape[0] > 2 * 100  # two frame rows
    assert out["notes"] == []


def test_report_live_predictions_and_missing_inputs(pipeline):
    tmp, root = pipeline
    cfg = build(ReportConfig, {"figure_frames": 1, "extra_splits": []}, "report")
    live = {"good": lambda b: {"depth": b["depth_gt"] + 1.0, "enhanced": b["color"][:, 0]}}
    out = run(cfg, tmp / "metrics", None, root, tmp / "out2", predictions=live)
    assert set(out["figures"]) == {"good"}  # no saved predictions given: only the live one is drawn
    assert "no enhancement.json in None" in out["notes"]
    assert "no predictions to draw for sanity_constant" in out["notes"]
    text = (tmp / "out2" / "results.md").read_text()
    assert "Depth on day_test" not in text and "## Notes" in text
    with pytest.raises(FileNotFoundError, match="no metrics files"):
        (tmp / "empty").mkdir()
        run(cfg, tmp / "empty", None, root, tmp / "out3")
    with pytest.raises(ConfigError, match="report.gt_kind"):
        build(ReportConfig, {"gt_kind": "lidar"}, "report")


def test_report_split_names_are_checked_against_the_schema():
    with pytest.raises(ConfigError, match=r"^report.split: 'night' is not a split of the dataset schema; the splits are "):
        build(ReportConfig, {"split": "night"}, "report")
    with pytest.raises(ConfigError, match=r"^report.extra_splits: 'day_tst', 'x' are not splits of the dataset schema"):
        build(ReportConfig, {"extra_splits": ["day_test", "day_tst", "x"]}, "report")

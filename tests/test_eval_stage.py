import numpy as np
import pytest

from fixtures_tiny import make_tiny_dataset
from stages import io
from stages.config import ConfigError, build
from stages.dag.evaluate import EvaluateConfig, run
from stages.evaluation.metrics import METRIC_NAMES

SANITY = ("sanity_noisy_gt", "sanity_ground_plane", "sanity_constant")


def halfway(batch):
    """A method with an enhancer: depth = GT * 2 (perfect up to scale), enhanced = input."""
    return {"depth": batch["depth_gt"] * 2 + 0.5, "enhanced": batch["color"][:, 0]}


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ev")
    root = make_tiny_dataset(tmp / "tiny", depth_cap_m=30.0)
    cfg = build(EvaluateConfig, {"max_images": 3, "save_predictions": 2}, "evaluate")
    summary = run(cfg, root, tmp / "metrics", {"good": halfway}, tmp / "predictions")
    return tmp, summary


def test_layout_one_file_per_method(evaluated):
    tmp, summary = evaluated
    assert sorted(p.name for p in (tmp / "metrics").glob("*.json")) == sorted(
        [f"{m}.json" for m in SANITY + ("good",)] + ["differences.json"])
    data = io.read_json(tmp / "metrics" / "good.json")
    assert data["method"] == "good" and data["dataset"] == "tiny" and data["kind"] == "method"
    assert io.read_json(tmp / "metrics" / "sanity_constant.json")["kind"] == "sanity"
    for split in ("night_test", "day_test"):
        for kind in ("dense", "sparse"):
            r = data[split][kind]
            assert set(METRIC_NAMES) <= set(r)
            assert r["protocol"]["split"] == split and r["protocol"]["gt_kind"] == kind
            assert r["protocol"]["n_images"] == 3
            assert r["protocol"]["cap_m"] == 30.0  # the dataset's cap when cap_m is null
    assert "skipped" not in data
    assert summary["protocol"]["cap_m"] == 30.0
    assert len(summary["scored"]) == 4 * 2 * 2


def test_sanity_rows_discriminate(evaluated):
    _, summary = evaluated
    h = summary["headline"]
    assert h["good"] < h["sanity_noisy_gt"] < h["sanity_ground_plane"] < h["sanity_constant"]


def test_predictions_saved_for_the_report(evaluated):
    tmp, _ = evaluated
    index = io.read_json(tmp / "predictions" / "index.json")
    assert index["split"] == "night_test"
    assert index["frames"] == [["night_000", "000000"], ["night_000", "000001"]]
    assert index["methods"] == sorted(SANITY + ("good",))
    depth = io.read_npy(tmp / "predictions" / "good" / "night_000__000001.npy")
    assert depth.shape == (24, 32) and depth.dtype == np.float32
    gt = io.read_npy(tmp / "tiny" / "sequences" / "night_000" / "depth" / "000001.npy")
    assert np.allclose(depth, gt * 2 + 0.5)
    enh = io.read_png(tmp / "predictions" / "good" / "night_000__000001.enhanced.png")
    assert np.array_equal(enh, io.read_png(tmp / "tiny" / "sequences" / "night_000" / "rgb" / "000001.png"))
    assert not (tmp / "predictions" / "sanity_constant" / "night_000__000001.enhanced.png").exists()
    assert not (tmp / "predictions" / "good" / "night_000__000002.npy").exists()


def test_missing_layers_and_splits_are_skipped(tmp_path):
    root = make_tiny_dataset(tmp_path / "t")
    meta = io.read_json(root / "sequences" / "day_000" / "meta.json")
    meta["layers"] = ["depth"]
    io.write_json(root / "sequences" / "day_000" / "meta.json", meta)
    (root / "splits" / "night_test.txt").unlink()
    cfg = build(EvaluateConfig, {"max_images": 1, "save_predictions": 0, "cap_m": 20}, "evaluate")
    summary = run(cfg, root, tmp_path / "m")
    assert summary["skipped"] == {
        "night_test": f"no split file {root}/splits/night_test.txt",
        "day_test/sparse": "dataset tiny has no 'lidar' layer for day_test",
    }
    data = io.read_json(tmp_path / "m" / "sanity_noisy_gt.json")
    assert list(data["day_test"]) == ["dense"] and "night_test" not in data
    assert data["skipped"] == summary["skipped"]
    assert data["day_test"]["dense"]["protocol"]["cap_m"] == 20.0
    assert not (tmp_path / "predictions").exists()


def test_nothing_to_score_and_bad_names(tmp_path):
    root = make_tiny_dataset(tmp_path / "t")
    cfg = EvaluateConfig(splits=("night_val_missing",))  # past the config's check of the names
    with pytest.raises(ValueError, match="nothing to score"):
        run(cfg, root, tmp_path / "m")
    with pytest.raises(ValueError, match="method name 'a/b'"):
        run(EvaluateConfig(), root, tmp_path / "m", {"a/b": halfway})
    with pytest.raises(ValueError, match="method name 'sanity_x'"):
        run(EvaluateConfig(), root, tmp_path / "m", {"sanity_x": halfway})


def test_split_names_are_checked_against_the_schema():
    with pytest.raises(ConfigError, match=r"^evaluate.splits: 'night_tset' is not a split of the dataset schema; "
                                          r"the splits are day_train, night_train, night_val, night_test, day_test$"):
        build(EvaluateConfig, {"splits": ["night_test", "night_tset"]}, "evaluate")
    assert build(EvaluateConfig, {"splits": ["night_val"]}, "evaluate").splits == ("night_val",)


def test_config_validation():
    with pytest.raises(ConfigError, match=r"evaluate.gt_kinds: \['dense', 'semi'\]"):
        build(EvaluateConfig, {"gt_kinds": ["dense", "semi"]}, "evaluate")
    with pytest.raises(ConfigError, match="evaluate.crop"):
        build(EvaluateConfig, {"crop": [0.5, 0.4, 0.0, 1.0]}, "evaluate")
    with pytest.raises(ConfigError, match="evaluate.cap_m"):
        build(EvaluateConfig, {"cap_m": -1}, "evaluate")
    cfg = build(EvaluateConfig, {"cap_m": 60, "resize": "bilinear"}, "evaluate")
    assert cfg.protocol(40.0).cap_m == 60.0 and cfg.protocol(40.0).resize == "bilinear"
    assert EvaluateConfig().protocol(80.0).cap_m == 80.0


def test_empty_split_is_an_error_naming_the_file(tmp_path):
    root = make_tiny_dataset(tmp_path / "tiny")
    (root / "splits" / "night_test.txt").write_text("")
    cfg = build(EvaluateConfig, {}, "evaluate")
    with pytest.raises(ValueError, match=r"splits/night_test.txt lists no frames \(evaluate.splits names 'night_test'\)"):
        run(cfg, root, tmp_path / "metrics")
    assert not (tmp_path / "metrics").exists()


def test_per_image_rows_pair_and_seeds_average(tmp_path):
    from stages.dag.evaluate import headline, mean_over_seeds

    root = make_tiny_dataset(tmp_path / "tiny")
    cfg = build(EvaluateConfig, {"max_images": 3, "save_predictions": 0}, "evaluate")
    run(cfg, root, tmp_path / "m", {"good": halfway, "far": lambda b: {"depth": b["depth_gt"] ** 1.5 + 1}})
    a = io.read_json(tmp_path / "m" / "per_image" / "good.json")
    b = io.read_json(tmp_path / "m" / "per_image" / "far.json")
    rows_a, rows_b = a["night_test"]["dense"], b["night_test"]["dense"]
    assert [(r["seq"], r["frame"]) for r in rows_a] == [(r["seq"], r["frame"]) for r in rows_b]
    assert len(rows_a) == 3 and a["seed"] is None
    mean = np.mean([r["abs_rel"] for r in rows_b])
    assert np.isclose(io.read_json(tmp_path / "m" / "far.json")["night_test"]["dense"]["abs_rel"], mean)

    one = {**io.read_json(tmp_path / "m" / "far.json"), "seed": 1}
    two = {**io.read_json(tmp_path / "m" / "good.json"), "method": "far", "seed": 2}
    avg = mean_over_seeds([one, two])
    r1, r2, r = one["night_test"]["dense"], two["night_test"]["dense"], avg["night_test"]["dense"]
    assert avg["seeds"] == [1, 2] and np.isclose(r["abs_rel"], (r1["abs_rel"] + r2["abs_rel"]) / 2)
    # the sample std (ddof 1) of two values is their distance over sqrt(2)
    assert np.isclose(r["seed_std"]["abs_rel"], abs(r1["abs_rel"] - r2["abs_rel"]) / np.sqrt(2))
    top = headline({"far": avg}, "night_test", "dense")["night_test"]["dense"]["far"]
    assert set(top) == {"abs_rel", "abs_rel_std", "a1"}


def test_day_prior_is_also_scored_on_the_matched_day_views(tmp_path):
    from stages.datasets.schema import DatasetReader
    from stages.dag.evaluate import ORACLE_DAY_VIEWS
    from stages.evaluation.scoring import frame_batch

    root = make_tiny_dataset(tmp_path / "tiny", depth_cap_m=30.0)
    reader = DatasetReader(root)
    seq, frame = reader.split("night_test")[0]
    assert reader.has(seq, "day_rgb")
    b = frame_batch(reader, seq, frame)
    assert b["day_matched"].shape == b["color"].shape
    assert not np.array_equal(b["day_matched"].numpy(), b["color"].numpy())
    fed = []

    def day(batch):  # depth from the image it is fed: day views give other numbers than night frames
        fed.append(float(batch["color"].mean()))
        return batch["depth_gt"] * (1.0 + batch["color"][:, 0, :1]) + 0.5

    cfg = build(EvaluateConfig, {"max_images": 2, "save_predictions": 0}, "evaluate")
    summary = run(cfg, root, tmp_path / "metrics", {"day": day})
    assert ORACLE_DAY_VIEWS in summary["methods"]
    oracle = io.read_json(tmp_path / "metrics" / f"{ORACLE_DAY_VIEWS}.json")
    plain = io.read_json(tmp_path / "metrics" / "day.json")
    assert oracle["kind"] == "oracle" and plain["kind"] == "prior"
    assert oracle["night_test"]["dense"]["abs_rel"] != plain["night_test"]["dense"]["abs_rel"]
    assert oracle["day_test"]["dense"]["abs_rel"] == plain["day_test"]["dense"]["abs_rel"]  # no day view of a day frame


def test_oracle_variants_are_scored_on_the_matched_day_views(tmp_path, monkeypatch):
    """score() of a variant named oracle_* feeds its checkpoint the day views (kind oracle);
    the same checkpoint under a method's name sees the night frames."""
    import stages.methods.predictor as predictor_mod
    from stages.dag.evaluate import score

    root = make_tiny_dataset(tmp_path / "tiny")
    seen = []

    def by_brightness(batch):  # depth from the image: day views and night frames score differently
        seen.append(float(batch["color"].mean()))
        return batch["depth_gt"] * (1.0 + batch["color"][:, 0, :1]) + 0.5

    monkeypatch.setattr(predictor_mod, "load_predictor", lambda path: by_brightness)
    cfg = build(EvaluateConfig, {"max_images": 2, "save_predictions": 0}, "evaluate")
    out = {}
    for name in ("oracle_md2", "md2"):
        score(cfg, root, tmp_path / "best.pt", tmp_path / name, name, 1)
        out[name] = io.read_json(tmp_path / name / "metrics.json")
    assert out["oracle_md2"]["kind"] == "oracle" and out["md2"]["kind"] == "method"
    assert out["oracle_md2"]["night_test"]["dense"]["abs_rel"] != out["md2"]["night_test"]["dense"]["abs_rel"]
    assert out["oracle_md2"]["day_test"]["dense"]["abs_rel"] == out["md2"]["day_test"]["dense"]["abs_rel"]


def test_on_matched_day_views_swaps_the_frame_only_where_there_is_one():
    import torch

    from stages.dag.evaluate import on_matched_day_views

    fn = on_matched_day_views(lambda batch: batch["color"])
    night, day = torch.zeros(1, 1, 3, 2, 2), torch.ones(1, 1, 3, 2, 2)
    assert torch.equal(fn({"color": night, "day_matched": day}), day)
    assert torch.equal(fn({"color": night}), night)


def test_evaluate_gathers_the_day_prior_of_every_seed_from_the_scores(tmp_path):
    """The DAG's seeded chain: score_day@{day,oracle_day_views,day_night_bn}-<seed> and
    score@<variant>-<seed> write one run each; evaluate averages them per row and names a missing one."""
    from stages.dag.evaluate import DAY_NIGHT_BN, ORACLE_DAY_VIEWS

    root = make_tiny_dataset(tmp_path / "tiny")
    cfg = build(EvaluateConfig, {"max_images": 2, "save_predictions": 0}, "evaluate")
    run(cfg, root, tmp_path / "single", {"day": halfway, "md2": lambda b: b["depth_gt"] * 1.3 + 0.2})
    scores = tmp_path / "scores"
    for name, source in (("day", "day"), (ORACLE_DAY_VIEWS, ORACLE_DAY_VIEWS), (DAY_NIGHT_BN, "day"), ("md2", "md2")):
        for seed in (1, 2):
            data = io.read_json(tmp_path / "single" / f"{source}.json")
            rows = io.read_json(tmp_path / "single" / "per_image" / f"{source}.json")
            io.write_json(scores / name / f"seed{seed}" / "metrics.json", {**data, "method": name, "seed": seed})
            io.write_json(scores / name / f"seed{seed}" / "per_image.json", {**rows, "method": name, "seed": seed})
    params = {"night_methods": ["md2"], "seeds": [1, 2], "train_night": {"md2": {"method": "md2"}}}
    summary = run(cfg, root, tmp_path / "m", scores_dir=scores, params_path=params)
    assert summary["runs"] == {"day": [1, 2], ORACLE_DAY_VIEWS: [1, 2], DAY_NIGHT_BN: [1, 2], "md2": [1, 2]}
    day = io.read_json(tmp_path / "m" / "day.json")
    assert day["kind"] == "prior" and day["seeds"] == [1, 2]
    assert io.read_json(tmp_path / "m" / f"{ORACLE_DAY_VIEWS}.json")["kind"] == "oracle"
    assert io.read_json(tmp_path / "m" / f"{DAY_NIGHT_BN}.json")["kind"] == "prior"
    assert set(io.read_json(tmp_path / "m" / "per_image" / "day.json")["seeds"]) == {"1", "2"}
    # no night method at all: the day rows still come from the params' seeds
    only_prior = run(cfg, root, tmp_path / "m3", scores_dir=scores, params_path={**params, "night_methods": []})
    assert only_prior["runs"] == {"day": [1, 2], ORACLE_DAY_VIEWS: [1, 2], DAY_NIGHT_BN: [1, 2]}
    (scores / ORACLE_DAY_VIEWS / "seed2" / "metrics.json").unlink()
    with pytest.raises(FileNotFoundError, match="run stage score_day for oracle_day_views seed 2"):
        run(cfg, root, tmp_path / "m2", scores_dir=scores, params_path=params)

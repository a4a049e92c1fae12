"""The md4all protocol beside the STEPS protocol: evaluate scores md4all's splits at its caps,
with and without median scaling, and the report gives both tables with their protocols."""
from __future__ import annotations

import numpy as np
import pytest

from fixtures_tiny import make_tiny_dataset
from stages import io
from stages.config import ConfigError, build
from stages.dag import evaluate
from stages.dag.report import ReportConfig
from stages.dag.report import run as report_run
from stages.datasets import schema
from stages.evaluation import tables_and_figures as rep
from stages.evaluation.metrics import DepthProtocol, aggregate, evaluate_image


def scaled_off(batch):
    """Depth = GT * 2 + 0.5: near perfect after median scaling, far off without it."""
    return batch["depth_gt"] * 2 + 0.5


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("md4all")
    root = make_tiny_dataset(tmp / "tiny", depth_cap_m=30.0)
    ds = schema.DatasetReader(root)
    schema.write_split(root, "md4all_night_val", ds.split("night_test"))
    schema.write_split(root, "md4all_rain_val", [])
    cfg = build(evaluate.EvaluateConfig, {"max_images": 3, "save_predictions": 1, "protocols": "both",
                                          "md4all_cap_m": 25.0}, "evaluate")
    summary = evaluate.run(cfg, root, tmp / "metrics", {"good": scaled_off}, tmp / "pred")
    return tmp, root, summary


def test_md4all_splits_scored_with_their_protocol(both):
    tmp, _, summary = both
    data = io.read_json(tmp / "metrics" / "good.json")
    steps = data["night_test"]["dense"]
    md4all = data["md4all_night_val"]["dense"]
    # the STEPS record is as it always was; md4all's names itself
    assert "name" not in steps["protocol"] and "unscaled" not in steps
    assert (steps["protocol"]["cap_m"], steps["protocol"]["min_depth_m"]) == (30.0, 1e-5)
    assert md4all["protocol"]["name"] == "md4all" and md4all["protocol"]["unscaled"] is True
    assert (md4all["protocol"]["cap_m"], md4all["protocol"]["min_depth_m"]) == (25.0, 0.1)
    # median scaling takes the factor 2 out; without it the prediction is twice too far
    assert md4all["abs_rel"] < 0.1 < 0.5 < md4all["unscaled"]["abs_rel"]  # (clipped at the cap)
    assert summary["skipped"]["md4all_rain_val"].endswith("lists no frames")
    assert summary["skipped"]["md4all_day_val"].startswith("no split file")
    assert "good md4all_night_val dense" in summary["scored"]


def test_unscaled_metrics_per_image_and_aggregate():
    gt = np.full((4, 4), 10.0)
    pred = np.full((4, 4), 20.0)
    p = DepthProtocol(cap_m=80.0, min_depth_m=0.1, name="md4all", unscaled=True)
    r = evaluate_image(pred, gt, p)
    assert r["abs_rel"] == pytest.approx(0.0) and r["unscaled"]["abs_rel"] == pytest.approx(1.0)
    assert aggregate([r, r])["unscaled"]["rmse"] == pytest.approx(10.0)
    assert "unscaled" not in evaluate_image(pred, gt, DepthProtocol())
    assert DepthProtocol().record() == {k: v for k, v in p.record().items() if k not in ("name", "unscaled")} | {
        "cap_m": 40.0, "min_depth_m": 1e-5}


def test_md4all_cap_by_dataset_source(tmp_path):
    root = make_tiny_dataset(tmp_path / "tiny")
    ds = schema.DatasetReader(root)
    schema.write_split(root, "md4all_night_test", ds.split("night_test"))
    cfg = build(evaluate.EvaluateConfig, {"protocols": "md4all"}, "evaluate")
    with pytest.raises(ConfigError, match=r"evaluate.md4all_cap_m: null, and .* is not one of \['nuscenes', 'robotcar'\]"):
        cfg.protocol_for("md4all_night_test", ds)
    seq = ds.split("night_test")[0][0]
    meta = ds.meta(seq)
    schema.write_sequence_meta(root, seq, schema.SequenceMeta(
        condition=meta.condition, K=meta.K, frames=meta.frames, fps=meta.fps, layers=meta.layers,
        extra={**meta.extra, "source": "robotcar"}))
    p = cfg.protocol_for("md4all_night_test", schema.DatasetReader(root))
    assert (p.name, p.cap_m, p.min_depth_m, p.median_scaling, p.unscaled) == ("md4all", 50.0, 0.1, True, True)
    # the STEPS protocol keeps every other split
    assert cfg.protocol_for("night_test", ds).name == "steps"


def test_protocol_config_errors():
    with pytest.raises(ConfigError, match=r"evaluate.protocols: 'kitti' is not one of"):
        build(evaluate.EvaluateConfig, {"protocols": "kitti"}, "evaluate")
    with pytest.raises(ConfigError, match=r"evaluate.md4all_splits: \['night_test'\] are in splits too"):
        build(evaluate.EvaluateConfig, {"protocols": "both", "md4all_splits": ["night_test"]}, "evaluate")
    with pytest.raises(ConfigError, match=r"evaluate.md4all_\*: min_depth_m \(90.0\) must be below cap_m"):
        build(evaluate.EvaluateConfig, {"protocols": "md4all", "md4all_min_depth_m": 90.0}, "evaluate")


def test_report_gives_both_tables_with_their_protocols(both):
    tmp, root, _ = both
    cfg = build(ReportConfig, {"figure_frames": 0, "extra_splits": []}, "report")
    report_run(cfg, tmp / "metrics", None, root, tmp / "out")
    text = (tmp / "out" / "results.md").read_text()
    assert "Protocol: STEPS (the RNW / STEPS release's); dataset tiny, split night_test" in text
    assert "## Depth under the md4all protocol" in text
    assert "## Depth on night_test, dense GT (Table I); STEPS protocol" in text
    assert "(Table II); STEPS protocol" in text and "(Fig. 6); STEPS protocol" in text
    assert "Protocol: md4all; dataset tiny, split md4all_night_val, dense GT, valid 0.1 < gt < 25 m" in text
    assert "### md4all_night_val, dense GT, no median scaling" in text
    data = io.read_json(tmp / "metrics" / "good.json")["md4all_night_val"]["dense"]
    assert f"| good | {rep.fmt(data['unscaled']['abs_rel'])} |" in text
    assert rep.protocol_splits(rep.load_metrics(tmp / "metrics"), "md4all") == ["md4all_night_val"]
    assert rep.protocol_splits(rep.load_metrics(tmp / "metrics"), "steps")[:2] == ["night_test", "day_test"]

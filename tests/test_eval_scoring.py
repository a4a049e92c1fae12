import numpy as np
import pytest
import torch

from fixtures_tiny import make_tiny_dataset, tiny_intrinsics
from stages import io
from stages.datasets.schema import DatasetReader, SchemaError, scale_intrinsics
from stages.evaluation.metrics import METRIC_NAMES, DepthProtocol, EvaluationError
from stages.evaluation.scoring import (evaluate_predictions, evaluate_split, frame_batch, frame_batches, has_gt,
                                       split_entries)
from stages.imaging import RegionThresholds


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return DatasetReader(make_tiny_dataset(tmp_path_factory.mktemp("ds") / "tiny"))


@pytest.fixture(scope="module")
def tiny_unlabelled(tmp_path_factory):
    return DatasetReader(make_tiny_dataset(tmp_path_factory.mktemp("ds") / "tiny_nolabels", night_regions=False))


def gt_predictor(key="depth_gt", scale=1.0):
    def predict(batch):
        return batch[key] * scale + (batch[key] == 0) * 1.0

    return predict


def test_frame_batch_keys_and_shapes(tiny):
    b = frame_batch(tiny, "night_000", "000001", num_scales=3)
    assert b["color"].shape == (1, 1, 3, 24, 32) and b["color"].dtype == torch.float32
    assert 0.0 <= b["color"].min() and b["color"].max() <= 1.0
    assert b["gray"].shape == (1, 1, 1, 24, 32)
    assert b["K"].shape == (1, 3, 3, 3)
    K = tiny_intrinsics(24, 32)
    assert torch.allclose(b["K"][0, 1].double(), torch.from_numpy(scale_intrinsics(K, 0.5, 0.5)), atol=1e-6)
    assert b["depth_gt"].shape == b["lidar_gt"].shape == b["regions"].shape == (1, 1, 24, 32)
    assert b["regions"].dtype == torch.int64
    assert b["seq"] == ["night_000"] and b["frame"] == ["000001"]
    # gray is Rec. 601 luma of color
    c = b["color"][0, 0]
    assert torch.allclose(b["gray"][0, 0, 0], 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2], atol=1e-6)


def test_perfect_predictor_and_record(tiny, tmp_path):
    out = tmp_path / "metrics" / "tiny" / "gt.json"
    res = evaluate_predictions(tiny, "night_test", gt_predictor(scale=4.0), DepthProtocol(), "dense", "gt",
                               out_path=out)
    assert res["abs_rel"] == pytest.approx(0.0, abs=1e-9)
    assert res["a1"] == 1.0
    assert res["median_ratio_mean"] == pytest.approx(1 / 4)
    assert res["median_ratio_std"] == pytest.approx(0.0, abs=1e-12)
    rec = res["protocol"]
    assert rec == {
        "cap_m": 40.0, "min_depth_m": 1e-5, "median_scaling": True, "resize": "nearest", "crop": None,
        "clip": True, "region_min_pixels": 1, "gt_kind": "dense", "split": "night_test", "dataset": "tiny",
        "n_images": 4, "method": "gt", "region_source": "labels",
        "region_thresholds": {"under_max": 0.05, "over_min": 0.9},
    }
    assert set(METRIC_NAMES) <= set(res)
    assert set(res["regions"]) == {"normal", "under", "over"}
    assert io.read_json(out) == res
    assert not list(out.parent.glob(".*tmp*"))


def test_sparse_gt_scores_only_lidar_pixels(tiny):
    # wrong everywhere except on the lidar rows: perfect against sparse, not against dense
    def predict(batch):
        d = batch["depth_gt"].clone()
        d[..., 1::3, :] *= 2.0
        d[..., 2::3, :] *= 2.0
        return d

    p = DepthProtocol(median_scaling=False)
    sparse = evaluate_predictions(tiny, "night_test", predict, p, "sparse", "m")
    dense = evaluate_predictions(tiny, "night_test", predict, p, "dense", "m")
    assert sparse["abs_rel"] == pytest.approx(0.0, abs=1e-9)
    assert dense["abs_rel"] == pytest.approx(2 / 3, rel=0.05)
    assert sparse["protocol"]["gt_kind"] == "sparse"


def test_prediction_is_resized_to_gt(tiny):
    def half(batch):
        d = batch["depth_gt"]
        return torch.nn.functional.interpolate(d, scale_factor=0.5, mode="nearest")

    res = evaluate_predictions(tiny, "day_test", half, DepthProtocol(), "dense", "half")
    assert 0 < res["abs_rel"] < 0.2  # nearest up-sampling of a half-size map: close, not exact


def test_max_images_and_intensity_regions(tiny_unlabelled):
    res = evaluate_predictions(tiny_unlabelled, "night_test", gt_predictor(), DepthProtocol(), "dense", "gt",
                               max_images=2, region_thresholds=RegionThresholds(0.1, 0.8))
    assert res["protocol"]["n_images"] == 2
    assert res["protocol"]["region_source"] == "intensity"
    assert res["protocol"]["region_thresholds"] == {"under_max": 0.1, "over_min": 0.8}
    assert res["regions"]["under"]["n_images"] == 2
    assert split_entries(tiny_unlabelled, "night_test", 3) == [("night_000", f"{i:06d}") for i in range(3)]


def test_missing_gt_layer_is_named(tmp_path):
    root = make_tiny_dataset(tmp_path / "t")
    reader = DatasetReader(root)
    meta = io.read_json(root / "sequences" / "day_000" / "meta.json")
    meta["layers"] = ["depth"]
    io.write_json(root / "sequences" / "day_000" / "meta.json", meta)
    reader = DatasetReader(root)
    assert not has_gt(reader, reader.split("day_test"), "sparse")
    assert has_gt(reader, reader.split("day_test"), "dense")
    with pytest.raises(SchemaError, match=r"split day_test has no sparse GT \(layer 'lidar'\) for sequences \['day_000'\]"):
        evaluate_predictions(reader, "day_test", gt_predictor(), DepthProtocol(), "sparse", "m")
    with pytest.raises(ValueError, match="gt_kind 'semi'"):
        evaluate_predictions(reader, "day_test", gt_predictor(), DepthProtocol(), "semi", "m")


def test_empty_gt_image_raises_with_name(tmp_path):
    root = make_tiny_dataset(tmp_path / "t")
    io.write_npy(root / "sequences" / "night_000" / "lidar" / "000002.npy", np.zeros((24, 32), np.float32))
    reader = DatasetReader(root)
    with pytest.raises(EvaluationError, match="night_test night_000 000002: no valid GT pixels"):
        evaluate_predictions(reader, "night_test", gt_predictor("lidar_gt"), DepthProtocol(), "sparse", "m")


def test_dict_output_batches_and_callback(tiny):
    seen = []

    def predict(batch):
        return {"depth": batch["depth_gt"], "enhanced": batch["color"][:, 0]}

    def batched():
        # two entries per batch: the runner accepts B > 1
        items = list(frame_batches(tiny, tiny.split("night_test")))
        for i in range(0, len(items), 2):
            pair = items[i : i + 2]
            yield {
                "color": torch.cat([b["color"] for b in pair]),
                "depth_gt": torch.cat([b["depth_gt"] for b in pair]),
                "seq": sum((b["seq"] for b in pair), []),
                "frame": sum((b["frame"] for b in pair), []),
            }

    res = evaluate_predictions(tiny, "night_test", predict, DepthProtocol(), "dense", "m", batches=batched(),
                               on_prediction=lambda s, f, b, d, e: seen.append((s, f, d.shape, e.shape)))
    assert res["abs_rel"] == pytest.approx(0.0, abs=1e-9)
    assert seen == [("night_000", f"{i:06d}", (1, 24, 32), (3, 24, 32)) for i in range(4)]


def test_batches_out_of_step_and_bad_shapes(tiny):
    wrong = list(frame_batches(tiny, list(reversed(tiny.split("night_test")))))
    with pytest.raises(EvaluationError, match="out of step with split night_test: got night_000 000003"):
        evaluate_predictions(tiny, "night_test", gt_predictor(), DepthProtocol(), "dense", "m", batches=wrong)
    short = list(frame_batches(tiny, tiny.split("night_test")[:2]))
    with pytest.raises(EvaluationError, match="batches ended before split night_test entry night_000 000002"):
        evaluate_predictions(tiny, "night_test", gt_predictor(), DepthProtocol(), "dense", "m", batches=short)
    with pytest.raises(EvaluationError, match=r"must return depth \(B, 1, h, w\), got \(1, 24, 32\)"):
        evaluate_predictions(tiny, "night_test", lambda b: b["depth_gt"][:, 0], DepthProtocol(), "dense", "m")
    with pytest.raises(EvaluationError, match="without 'depth'"):
        evaluate_predictions(tiny, "night_test", lambda b: {"disp": 1}, DepthProtocol(), "dense", "m")


def test_evaluate_split_predicts_once_for_all_gt_kinds(tiny):
    calls = []

    def predict(batch):
        calls.append(batch["frame"][0])
        return batch["depth_gt"] * (1.0 + 0.1 * torch.rand(batch["depth_gt"].shape, generator=torch.Generator().manual_seed(len(calls))))

    both = evaluate_split(tiny, "night_test", predict, DepthProtocol(), ("dense", "sparse"), "m")
    assert calls == ["000000", "000001", "000002", "000003"]
    assert list(both) == ["dense", "sparse"]
    calls.clear()
    sparse = evaluate_predictions(tiny, "night_test", predict, DepthProtocol(), "sparse", "m")
    assert sparse == both["sparse"]  # same noise per call index, same numbers
    assert both["dense"]["abs_rel"] != both["sparse"]["abs_rel"]
    with pytest.raises(ValueError, match="at least one gt_kind"):
        evaluate_split(tiny, "night_test", predict, DepthProtocol(), (), "m")

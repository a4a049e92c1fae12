import math

import numpy as np
import pytest

from stages.config import ConfigError, build
from stages.evaluation.metrics import (
    METRIC_NAMES,
    DepthProtocol,
    EvaluationError,
    aggregate,
    align_prediction,
    depth_metrics,
    evaluate_image,
    resize_prediction,
    valid_mask,
)

NO_SCALE = DepthProtocol(median_scaling=False, clip=False)


def test_depth_metrics_known_values():
    gt = np.array([2.0, 2.0, 2.0, 2.0])
    pred = np.array([2.0, 2.4, 3.0, 3.8])  # ratios 1, 1.2, 1.5, 1.9
    m = depth_metrics(gt, pred)
    assert set(m) == set(METRIC_NAMES)
    assert m["abs_rel"] == pytest.approx((0 + 0.2 + 0.5 + 0.9) / 4)
    assert m["sq_rel"] == pytest.approx((0 + 0.16 + 1.0 + 3.24) / 2 / 4)
    assert m["rmse"] == pytest.approx(math.sqrt((0 + 0.16 + 1.0 + 3.24) / 4))
    logs = [0, math.log(1.2), math.log(1.5), math.log(1.9)]
    assert m["rmse_log"] == pytest.approx(math.sqrt(sum(x * x for x in logs) / 4))
    assert m["a1"] == pytest.approx(0.5)  # 1, 1.2 < 1.25
    assert m["a2"] == pytest.approx(0.75)  # 1.5 < 1.5625
    assert m["a3"] == pytest.approx(1.0)  # 1.9 < 1.953125


def test_depth_metrics_symmetric_threshold_and_perfect():
    gt = np.array([1.0, 4.0])
    pred = np.array([2.0, 2.0])  # max(gt/pred, pred/gt) = 2 both
    m = depth_metrics(gt, pred)
    assert m["a3"] == 0.0
    assert m["abs_rel"] == pytest.approx((1.0 + 0.5) / 2)
    perfect = depth_metrics(gt, gt)
    assert perfect["abs_rel"] == 0 and perfect["rmse"] == 0 and perfect["a1"] == 1


def test_depth_metrics_rejects_bad_input():
    with pytest.raises(ValueError, match="differ in size"):
        depth_metrics(np.ones(3), np.ones(2))
    with pytest.raises(EvaluationError, match="positive"):
        depth_metrics(np.ones(2), np.array([1.0, 0.0]))
    with pytest.raises(EvaluationError, match="no pixels"):
        depth_metrics(np.ones(0), np.ones(0))


def test_median_scaling_per_image():
    gt = np.array([[2.0, 4.0, 6.0]])
    pred = np.array([[1.0, 2.0, 3.0]])
    r = evaluate_image(pred, gt, DepthProtocol())
    assert r["ratio"] == pytest.approx(2.0)
    assert r["abs_rel"] == pytest.approx(0.0)
    r = evaluate_image(pred, gt, DepthProtocol(median_scaling=False))
    assert r["ratio"] == 1.0
    assert r["abs_rel"] == pytest.approx(0.5)


def test_cap_and_min_depth_are_strict():
    gt = np.array([[0.0, 1e-5, 5.0, 40.0, 39.5, 50.0]])
    mask = valid_mask(gt, DepthProtocol(cap_m=40.0, min_depth_m=1e-5))
    assert mask.tolist() == [[False, False, True, False, True, False]]
    mask60 = valid_mask(gt, DepthProtocol(cap_m=60.0))
    assert mask60.tolist() == [[False, False, True, True, True, True]]


def test_clip_of_scaled_prediction():
    gt = np.array([[10.0, 10.0]])
    pred = np.array([[10.0, 100.0]])
    clipped = evaluate_image(pred, gt, DepthProtocol(median_scaling=False, cap_m=40.0))
    assert clipped["abs_rel"] == pytest.approx((0 + 30.0 / 10.0) / 2)
    unclipped = evaluate_image(pred, gt, NO_SCALE)
    assert unclipped["abs_rel"] == pytest.approx((0 + 90.0 / 10.0) / 2)
    # lower clip at min_depth_m
    low = evaluate_image(np.array([[1e-9, 10.0]]), gt, DepthProtocol(median_scaling=False, min_depth_m=0.5))
    assert low["abs_rel"] == pytest.approx((9.5 / 10.0 + 0) / 2)


def test_crop_fractions_truncate_like_monodepth2():
    gt = np.full((4, 4), 10.0)
    protocol = DepthProtocol(crop=(0.5, 1.0, 0.0, 0.5))
    rows, cols = valid_mask(gt, protocol).nonzero()
    assert rows.tolist() == [2, 2, 3, 3] and cols.tolist() == [0, 1, 0, 1]
    pred = np.full((4, 4), 10.0)
    pred[0, :] = 99.0  # outside the crop: ignored
    pred[3, 1] = 12.0
    r = evaluate_image(pred, gt, DepthProtocol(crop=(0.5, 1.0, 0.0, 0.5), median_scaling=False))
    assert r["n_pixels"] == 4
    assert r["abs_rel"] == pytest.approx(0.2 / 4)
    # 0.3 * 5 = 1.5 -> row 1 (truncation)
    assert valid_mask(np.ones((5, 1)), DepthProtocol(crop=(0.3, 1.0, 0.0, 1.0)))[:, 0].tolist() == [
        False, True, True, True, True]


def test_resize_nearest_and_bilinear():
    pred = np.array([[1.0, 2.0], [3.0, 4.0]])
    near = resize_prediction(pred, (4, 4), "nearest")
    assert near.tolist() == [[1, 1, 2, 2], [1, 1, 2, 2], [3, 3, 4, 4], [3, 3, 4, 4]]
    lin = resize_prediction(pred, (4, 4), "bilinear")
    # pixel centres: dst x = 1 -> src x = (1 + 0.5) / 2 - 0.5 = 0.25
    assert lin[0].tolist() == pytest.approx([1.0, 1.25, 1.75, 2.0])
    assert lin[:, 0].tolist() == pytest.approx([1.0, 1.5, 2.5, 3.0])
    with pytest.raises(ValueError, match="mode 'cubic'"):
        resize_prediction(pred, (4, 4), "cubic")
    # the prediction, not GT, is resized: a 2x2 prediction is scored on 4x4 GT pixels
    r = evaluate_image(pred, near, DepthProtocol(median_scaling=False))
    assert r["n_pixels"] == 16 and r["abs_rel"] == 0.0
    r = evaluate_image(pred, near, DepthProtocol(median_scaling=False, resize="bilinear"))
    assert r["abs_rel"] > 0


def test_empty_valid_mask_names_the_image():
    gt = np.zeros((3, 3))
    with pytest.raises(EvaluationError, match=r"night_test seq7 000012: no valid GT pixels"):
        evaluate_image(np.ones((3, 3)), gt, DepthProtocol(), name="night_test seq7 000012")
    far = np.full((3, 3), 50.0)
    with pytest.raises(EvaluationError, match="< 40.0 m"):
        align_prediction(np.ones((3, 3)), far, DepthProtocol(cap_m=40.0), name="x")


def test_bad_prediction_names_the_image():
    gt = np.full((2, 2), 5.0)
    pred = np.array([[1.0, np.nan], [0.0, 1.0]])
    with pytest.raises(EvaluationError, match="img3: prediction is not finite and positive at 2"):
        evaluate_image(pred, gt, DepthProtocol(), name="img3")


def test_regions_use_the_whole_image_scale():
    gt = np.array([[1.0, 2.0, 3.0, 4.0, 5.0]])
    pred = np.array([[2.0, 4.0, 6.0, 8.0, 100.0]])
    regions = np.array([[0, 0, 0, 1, 1]], dtype=np.uint8)
    r = evaluate_image(pred, gt, DepthProtocol(cap_m=40.0), regions)
    # ratio 3 / 6 = 0.5 -> [1, 2, 3, 4, 50] -> clipped [1, 2, 3, 4, 40]
    assert r["ratio"] == pytest.approx(0.5)
    under = r["regions"]["under"]
    assert under["rmse"] == pytest.approx(35.0 / math.sqrt(2))
    assert under["abs_rel"] == pytest.approx(3.5)
    assert under["n_pixels"] == 2
    assert r["regions"]["normal"]["rmse"] == pytest.approx(0.0)
    assert "over" not in r["regions"]


def test_region_min_pixels_skips_small_regions():
    gt = np.full((1, 4), 10.0)
    regions = np.array([[0, 0, 0, 2]], dtype=np.uint8)
    r = evaluate_image(gt * 2, gt, DepthProtocol(region_min_pixels=2), regions)
    assert set(r["regions"]) == {"normal"}
    with pytest.raises(EvaluationError, match="differ in size"):
        evaluate_image(gt, gt, DepthProtocol(), np.zeros((2, 2), np.uint8), name="a")


def test_aggregate_means_over_images_and_regions():
    gt1 = np.array([[2.0, 2.0, 2.0, 2.0]])
    pred1 = np.array([[2.0, 2.0, 3.0, 4.0]])
    reg1 = np.array([[0, 0, 1, 1]], dtype=np.uint8)
    gt2 = np.array([[4.0, 4.0]])
    pred2 = np.array([[4.0, 2.0]])
    reg2 = np.array([[0, 0]], dtype=np.uint8)
    p = DepthProtocol(median_scaling=False)
    r1 = evaluate_image(pred1, gt1, p, reg1, "a")
    r2 = evaluate_image(pred2, gt2, p, reg2, "b")
    agg = aggregate([r1, r2])
    assert agg["n_images"] == 2
    assert agg["abs_rel"] == pytest.approx(((0 + 0 + 0.5 + 1.0) / 4 + (0 + 0.5) / 2) / 2)
    assert agg["median_ratio_mean"] == 1.0 and agg["median_ratio_std"] == 0.0
    normal = agg["regions"]["normal"]
    # image a: normal pixels are perfect; image b: rmse sqrt(4 / 2)
    assert normal["rmse"] == pytest.approx((0.0 + math.sqrt(2.0)) / 2)
    assert normal["n_images"] == 2 and normal["n_pixels"] == 4
    under = agg["regions"]["under"]
    assert under["n_images"] == 1
    assert under["rmse"] == pytest.approx(math.sqrt((1.0 + 4.0) / 2))
    assert under["abs_rel"] == pytest.approx((0.5 + 1.0) / 2)
    assert agg["regions"]["over"] == {"rmse": None, "abs_rel": None, "n_images": 0, "n_pixels": 0}
    with pytest.raises(EvaluationError, match="no images"):
        aggregate([])


def test_median_ratio_statistics():
    p = DepthProtocol()
    gt = np.full((1, 3), 10.0)
    rows = [evaluate_image(gt / s, gt, p) for s in (1.0, 2.0, 4.0)]
    agg = aggregate(rows)
    assert agg["median_ratio_mean"] == pytest.approx(7.0 / 3)
    assert agg["median_ratio_std"] == pytest.approx(np.std([1.0, 2.0, 4.0]))


def test_protocol_as_config_validates():
    p = build(DepthProtocol, {"cap_m": 60, "crop": [0.4, 1.0, 0.0, 1.0], "resize": "bilinear"}, "evaluate")
    assert p.cap_m == 60.0 and p.crop == (0.4, 1.0, 0.0, 1.0)
    assert p.record()["crop"] == [0.4, 1.0, 0.0, 1.0]
    with pytest.raises(ConfigError, match="evaluate.crop"):
        build(DepthProtocol, {"crop": [0.6, 0.5, 0.0, 1.0]}, "evaluate")
    with pytest.raises(ConfigError, match="evaluate.crop"):
        build(DepthProtocol, {"crop": [0.0, 1.5, 0.0, 1.0]}, "evaluate")
    with pytest.raises(ConfigError, match="min_depth_m"):
        build(DepthProtocol, {"min_depth_m": 50, "cap_m": 40}, "evaluate")
    with pytest.raises(ConfigError, match="evaluate.resize"):
        build(DepthProtocol, {"resize": "area"}, "evaluate")

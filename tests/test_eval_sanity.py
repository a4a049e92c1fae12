import numpy as np
import pytest
import torch

from fixtures_tiny import CAMERA_HEIGHT_M, make_tiny_dataset
from stages.datasets.schema import DatasetReader
from stages.evaluation.metrics import DepthProtocol
from stages.evaluation.scoring import evaluate_predictions, frame_batch
from stages.evaluation.sanity import constant_predictor, ground_plane_depth, ground_plane_predictor, noisy_gt_predictor


def test_ground_plane_depth_known_values():
    K = torch.tensor([[[10.0, 0.0, 1.5], [0.0, 10.0, 1.5], [0.0, 0.0, 1.0]]])
    z = ground_plane_depth(K, 4, 3, camera_height_m=1.5, far_m=40.0)
    assert z.shape == (1, 1, 4, 3)
    # rows 0, 1 are above the horizon (v <= cy); row 2: 1.5 * 10 / 0.5 = 30; row 3: 1.5 * 10 / 1.5 = 10
    assert z[0, 0, :, 0].tolist() == pytest.approx([40.0, 40.0, 30.0, 10.0])
    assert torch.equal(z[..., 0], z[..., 2])  # independent of the column
    z20 = ground_plane_depth(K, 4, 3, camera_height_m=1.5, far_m=20.0)
    assert z20[0, 0, :, 0].tolist() == pytest.approx([20.0, 20.0, 20.0, 10.0])
    with pytest.raises(ValueError, match="camera_height_m"):
        ground_plane_depth(K, 4, 3, camera_height_m=0.0, far_m=20.0)


def test_constant_and_noisy_predictors():
    batch = {
        "color": torch.zeros(2, 1, 3, 4, 5),
        "depth_gt": torch.tensor([5.0, 10.0]).view(2, 1, 1, 1).expand(2, 1, 4, 5).clone(),
        "seq": ["a", "a"],
        "frame": ["0", "1"],
    }
    batch["depth_gt"][0, 0, 0, 0] = 0.0
    c = constant_predictor(7.0)(batch)
    assert c.shape == (2, 1, 4, 5) and torch.all(c == 7.0)
    n1 = noisy_gt_predictor(0.1)(batch)
    n2 = noisy_gt_predictor(0.1)(batch)
    assert torch.equal(n1, n2)  # deterministic
    assert n1[0, 0, 0, 0] > 0  # unknown GT is filled with a positive value
    logs = torch.log(n1[1] / 10.0)
    assert abs(float(logs.std()) - 0.1) < 0.05
    swapped = dict(batch, depth_gt=batch["depth_gt"].flip(0), seq=["a", "a"], frame=["1", "0"])
    # noise follows the image, not its place in the batch
    assert torch.allclose(noisy_gt_predictor(0.1)(swapped)[0], n1[1])
    assert torch.equal(noisy_gt_predictor(0.0)(batch)[1], batch["depth_gt"][1])
    with pytest.raises(KeyError, match="no 'lidar_gt'"):
        noisy_gt_predictor(0.1, "lidar_gt")(batch)
    with pytest.raises(ValueError, match="depth_m must be > 0"):
        constant_predictor(0.0)


def test_ground_plane_is_exact_on_the_road(tmp_path):
    reader = DatasetReader(make_tiny_dataset(tmp_path / "t"))
    batch = frame_batch(reader, "day_000", "000000")
    z = ground_plane_predictor(CAMERA_HEIGHT_M, far_m=1e3)(batch)[0, 0].numpy()
    gt = reader.depth("day_000", "000000")
    road = np.isclose(gt, z, rtol=1e-4)
    # the lower rows of the tiny scene are road (closer than the wall and outside the box)
    assert road[-4:].all()


@pytest.mark.parametrize("gt_kind,key", [("dense", "depth_gt"), ("sparse", "lidar_gt")])
def test_sanity_rows_order(tmp_path, gt_kind, key):
    reader = DatasetReader(make_tiny_dataset(tmp_path / "t"))
    p = DepthProtocol(cap_m=40.0)
    rows = {
        name: evaluate_predictions(reader, "night_test", fn, p, gt_kind, name)
        for name, fn in (
            ("noisy", noisy_gt_predictor(0.05, key)),
            ("plane", ground_plane_predictor(CAMERA_HEIGHT_M, far_m=40.0)),
            ("constant", constant_predictor()),
        )
    }
    for metric in ("abs_rel", "sq_rel", "rmse", "rmse_log"):
        assert rows["noisy"][metric] * 3 < rows["plane"][metric] < rows["constant"][metric], metric
    assert rows["noisy"]["a1"] > 0.95 > rows["plane"]["a1"]

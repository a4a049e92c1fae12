"""The diagnostic bounds (stages/methods/depth/md2_gt_*.py): the supervised loss is zero exactly at the
GT and learns, the GT-pose task feeds the true poses to md2's objective, and both train through
the train stage (which hands the supervised one its GT depth)."""
from __future__ import annotations

import pytest
import torch

from stages.config import build, deep_merge
from stages.dag.train import run
from stages.datasets.triplets import TripletDataset
from stages.depth.nets import MAX_DEPTH_M, MIN_DEPTH_M, depth_to_disp
from stages.methods.depth.md2_gt_depth import GTDepthBoundTask, log_depth_l1
from stages.methods.depth.md2_gt_pose import GTPoseBoundTask
from stages.methods.train_stage_config import TrainStageConfig
from stages.methods.depth.md2 import multiscale_photometric_loss
from stages.methods.registry import method_class
from tests.fixtures_tiny import make_tiny_dataset

H, W = 64, 96
SMOKE = {
    "init": "scratch",
    "model": {"encoder_width": 0.125, "pose_width": 0.125, "num_scales": 2, "init_depth": 5.0},
    "data": {"height": H, "width": W, "train_split": "day_train", "val_split": "day_test", "day_split": "",
             "max_val_images": 2},
    "engine": {"max_steps": 2, "batch_size": 2, "log_every": 1, "ckpt_every": 1, "val_every": 1, "device": "cpu",
               "seed": 5},
}


def cfg(method: str, **over) -> TrainStageConfig:
    return build(TrainStageConfig, deep_merge(SMOKE, {"method": method, **over}), "test")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_tiny_dataset(tmp_path_factory.mktemp("tiny"), height=H, width=W, n_frames=5)


def gt_batch(data):
    ds = TripletDataset(data, "day_train", height=H, width=W, num_scales=2, with_gt=True)
    return torch.utils.data.default_collate([ds[0], ds[1]])


def test_log_depth_l1_is_zero_at_the_gt_and_grows_with_a_scale_error():
    gt = torch.rand(2, 1, 8, 12) * 30 + 2
    gt[0, 0, 0, 0] = 0.0  # unknown: ignored
    exact = depth_to_disp(gt.clamp(min=1.0))
    assert log_depth_l1([exact], gt, MIN_DEPTH_M, MAX_DEPTH_M).item() == pytest.approx(0.0, abs=1e-4)
    doubled = depth_to_disp((gt * 2).clamp(min=1.0))
    assert log_depth_l1([doubled], gt, MIN_DEPTH_M, MAX_DEPTH_M).item() == pytest.approx(torch.log(torch.tensor(2.0)).item(),
                                                                                         abs=1e-3)
    with pytest.raises(ValueError, match="no GT depth"):
        log_depth_l1([exact], torch.zeros_like(gt), MIN_DEPTH_M, MAX_DEPTH_M)


def test_the_bounds_are_registered_and_only_the_supervised_one_needs_gt_in_training():
    assert method_class("md2_gt_depth") is GTDepthBoundTask
    assert method_class("md2_gt_pose") is GTPoseBoundTask
    assert GTDepthBoundTask.trains_on_gt and not getattr(GTPoseBoundTask, "trains_on_gt", False)


def test_supervised_bound_learns_the_gt_depth(data):
    torch.manual_seed(0)
    task = GTDepthBoundTask(cfg("md2_gt_depth"))
    task.bind(task.modules())
    b = gt_batch(data)
    opt = torch.optim.Adam(task.depth.parameters(), lr=2e-3)
    losses = []
    for step in range(15):
        loss = task.training_step(b, step)["G"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0], losses


def test_gt_pose_task_is_md2s_objective_with_the_true_poses(data):
    torch.manual_seed(0)
    task = GTPoseBoundTask(cfg("md2_gt_pose"))
    task.bind(task.modules())
    b = gt_batch(data)
    got = task.depth_loss(task.prepare(b), b)
    target, sources = b["color"][:, 0], [b["color"][:, 1], b["color"][:, 2]]
    want = multiscale_photometric_loss(target, sources, got["disps"], [b["pose_gt"][:, 1], b["pose_gt"][:, 2]],
                                       b["K"], resolution=task.cfg.loss.photometric_resolution,
                                       smoothness=task.cfg.loss.smoothness, min_depth=task.cfg.model.min_depth,
                                       max_depth=task.cfg.model.max_depth)
    assert torch.allclose(got["loss"], want["loss"])
    # the tiny dataset moves 0.5 m forward per frame: the pose of frame +1 says so
    assert b["pose_gt"][0, 2, 2, 3].abs().item() == pytest.approx(0.5, abs=1e-5)
    no_pose = {k: v for k, v in b.items() if k != "pose_gt"}
    with pytest.raises(ValueError, match="needs a dataset with poses"):
        task.depth_loss(task.prepare(no_pose), no_pose)


@pytest.mark.parametrize("method", ["md2_gt_depth", "md2_gt_pose"])
def test_bounds_train_through_the_stage(method, data, tmp_path):
    summary = run(cfg(method), data, tmp_path, progress=False)
    assert (tmp_path / "checkpoints" / "best.pt").is_file()
    assert summary["best"]["step"] in (1, 2)

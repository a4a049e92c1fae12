"""The train stage on a smoke SynthNight: outputs, resume, the methods end to end, the
checkpoints they need, errors; and MD2 learning on a smoke triplet."""
from __future__ import annotations

import json

import pytest
import torch

from stages.config import build, deep_merge
from stages.datasets.schema import SchemaError
from stages.datasets.triplets import TripletDataset
from stages.dag.generate import run as generate, smoke_config
from stages.methods.train_stage_config import TrainStageConfig, validation_settings
from stages.methods.depth.md2 import Monodepth2Task
from stages.dag.train import engine_config, run
from stages.methods.training_data import val_indices
from stages.training import CheckpointError, load_checkpoint

SMOKE = {
    "init": "scratch",
    "model": {"encoder_width": 0.125, "pose_width": 0.125, "num_scales": 2, "disc_width": 0.125, "pool_size": 4},
    "data": {"height": 64, "width": 96, "max_val_images": 2},
    "sie": {"calibration_channels": 4},
    "denoiser": {"width": 4, "num_blocks": 1},
    "engine": {"max_steps": 2, "batch_size": 2, "log_every": 1, "ckpt_every": 1, "device": "cpu", "seed": 5},
}
DAY = {"method": "md2", "data": {"train_split": "day_train", "val_split": "day_test", "day_split": ""}}


def cfg(*overrides: dict) -> TrainStageConfig:
    merged = SMOKE
    for o in overrides:
        merged = deep_merge(merged, o)
    return build(TrainStageConfig, merged, "test")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    generate(smoke_config(), root / "data", root / "fig")
    return root / "data"


@pytest.fixture(scope="module")
def day_run(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("day")
    summary = run(cfg(DAY), data, out, progress=False)
    return out, summary


def test_run_writes_checkpoints_logs_and_summary(day_run):
    out, summary = day_run
    for rel in ("checkpoints/last.pt", "checkpoints/best.pt", "summary.json", "config.json",
                "dvclive/plots/metrics/train/G.tsv", "dvclive/plots/metrics/val/abs_rel.tsv"):
        assert (out / rel).is_file(), rel
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["steps"] == 2 and on_disk["method"] == "md2" and on_disk["val_split"] == "day_test"
    assert on_disk["samples_per_s"] > 0 and on_disk["wall_s"] > 0
    assert 0 < on_disk["final_val"]["abs_rel"] < 5
    assert on_disk["best"]["metric"] == "abs_rel"
    best = load_checkpoint(out / "checkpoints" / "best.pt")
    assert best["task"]["model.encoder_width"] == 0.125 and best["task"]["method"] == "md2"


def test_run_resumes_from_last(day_run, data, tmp_path):
    out, _ = day_run
    import shutil
    copy = tmp_path / "day"
    shutil.copytree(out, copy)
    summary = run(cfg(DAY, {"engine": {"max_steps": 3}}), data, copy, progress=False)
    assert summary["resumed_from"].endswith("last.pt")
    assert summary["steps"] == 3 and summary["steps_this_run"] == 1
    assert load_checkpoint(copy / "checkpoints" / "last.pt")["step"] == 3


def test_a_resume_on_other_validation_images_measures_the_best_afresh_and_a_finished_run_keeps_its_summary(
        day_run, data, tmp_path):
    out, first = day_run
    import shutil
    copy = tmp_path / "day"
    shutil.copytree(out, copy)
    again = run(cfg(DAY), data, copy, progress=False)  # no step left: the finished run's figures
    assert again["steps_this_run"] == 0 and again["final_val"] == first["final_val"] is not None
    assert again["best"] == first["best"] and first["best"]["validation"] == {"images": 2, **validation_settings(cfg(DAY))}
    fewer_cfg = cfg(DAY, {"engine": {"max_steps": 3}, "data": {"max_val_images": 1}})
    fewer = run(fewer_cfg, data, copy, progress=False)  # 2 images before, 1 now: not comparable
    assert fewer["best"]["step"] == 3 and fewer["best"]["validation"] == {"images": 1, **validation_settings(fewer_cfg)}
    assert load_checkpoint(copy / "checkpoints" / "best.pt")["step"] == 3


def test_resume_with_other_loss_settings_is_refused(day_run, data, tmp_path):
    import shutil
    copy = tmp_path / "day"
    shutil.copytree(day_run[0], copy)
    with pytest.raises(CheckpointError, match="loss.smoothness"):
        run(cfg(DAY, {"loss": {"smoothness": 0.01}, "engine": {"max_steps": 3}}), data, copy, progress=False)


@pytest.mark.parametrize("variant", [
    {"method": "md2", "init": "day"},
    {"method": "md2", "input_enhancement": "he", "init": "day"},
    {"method": "rnw", "input_enhancement": "mcie", "loss": {"static_mask": True}, "init": "day"},
    {"method": "steps", "mask": "muc", "loss": {"static_mask": True}, "init": "day"},
    {"method": "steps", "joint": False, "mask": "mh"},
])
def test_night_methods_train_end_to_end(variant, data, day_run, tmp_path_factory):
    sie_out = tmp_path_factory.getbasetemp() / "sie_shared"
    if not (sie_out / "checkpoints" / "best.pt").is_file():
        run(cfg({"method": "sie", "engine": {"max_steps": 1}}), data, sie_out, progress=False)
    out = tmp_path_factory.mktemp("night")
    summary = run(cfg(variant, {"engine": {"max_steps": 1}}), data, out, day_checkpoint=day_run[0],
                  sie_checkpoint=sie_out, progress=False)
    assert summary["steps"] == 1 and summary["val_split"] == "night_val"
    assert all(v == v for v in summary["final_losses"].values())  # finite, logged
    assert (out / "checkpoints" / "best.pt").is_file()


def test_init_day_copies_the_day_nets(data, day_run, tmp_path):
    from stages.methods.factory import build_task
    task = build_task(cfg({"method": "md2", "init": "day"}), day_checkpoint=day_run[0])
    saved = load_checkpoint(day_run[0] / "checkpoints" / "best.pt")["modules"]
    assert all(torch.equal(v, task.depth.state_dict()[k]) for k, v in saved["depth"].items())
    with pytest.raises(CheckpointError, match="model"):
        build_task(cfg({"method": "md2", "init": "day", "model": {"encoder_width": 0.25}}),
                   day_checkpoint=day_run[0])


def test_prior_needs_a_day_checkpoint(data, tmp_path):
    with pytest.raises(CheckpointError, match="day_checkpoint"):
        run(cfg({"method": "rnw"}), data, tmp_path / "a", progress=False)
    with pytest.raises(CheckpointError, match="missing_day.pt"):
        run(cfg({"method": "rnw"}), data, tmp_path / "b", day_checkpoint=tmp_path / "missing_day.pt",
            progress=False)


def test_empty_or_missing_split_is_named(data, tmp_path):
    import shutil
    copy = tmp_path / "data"
    shutil.copytree(data, copy)
    (copy / "splits" / "night_train.txt").write_text("")
    with pytest.raises(SchemaError, match="night_train"):
        run(cfg({"method": "md2"}), copy, tmp_path / "out", progress=False)
    with pytest.raises(SchemaError, match="no_such_split"):
        run(cfg({"method": "md2", "data": {"val_split": "no_such_split"}}), data, tmp_path / "out2", progress=False)


def test_without_validation_best_is_the_final_weights(data, tmp_path):
    summary = run(cfg(DAY, {"data": {"val_split": ""}, "engine": {"max_steps": 1}}), data, tmp_path, progress=False)
    assert summary["final_val"] is None
    best, last = (load_checkpoint(tmp_path / "checkpoints" / f"{k}.pt") for k in ("best", "last"))
    assert best["kind"] == "best" and "optimizers" not in best
    assert all(torch.equal(best["modules"]["depth"][k], v) for k, v in last["modules"]["depth"].items())


def test_epoch_unit_converts_to_steps():
    c = cfg({"unit": "epochs", "engine": {"max_steps": 30, "schedule": "step", "step_at": [15], "batch_size": 4}})
    eng = engine_config(c, num_train=10)  # 3 steps per epoch
    assert eng.max_steps == 90 and eng.step_at == (45,)
    assert engine_config(cfg(), 10) == cfg().engine


def test_val_indices_spread_over_the_split():
    assert val_indices(100, 5) == [0, 25, 50, 74, 99]
    assert val_indices(3, 0) == [0, 1, 2] and val_indices(3, 10) == [0, 1, 2] and val_indices(7, 1) == [0]


def test_md2_steps_reduce_the_loss_on_a_smoke_triplet(data):
    c = cfg({"method": "md2", "data": {"train_split": "day_train"}})
    torch.manual_seed(0)
    task = Monodepth2Task(c)
    task.bind(task.modules())
    ds = TripletDataset(data, "day_train", height=64, width=96, num_scales=2)
    b = torch.utils.data.default_collate([ds[0], ds[1]])
    opt = torch.optim.Adam([p for g in task.param_groups()["G"] for p in g["params"]], lr=1e-3)
    losses = []
    for step in range(12):
        loss = task.training_step(b, step)["G"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert sum(losses[-3:]) / 3 < 0.9 * sum(losses[:3]) / 3, losses


def test_training_draws_change_per_visit_and_are_reproducible(data):
    from stages.methods.training_data import build_datasets
    train, val = build_datasets(cfg({"method": "rnw", "data": {"augment": True}}), data)
    assert val is not None and len(val) == 2

    def visit(seed):
        torch.manual_seed(seed)  # what the engine does per stream position
        return train[0]

    first, again = visit(1), visit(1)
    assert torch.equal(first["day_color"], again["day_color"]) and torch.equal(first["color"], again["color"])
    others = [visit(s) for s in range(2, 8)]
    assert any(not torch.equal(first["color"], o["color"]) for o in others)
    assert any(not torch.equal(first["day_color"], o["day_color"]) for o in others)


def test_profiles_smoke_sections_run_through_the_stage_registry(data, tmp_path):
    """The smoke profile: every train section validates, and the day -> SIE -> STEPS chain
    runs through stages.tooling.pipeline in seconds; the paper profile has the release's numbers."""
    from pathlib import Path

    import yaml

    from stages.config import read_params
    from stages.tooling.pipeline import load_stage_config, run_stage

    from stages.tooling import profiles

    params = profiles.render("smoke")
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(params))
    for variant in params["train_night"]:
        load_stage_config("train_night", path, variant=variant)
    paper = profiles.render("paper_nuscenes")
    for variant in paper["train_night"]:
        c = build(TrainStageConfig, deep_merge(paper["train_common"], paper["train_night"][variant]), variant)
        assert c.model.encoder_layers == 50 and c.data.height == 384 and c.engine.seed == 1024
    day = run_stage("train_day", load_stage_config("train_day", path), data_dir=data, out_dir=tmp_path / "day")
    sie = run_stage("pretrain_sie", load_stage_config("pretrain_sie", path), data_dir=data, out_dir=tmp_path / "sie")
    steps = run_stage("train_night", load_stage_config("train_night", path, variant="steps"), data_dir=data,
                      out_dir=tmp_path / "steps", day_checkpoint=tmp_path / "day" / "checkpoints" / "best.pt",
                      sie_checkpoint=tmp_path / "sie" / "checkpoints" / "best.pt", progress=False)
    assert day["steps"] == 3 and sie["steps"] == 2 and steps["steps"] == 2
    assert steps["best"]["metric"] == "abs_rel"


def test_day_matched_validation_feeds_the_day_rendering_and_names_a_split_without_it(data):
    """data.val_views: day_matched (the day prior's selection): validation items are the matched
    day renderings of the night split, with its GT; a split without them is refused by name."""
    from stages.methods.training_data import build_datasets
    from stages.datasets.schema import SchemaError

    night = cfg({"data": {"val_split": "night_val", "max_val_images": 3}})
    _, frames = build_datasets(night, data)
    _, day_views = build_datasets(cfg({"data": {"val_split": "night_val", "max_val_images": 3, "val_views": "day_matched"}}), data)
    assert len(frames) == len(day_views) == 3
    for a, b in zip(frames, day_views):
        assert b["color"].shape == a["color"].shape == (1, *a["day_matched"].shape)
        assert torch.equal(b["color"][0], a["day_matched"]) and not torch.equal(b["color"], a["color"])
        assert torch.equal(b["depth_gt"], a["depth_gt"]) and (a["seq"], a["frame"]) == (b["seq"], b["frame"])
    with pytest.raises(SchemaError, match="views day_matched: sequences .* of split day_test .* have no day_rgb"):
        build_datasets(cfg({"data": {"val_split": "day_test", "val_views": "day_matched"}}), data)

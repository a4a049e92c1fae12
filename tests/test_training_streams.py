"""Common random numbers within a seed chain, and the A/A arm's one redrawn stream
(stages/training/streams.py)."""
from __future__ import annotations

import pytest
import torch

from stages.config import ConfigError, build, deep_merge
from stages.dag.generate import run as generate, smoke_config
from stages.dag.train import build_datasets, engine_config
from stages.methods.train_stage_config import TrainStageConfig
from stages.training import build_loader
from stages.training.data import calibration_indices
from stages.training.streams import redrawn_seed, stream_seed

BASE = {
    "init": "scratch",
    "model": {"encoder_width": 0.125, "pose_width": 0.125, "num_scales": 2, "disc_width": 0.125, "pool_size": 4},
    "data": {"height": 64, "width": 96, "max_val_images": 2, "augment": True},
    "engine": {"max_steps": 4, "batch_size": 2, "device": "cpu", "seed": 7},
}


def cfg(override: dict) -> TrainStageConfig:
    """The tiny night config with ``override`` merged in."""
    return build(TrainStageConfig, deep_merge(BASE, override), "test")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("streams")
    generate(smoke_config(), out / "data", out / "fig")
    return out / "data"


def batches(c: TrainStageConfig, data) -> list[dict]:
    train, _ = build_datasets(c, data)
    return list(build_loader(train, engine_config(c, len(train))))


def test_two_methods_of_one_chain_see_the_same_batches_and_augmentation(data):
    md2 = batches(cfg({"method": "md2"}), data)
    # RNW draws an unpaired day frame per sample after the augmentation: it shifts nothing
    rnw = batches(cfg({"method": "rnw"}), data)
    assert len(md2) == len(rnw) == 4
    for a, b in zip(md2, rnw):
        assert torch.equal(a["index"], b["index"])
        assert torch.equal(a["color"], b["color"])  # the same flips and colour jitter
        assert "day_color" in b and "day_color" not in a
    other_chain = batches(cfg({"method": "md2", "engine": {"seed": 8}}), data)
    assert any(not torch.equal(a["color"], b["color"]) for a, b in zip(md2, other_chain))


def test_the_aa_arm_differs_in_its_named_stream_only(data):
    plain = cfg({"method": "md2"})
    aa = cfg({"method": "md2", "engine": {"redraw_stream": "order"}})
    for stream in ("sample", "step", "calibration"):
        assert stream_seed(aa.engine, stream) == stream_seed(plain.engine, stream) == 7
    assert stream_seed(aa.engine, "order") == redrawn_seed(7) != 7
    a, b = batches(plain, data), batches(aa, data)
    assert any(not torch.equal(x["index"], y["index"]) for x, y in zip(a, b))  # another batch order
    # the calibration batches of precise BN are shared: both arms validate on the same batches
    assert calibration_indices(50, stream_seed(aa.engine, "calibration"), 8) == calibration_indices(50, 7, 8)
    sample = batches(cfg({"method": "md2", "engine": {"redraw_stream": "sample"}}), data)
    for x, y in zip(a, sample):  # the same order, other augmentation draws
        assert torch.equal(x["index"], y["index"])
    assert any(not torch.equal(x["color"], y["color"]) for x, y in zip(a, sample))
    with pytest.raises(ConfigError, match="redraw_stream"):
        cfg({"engine": {"redraw_stream": "dropout"}})
    with pytest.raises(ValueError, match="unknown stream"):
        stream_seed(plain.engine, "dropout")

"""Row ``day_night_bn`` of stage score_day: the day prior with BatchNorm statistics re-estimated
on the night training frames (the batches md2's night run of the same seed calibrates on), no
weight changed; and :func:`stages.methods.training_data.calibration_inputs`, which builds those batches."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import yaml

from stages import io
from stages.config import ConfigError
from stages.dag.evaluate import DAY_NIGHT_BN, NIGHT_STATISTICS_VARIANT, EvaluateConfig, score, with_night_statistics
from stages.dag.generate import run as generate, smoke_config
from stages.dag.train import run as train
from stages.methods.training_data import build_datasets, calibration_inputs
from stages.datasets.schema import DatasetReader
from stages.evaluation.scoring import split_entries
from stages.methods.predictor import load_predictor
from stages.tooling import pipeline, profiles
from stages.training.batchnorm import recalibrated_batchnorm
from stages.training.data import build_calibration_loader

SEED = 3


@pytest.fixture(scope="module")
def prior(tmp_path_factory):
    """(data dir, params.yaml of the smoke profile, the day prior of seed SEED)."""
    root = tmp_path_factory.mktemp("night_bn")
    data = root / "data"
    generate(smoke_config(), data, root / "fig")
    params = root / "params.yaml"
    params.write_text(yaml.safe_dump(profiles.render("smoke")))
    day = root / "day"
    train(pipeline.load_stage_config("train_day", params, seed=SEED), data, day, progress=False)
    return data, params, day / "checkpoints" / "best.pt"


def night_config(params, seed=SEED, variant=NIGHT_STATISTICS_VARIANT, **overrides):
    return pipeline.load_stage_config("train_night", params, {"init": "scratch", **overrides}, variant=variant, seed=seed)


def test_calibration_inputs_are_the_night_runs_fixed_training_frames(prior):
    data, params, _ = prior
    cfg = night_config(params)
    inputs = calibration_inputs(cfg, data)
    train_ds, _ = build_datasets(cfg, data)
    batches = list(build_calibration_loader(train_ds, cfg.engine.bn_recalibration_batches, cfg.engine.batch_size,
                                            cfg.engine.seed))
    # at most bn_recalibration_batches (the smoke split holds fewer frames than 16 batches)
    assert 0 < len(inputs) == len(batches) <= cfg.engine.bn_recalibration_batches
    for got, batch in zip(inputs, batches):
        assert list(got) == ["depth.encoder"]
        assert torch.equal(got["depth.encoder"], batch["color"][:, 0])  # md2 feeds the frame as it is


def test_calibration_inputs_refuse_trained_enhancers_and_no_recalibration(prior):
    data, params, _ = prior
    with pytest.raises(ConfigError, match="passes through a trained sie"):
        calibration_inputs(night_config(params, variant="steps"), data)
    with pytest.raises(ConfigError, match="bn_recalibration_batches of method md2 is 0"):
        calibration_inputs(night_config(params, engine={"bn_recalibration_batches": 0}), data)


def test_row_scores_the_day_prior_with_the_night_statistics(prior, tmp_path):
    data, params, checkpoint = prior
    cfg = pipeline.load_stage_config("score", params)
    out = tmp_path / "row"
    result = score(cfg, data, checkpoint, out, DAY_NIGHT_BN, SEED, params_path=params)
    metrics = io.read_json(out / "metrics.json")
    assert result["method"] == metrics["method"] == DAY_NIGHT_BN and metrics["seed"] == SEED
    assert metrics["kind"] == "prior"
    rows = io.read_json(out / "per_image.json")["night_test"]["dense"]

    # the same statistics by hand: the plain net inside precise BN's context
    plain = load_predictor(checkpoint, fast=False)
    inputs = calibration_inputs(night_config(params), data)
    reader = DatasetReader(data)
    entries = split_entries(reader, "night_test", cfg.max_images)
    assert [(r["seq"], r["frame"]) for r in rows] == [tuple(e) for e in entries]
    own = score(cfg, data, checkpoint, tmp_path / "day", "day", SEED)
    day_rows = io.read_json(tmp_path / "day" / "per_image.json")["night_test"]["dense"]
    with recalibrated_batchnorm({"depth.encoder": plain.depth.encoder}, inputs):
        adapted = with_night_statistics(checkpoint, params, data, SEED)
        for seq, frame in entries:
            color = torch.from_numpy(np.ascontiguousarray(reader.rgb(seq, frame))).permute(2, 0, 1)[None].float() / 255.0
            by_hand = plain({"color": color})["depth"]
            np.testing.assert_allclose(adapted({"color": color})["depth"].numpy(), by_hand.numpy(), rtol=1e-4, atol=1e-5)
    # the statistics stay in the row's predictor after the context (a copy), and change the scores
    assert [r["abs_rel"] for r in rows] != [r["abs_rel"] for r in day_rows]
    assert own["headline"] != result["headline"]


def test_row_needs_the_night_runs_params(prior, tmp_path):
    data, _, checkpoint = prior
    cfg = EvaluateConfig(max_images=1)
    with pytest.raises(ValueError, match="day_night_bn needs params_path"):
        score(cfg, data, checkpoint, tmp_path / "row", DAY_NIGHT_BN, SEED)
    assert not (tmp_path / "row").exists()

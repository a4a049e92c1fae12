"""The ablation notebook's engine refuses seeds the DAG has no day prior or SIE for, naming the
missing file and the stage that makes it, before it trains anything."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from stages.dag import ablation
from stages.tooling import profiles
from stages.tooling.pipeline import day_checkpoint, sie_checkpoint


@pytest.fixture
def params_path(tmp_path):
    path = tmp_path / "params.yaml"
    profiles.write("smoke", path)
    return path


def _touch(path: str) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_bytes(b"")


@pytest.mark.parametrize("present, missing, stage", [
    ((), "day prior", "train_day"),
    ((day_checkpoint,), "pretrained SIE", "pretrain_sie"),
])
def test_a_seed_without_its_day_prior_or_sie_is_refused(tmp_path, params_path, present, missing, stage):
    artifacts = tmp_path / "artifacts"
    for path_of in present:
        _touch(path_of(7, artifacts))
    out = tmp_path / "ablation"
    with pytest.raises(FileNotFoundError, match=re.escape(f"seeds [7] have no {missing}")) as err:
        ablation.run(["md2"], [7], params_path, tmp_path / "data", out, artifacts_dir=artifacts)
    assert f"dvc repro {stage}" in str(err.value) and "seed7" in str(err.value)
    assert not out.exists()  # nothing trained, nothing written


def test_the_sie_of_each_seed_is_its_own_file(tmp_path):
    assert sie_checkpoint(1, tmp_path) != sie_checkpoint(2, tmp_path)
    assert sie_checkpoint(2, tmp_path).endswith("pretrain_sie/seed2/checkpoints/best.pt")

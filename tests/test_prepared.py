"""The helpers the prepare_* stages share (stages/datasets/prepared.py)."""
from __future__ import annotations

from dataclasses import dataclass

import pytest

from stages.config import ConfigError
from stages.datasets import prepared, schema


@dataclass
class _Cfg:
    name: str = "toy"
    width: int = 64
    height: int = 48
    depth_cap_m: float = 40.0


def test_stored_size_must_be_a_multiple_of_32_and_the_error_names_the_key():
    prepared.check_stored_size(_Cfg(height=64), "prepare_toy")
    with pytest.raises(ConfigError, match=r"prepare_toy\.height: 48 must be a multiple of 32"):
        prepared.check_stored_size(_Cfg(), "prepare_toy")


def test_training_splits_drop_the_edge_frames_and_unknown_splits_are_refused():
    lists = prepared.SplitLists()
    lists.add_train("night", "s0", ["a", "b", "c", "d"])
    lists.add("night_test", "s1", ["x"])
    assert lists.entries["night_train"] == [("s0", "b"), ("s0", "c")]
    assert lists.counts() == {"day_train": 0, "night_train": 2, "night_val": 0, "night_test": 1, "day_test": 0}
    with pytest.raises(ValueError, match="night_tset"):
        lists.add("night_tset", "s1", ["x"])


def test_finish_writes_splits_summary_and_dataset_info_last(tmp_path):
    out = schema.reset_dataset_dir(tmp_path / "ds")
    lists = prepared.SplitLists()
    lists.add("day_test", "s1", ["000001", "000002"])
    summary = prepared.finish_prepared(out, _Cfg(height=64), lists, {"frames": 2}, source="unit test",
                                       notes="none", start=0.0)
    assert summary["splits"]["day_test"] == 2 and summary["size"] == [64, 64] and summary["frames"] == 2
    assert (out / "splits" / "day_test.txt").read_text() == "s1 000001\ns1 000002\n"
    assert (out / "dataset.json").is_file() and not (out / schema.BUILDING_MARKER).exists()

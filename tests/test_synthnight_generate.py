"""The generate stage: the dataset it writes follows the schema and the split rules, it is
byte-for-byte deterministic, a killed run resumes to the same bytes, the figures exist, and
the config is validated."""
import json
from pathlib import Path

import numpy as np
import pytest

from stages.dag import generate
from stages.config import ConfigError, build, load
from stages.datasets import schema
from stages.dag.generate import GenerateConfig, plan, smoke_config

TINY = dict(day_train_sequences=1, night_train_sequences=1, night_val_sequences=1, night_test_sequences=1,
            day_test_sequences=1, train_frames=4, eval_frames=3, height=32, width=96)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    base = tmp_path_factory.mktemp("generate")
    cfg = smoke_config()
    result = generate.run(cfg, base / "data", base / "figures")
    return cfg, base / "data", base / "figures", result


def _files(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_dataset_follows_the_schema(smoke):
    cfg, root, _, result = smoke
    reader = schema.DatasetReader(root)
    assert reader.info.name == "synthnight" and reader.info.depth_cap_m == 40.0
    assert (reader.info.height, reader.info.width) == (48, 160)
    assert not (root / schema.BUILDING_MARKER).exists()
    assert result["sequences"] == 10 and result["frames"] == 60 and result["rendered"] == 10
    for seq in reader.sequences():
        meta = reader.meta(seq)
        assert meta.K_array.shape == (3, 3)
        assert len(meta.frames) == 6
        assert reader.poses(seq).shape == (6, 4, 4)
        night = seq.startswith("night")
        assert meta.condition == ("night" if night else "day")
        assert meta.extra["look"] in (("nuscenes", "robotcar") if night else ("",))
        expected = {"depth", "lidar", "regions", "moving"} | ({"day_rgb"} if seq.startswith("night_") else set())
        assert set(meta.layers) == expected, seq
        frame = meta.frames[2]
        assert reader.rgb(seq, frame).shape == (48, 160, 3)
        depth, lidar = reader.depth(seq, frame), reader.lidar(seq, frame)
        assert depth.dtype == np.float32 and (depth > 0).mean() > 0.5
        assert (lidar > 0).mean() < 0.5 and np.all(lidar >= 0)
        assert set(np.unique(reader.regions(seq, frame))) <= {0, 1, 2}
        if "day_rgb" in meta.layers:
            assert reader.day_rgb(seq, frame).shape == (48, 160, 3)


def test_splits_are_disjoint_and_train_frames_have_neighbours(smoke):
    _, root, _, _ = smoke
    reader = schema.DatasetReader(root)
    seqs = {}
    for split in schema.SPLITS:
        entries = reader.split(split)
        assert entries, split
        schema.validate_entries(reader, entries, split)
        seqs[split] = {s for s, _ in entries}
        assert all(s.startswith(split) for s in seqs[split])
        if split in ("day_train", "night_train"):
            for s, f in entries:
                assert reader.neighbour(s, f, -1) is not None and reader.neighbour(s, f, 1) is not None
        else:
            assert len(entries) == sum(len(reader.meta(s).frames) for s in seqs[split])
    names = list(seqs.values())
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            assert not names[i] & names[j]
    # both night looks are in the night splits
    looks = {reader.meta(s).extra["look"] for s in seqs["night_test"] | seqs["night_val"]}
    assert looks == {"nuscenes", "robotcar"}


def test_figures_and_realism_report(smoke):
    _, _, figures, result = smoke
    assert (figures / "contact_sheet.png").stat().st_size > 10_000
    report = json.loads((figures / "realism.json").read_text())
    assert set(report["looks"]) == {"nuscenes", "robotcar"}
    for look, r in report["looks"].items():
        assert r["frames"] > 0
        assert set(r["median_over_frames"]) == set(r["real_range"]) == set(r["accepted_range"])
    md = (figures / "realism.md").read_text()
    assert "| median |" in md and "robotcar" in md
    assert set(result["realism_within"]) == {"nuscenes", "robotcar"}


def test_generation_is_deterministic_and_resumes_to_the_same_bytes(tmp_path):
    cfg = build(GenerateConfig, {**generate.SMOKE, **TINY}, "generate")
    generate.run(cfg, tmp_path / "a", tmp_path / "fa")
    generate.run(cfg, tmp_path / "b", tmp_path / "fb")
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert a.keys() == b.keys() and len(a) > 50
    assert all(a[k] == b[k] for k in a), [k for k in a if a[k] != b[k]][:5]
    # simulate a run killed during night_test_000: its marker never got written, a frame is
    # missing, dataset.json is gone and the build marker is present
    seq = tmp_path / "b" / "sequences" / "night_test_000"
    (seq / ".done").unlink()
    (seq / "rgb" / "000001.png").unlink()
    (seq / "meta.json").unlink()
    (tmp_path / "b" / "dataset.json").unlink()
    (tmp_path / "b" / schema.BUILDING_MARKER).write_text("build in progress\n")
    result = generate.run(cfg, tmp_path / "b", tmp_path / "fb")
    assert result["rendered"] == 1
    assert "night_test_000" not in result["skipped"] and len(result["skipped"]) == 4
    assert _files(tmp_path / "b") == a
    # a changed config re-renders (and drops stale files) instead of skipping
    cfg2 = build(GenerateConfig, {**generate.SMOKE, **TINY, "eval_frames": 2}, "generate")
    result = generate.run(cfg2, tmp_path / "b", tmp_path / "fb")
    assert result["rendered"] == 3  # the three eval sequences changed length
    assert not (tmp_path / "b" / "sequences" / "night_test_000" / "rgb" / "000002.png").exists()


def test_refuses_to_overwrite_a_folder_that_is_not_a_dataset(tmp_path):
    (tmp_path / "precious.txt").write_text("keep me")
    cfg = build(GenerateConfig, {**generate.SMOKE, **TINY}, "generate")
    with pytest.raises(schema.SchemaError, match=str(tmp_path)):
        generate.run(cfg, tmp_path, tmp_path / "figures")
    assert (tmp_path / "precious.txt").read_text() == "keep me"


def test_plan_spreads_the_looks_and_seeds_per_split():
    cfg = build(GenerateConfig, {}, "generate")
    jobs = plan(cfg)
    night = [j.look for j in jobs if j.split == "night_train"]
    assert night.count("robotcar") == 4 and night.count("nuscenes") == 4
    assert night[:4] == ["nuscenes", "robotcar", "nuscenes", "robotcar"]
    only = [j.look for j in plan(build(GenerateConfig, {"robotcar_share": 0.0}, "generate")) if j.condition == "night"]
    assert set(only) == {"nuscenes"}
    # adding day_train sequences leaves the night sequences' jobs unchanged
    more = plan(build(GenerateConfig, {"day_train_sequences": 9}, "generate"))
    assert [j for j in more if j.split != "day_train"] == [j for j in jobs if j.split != "day_train"]
    # the default profile's size (the brief: ~1500-2500 frames); every night frame also has its
    # matched day rendering (the oracle rows train and score on them)
    assert 1500 <= sum(j.frames for j in jobs) <= 2500
    assert all(j.with_day == (j.condition == "night") for j in jobs)


@pytest.mark.parametrize("key, value, message", [
    ("bogus", 1, "unknown key"),
    ("height", "tall", "generate.height: expected an integer"),
    ("width", 4, "generate.width: 4 is below the minimum 16"),
    ("robotcar_share", 1.5, "generate.robotcar_share: 1.5 is above the maximum 1.0"),
    ("fps", 0, "generate.fps: 0.0 must be greater than 0"),
    ("speed_mps", [9.0, 3.0], "generate.speed_mps: min 9.0 exceeds max 3.0"),
    ("speed_mps", [3.0], "generate.speed_mps: expected 2 items"),
    ("workers", True, "generate.workers: expected an integer"),
])
def test_config_validation_names_the_key(key, value, message):
    with pytest.raises(ConfigError, match=message) as err:
        build(GenerateConfig, {key: value}, "generate")
    assert "generate" in str(err.value) and key in str(err.value)


def test_config_loads_from_a_params_file(tmp_path):
    (tmp_path / "params.yaml").write_text("generate:\n  height: 48\n  width: 160\n")
    cfg = load(GenerateConfig, "generate", tmp_path / "params.yaml", {"seed": 3})
    assert (cfg.height, cfg.width, cfg.seed) == (48, 160, 3)
    with pytest.raises(TypeError, match="GenerateConfig"):
        generate.run({"height": 48}, tmp_path / "d", tmp_path / "f")

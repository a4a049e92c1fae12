"""The on-disk dataset schema: round trips, intrinsics scaling, and errors naming the file."""
import json

import numpy as np
import pytest

from stages.datasets import schema

H, W = 6, 8
K = ((5.0, 0.0, 3.5), (0.0, 5.0, 2.5), (0.0, 0.0, 1.0))


def _write(root, n=3):
    schema.write_dataset_info(root, schema.DatasetInfo(name="t", source="test", height=H, width=W, depth_cap_m=40.0))
    frames = tuple(f"{i:06d}" for i in range(n))
    schema.write_sequence_meta(root, "s0", schema.SequenceMeta(condition="night", K=K, frames=frames,
                                                               layers=("depth", "lidar", "regions", "moving")))
    rng = np.random.default_rng(0)
    for f in frames:
        schema.write_frame(root, "s0", f, rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
                           depth=rng.uniform(1, 50, (H, W)), lidar=np.zeros((H, W)),
                           regions=np.ones((H, W), np.uint8), moving=np.zeros((H, W), np.uint8))
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = np.arange(n) * 0.7
    schema.write_poses(root, "s0", poses)
    schema.write_split(root, "night_train", [("s0", frames[1])])
    schema.write_split(root, "night_test", [])
    return frames, poses


def test_round_trip_shapes_and_dtypes(tmp_path):
    frames, poses = _write(tmp_path)
    r = schema.DatasetReader(tmp_path)
    assert r.info.name == "t" and (r.info.height, r.info.width) == (H, W)
    assert r.sequences() == ["s0"]
    meta = r.meta("s0")
    assert meta.condition == "night" and meta.frames == frames
    np.testing.assert_array_equal(meta.K_array, np.array(K))
    assert r.rgb("s0", frames[0]).shape == (H, W, 3) and r.rgb("s0", frames[0]).dtype == np.uint8
    assert r.depth("s0", frames[0]).dtype == np.float32 and r.depth("s0", frames[0]).shape == (H, W)
    assert r.regions("s0", frames[0]).dtype == np.uint8
    assert r.has("s0", "depth") and not r.has("s0", "day_rgb")
    np.testing.assert_allclose(r.poses("s0"), poses, atol=1e-9)
    assert r.split("night_train") == [("s0", frames[1])] and r.split("night_test") == []
    assert r.neighbour("s0", frames[1], -1) == frames[0] and r.neighbour("s0", frames[0], -1) is None
    assert r.neighbour("s0", frames[2], 1) is None


def test_rgb_keeps_channel_order(tmp_path):
    _write(tmp_path)
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = 200  # red
    schema.write_frame(tmp_path, "s0", "000000", img)
    assert schema.DatasetReader(tmp_path).rgb("s0", "000000")[0, 0].tolist() == [200, 0, 0]


def test_scale_and_crop_intrinsics_known_values():
    K0 = np.array(K)
    K1 = schema.scale_intrinsics(K0, 0.5, 0.5)
    # pixel centres: u -> (u + 0.5) * s - 0.5
    np.testing.assert_allclose(K1, [[2.5, 0, 1.5], [0, 2.5, 1.0], [0, 0, 1]])
    # composing two halvings equals one quartering
    np.testing.assert_allclose(schema.scale_intrinsics(K1, 0.5, 0.5), schema.scale_intrinsics(K0, 0.25, 0.25))
    np.testing.assert_allclose(schema.crop_intrinsics(K0, 2, 1)[:2, 2], [1.5, 1.5])
    with pytest.raises(schema.SchemaError, match="3x3"):
        schema.scale_intrinsics(np.eye(2), 1, 1)


def test_splat_depth_keeps_the_nearest_point():
    u = np.array([1.2, 0.8, 3.0, -2.0])
    v = np.array([1.0, 1.4, 0.0, 0.0])
    z = np.array([5.0, 3.0, 7.0, 1.0])
    d = schema.splat_depth(u, v, z, 2, 4)
    assert d.dtype == np.float32
    assert d[1, 1] == 3.0 and d[0, 3] == 7.0 and (d > 0).sum() == 2


def test_missing_dataset_json(tmp_path):
    with pytest.raises(schema.SchemaError, match=str(tmp_path / "dataset.json")):
        schema.DatasetReader(tmp_path)


def test_wrong_K_shape_names_meta_json(tmp_path):
    _write(tmp_path)
    path = tmp_path / "sequences" / "s0" / "meta.json"
    meta = json.loads(path.read_text())
    meta["K"] = [[1, 0, 0], [0, 1, 0]]
    path.write_text(json.dumps(meta))
    with pytest.raises(schema.SchemaError, match=str(path)):
        schema.DatasetReader(tmp_path).meta("s0")
    with pytest.raises(schema.SchemaError, match="K must be 3x3"):
        schema.write_sequence_meta(tmp_path, "s1", schema.SequenceMeta(condition="day", K=((1.0, 0.0),), frames=()))


def test_bad_split_line_and_missing_split(tmp_path):
    _write(tmp_path)
    path = tmp_path / "splits" / "day_train.txt"
    path.write_text("s0 000000\nonly-one-column\n")
    with pytest.raises(schema.SchemaError, match=f"{path}:2"):
        schema.DatasetReader(tmp_path).split("day_train")
    with pytest.raises(schema.SchemaError, match=str(tmp_path / "splits" / "day_test.txt")):
        schema.DatasetReader(tmp_path).split("day_test")


def test_image_size_mismatch_and_corrupt_layers_name_the_file(tmp_path):
    frames, _ = _write(tmp_path)
    schema.write_frame(tmp_path, "s0", frames[0], np.zeros((H + 1, W, 3), np.uint8))
    path = tmp_path / "sequences" / "s0" / "rgb" / f"{frames[0]}.png"
    with pytest.raises(schema.SchemaError, match=str(path)):
        schema.DatasetReader(tmp_path).rgb("s0", frames[0])
    depth = tmp_path / "sequences" / "s0" / "depth" / f"{frames[1]}.npy"
    np.save(depth, np.zeros((H, W), np.float64))
    with pytest.raises(schema.SchemaError, match=str(depth)):
        schema.DatasetReader(tmp_path).depth("s0", frames[1])
    depth.write_bytes(b"garbage")
    with pytest.raises(ValueError, match=str(depth)):
        schema.DatasetReader(tmp_path).depth("s0", frames[1])


def test_poses_with_wrong_row_count(tmp_path):
    _write(tmp_path)
    path = tmp_path / "sequences" / "s0" / "poses.txt"
    path.write_text(" ".join(["0"] * 12) + "\n")
    with pytest.raises(schema.SchemaError, match=str(path)):
        schema.DatasetReader(tmp_path).poses("s0")


def test_validate_entries_and_unknown_layer(tmp_path):
    _write(tmp_path)
    r = schema.DatasetReader(tmp_path)
    with pytest.raises(schema.SchemaError, match="night_val.txt: frame s0 999999 is not in meta.json"):
        schema.validate_entries(r, [("s0", "999999")], "night_val")
    with pytest.raises(schema.SchemaError, match="unknown layers"):
        schema.write_sequence_meta(tmp_path, "s1", schema.SequenceMeta(condition="day", K=K, frames=(),
                                                                       layers=("thermal",)))
    with pytest.raises(schema.SchemaError, match="not listed"):
        r.neighbour("s0", "999999", 1)

"""prepare_carla_epe on tiny native CARLA-EPE fixtures (npy and CARLA 24-bit depth)."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from fixtures_native import carla_depth, encode_carla_depth, make_carla_epe
from stages.config import ConfigError, build
from stages.datasets import carla_epe as ce
from stages.datasets.schema import DatasetReader
from stages.dag.prepare_carla_epe import PrepareCarlaEpeConfig, output_intrinsics, run

# native 192x108 -> 96x54 -> centre crop 64x32 at (16, 11)
SMALL = {"resize_width": 96, "resize_height": 54, "width": 64, "height": 32}
SEQS = {"town01_a": 4, "town01_b": 3, "town02_a": 3, "town03_a": 3}


def cfg(**kw) -> PrepareCarlaEpeConfig:
    return build(PrepareCarlaEpeConfig, {**SMALL, **kw}, "prepare_carla_epe")


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    src = make_carla_epe(tmp_path_factory.mktemp("ce_src"), SEQS, size=(192, 108))
    out = tmp_path_factory.mktemp("ce_out") / "carla_epe"
    summary = run(cfg(test_fraction=0.25, val_fraction=0.25), str(src), str(out))
    return DatasetReader(out), summary


def test_intrinsics_from_fov():
    K = ce.intrinsics_from_fov(192, 108, 90.0)
    # fx = W / (2 tan 45 deg) = 96; principal point at the centre, (W - 1) / 2 with pixel centres
    np.testing.assert_allclose(K, [[96, 0, 95.5], [0, 96, 53.5], [0, 0, 1]], atol=1e-12)
    assert ce.intrinsics_from_fov(800, 600, 60.0)[0, 0] == pytest.approx(400 / math.tan(math.radians(30)))
    with pytest.raises(ce.CarlaEpeError, match=r"field of view must be in \(0, 180\) degrees, got 180"):
        ce.intrinsics_from_fov(10, 10, 180.0)


def test_release_geometry_intrinsics():
    """1920x1080, fov 90 -> 960x540 (0.5x) -> 768x384 at (96, 78): the centre stays the centre."""
    K = output_intrinsics(build(PrepareCarlaEpeConfig, {}, "prepare_carla_epe"), 1920, 1080)
    np.testing.assert_allclose(K, [[480, 0, 383.5], [0, 480, 191.5], [0, 0, 1]], atol=1e-9)


def test_sizes_cap_layers_and_colour(prepared):
    ds, summary = prepared
    assert (ds.info.width, ds.info.height, ds.info.depth_cap_m) == (64, 32, 40.0)
    assert summary["native_size"] == [192, 108] and summary["frames"] == 13
    for seq in ds.sequences():
        meta = ds.meta(seq)
        assert meta.condition == "night" and ds.has(seq, "depth")
        np.testing.assert_allclose(meta.K_array, [[48, 0, 31.5], [0, 48, 15.5], [0, 0, 1]], atol=1e-9)
        rgb = ds.rgb(seq, meta.frames[0])
        assert rgb.shape == (32, 64, 3)
        assert (rgb[..., 0] == 200).all() and (rgb[..., 1] == 0).all()  # red stays red


def test_dense_depth_resized_with_pixel_centres(prepared):
    """Fixture depth 2 + v / 4 + frame index. Stored row r is resized row r + 11, whose centre
    maps to native row 2 (r + 11) + 0.5 -> the nearest native row is 2 (r + 11) + 1."""
    ds, _ = prepared
    for i, frame in enumerate(ds.meta("town01_a").frames):
        depth = ds.depth("town01_a", frame)
        assert depth.shape == (32, 64) and depth.dtype == np.float32
        expected = 2.0 + (2 * (np.arange(32) + 11) + 1) / 4.0 + i
        np.testing.assert_allclose(depth[:, 5], expected, atol=1e-5)


def test_automatic_splits(prepared):
    ds, summary = prepared
    # 4 night sequences, 1 test (pick_evenly -> index 2), then 1 val among the other 3 (index 1)
    assert summary["test_sequences"] == ["town02_a"] and summary["val_sequences"] == ["town01_b"]
    assert ds.split("night_test") == [("town02_a", f) for f in ds.meta("town02_a").frames]
    assert {s for s, _ in ds.split("night_train")} == {"town01_a", "town03_a"}
    assert [f for s, f in ds.split("night_train") if s == "town01_a"] == ["000001", "000002"]
    assert ds.split("day_train") == [] and ds.split("day_test") == []


def test_carla_png_depth_and_flat_layout_with_blocks(tmp_path):
    src = tmp_path / "src"
    make_carla_epe(src, {"flat": 9}, size=(192, 108), depth_format="carla_png")
    flat = src / "flat"
    summary = run(cfg(block_frames=3, test_fraction=0.3, val_fraction=0.3, depth_format="carla_png"),
                  str(flat), str(tmp_path / "out"))
    ds = DatasetReader(tmp_path / "out")
    assert ds.sequences() == ["main_b000", "main_b001", "main_b002"]
    assert summary["test_sequences"] == ["main_b001"] and summary["val_sequences"] == ["main_b002"]
    # 24-bit code: 1000 m / (2^24 - 1) = 6e-5 m resolution
    np.testing.assert_allclose(ds.depth("main_b000", "000000")[0, 0], 2.0 + 23 / 4.0, atol=1e-4)


def test_decode_carla_depth_known_values():
    rgb = np.array([[[255, 255, 255], [0, 0, 0], [1, 0, 0], [0, 0, 128]]], np.uint8)
    np.testing.assert_allclose(ce.decode_carla_depth(rgb)[0],
                               [1000.0, 0.0, 1000.0 / (256 ** 3 - 1), 128 * 65536 * 1000.0 / (256 ** 3 - 1)], rtol=1e-6)
    depth = carla_depth(4, 3)
    np.testing.assert_allclose(ce.decode_carla_depth(encode_carla_depth(depth)), depth, atol=1e-4)


# ----------------------------------------------------------------------------- errors

def test_depth_unit_and_format_errors(tmp_path):
    folder = tmp_path / "d"
    folder.mkdir()
    np.save(folder / "norm.npy", np.full((4, 4), 0.5, np.float32))
    np.save(folder / "mm.npy", np.full((4, 4), 5000.0, np.float32))
    cv2.imwrite(str(folder / "gray.png"), np.full((4, 4), 100, np.uint8))
    with pytest.raises(ce.CarlaEpeError, match=r"norm.npy: max depth 0.5 <= 1: probably CARLA's normalised depth"):
        ce.read_depth(folder / "norm.npy")
    with pytest.raises(ce.CarlaEpeError, match=r"mm.npy: max depth 5000 > 1000 \(CARLA's far plane\): not metres"):
        ce.read_depth(folder / "mm.npy")
    with pytest.raises(ce.CarlaEpeError, match=r"gray.png: single-channel depth PNG"):
        ce.read_depth(folder / "gray.png")


def test_missing_depth_and_size_mismatch(tmp_path):
    src = make_carla_epe(tmp_path / "src", {"a": 3, "b": 3, "c": 3}, size=(192, 108))
    (src / "b" / "depth" / "000002.npy").unlink()
    with pytest.raises(ce.CarlaEpeError, match=r"missing depth for frame 000002: none of .*b/depth/000002.npy"):
        run(cfg(), str(src), str(tmp_path / "out"))
    assert not (tmp_path / "out").exists()  # checked before anything is written
    np.save(src / "b" / "depth" / "000002.npy", carla_depth(108, 192))
    cv2.imwrite(str(src / "c" / "rgb" / "000001.png"), np.zeros((100, 192, 3), np.uint8))
    with pytest.raises(ce.CarlaEpeError, match=r"c/rgb/000001.png: image is 192x100, the first is 192x108"):
        run(cfg(), str(src), str(tmp_path / "out"))


def test_depth_without_image(tmp_path):
    src = make_carla_epe(tmp_path / "src", {"a": 3, "b": 3, "c": 3}, size=(192, 108))
    (src / "a" / "rgb" / "000001.png").unlink()
    with pytest.raises(ce.CarlaEpeError, match=r"a/depth: 1 depth files have no image in a/ \(first: 000001\)"):
        run(cfg(), str(src), str(tmp_path / "out"))


def test_too_few_sequences(tmp_path):
    src = make_carla_epe(tmp_path / "src", {"only": 5}, size=(192, 108))
    with pytest.raises(ce.CarlaEpeError, match=r"1 night sequences cannot give 1 test, 1 val and 1 train sequence; set block_frames"):
        run(cfg(), str(src), str(tmp_path / "out"))


def test_config_errors(tmp_path):
    with pytest.raises(ConfigError, match=r"prepare_carla_epe.width/height: 128x32 is larger than the resized 96x54"):
        cfg(width=128)
    with pytest.raises(ConfigError, match=r"prepare_carla_epe.fov_deg: 0.0 must be greater than 0"):
        cfg(fov_deg=0)
    src = make_carla_epe(tmp_path / "src", {"x": 2, "y": 2}, size=(192, 108))
    with pytest.raises(ConfigError, match=r"prepare_carla_epe.test_sequences: \['nope'\] are not night sequences"):
        run(cfg(test_sequences=["nope"]), str(src), str(tmp_path / "out"))
    with pytest.raises(ConfigError, match=r"prepare_carla_epe: \['x'\] listed in both test_sequences and val_sequences"):
        run(cfg(test_sequences=["x"], val_sequences=["x"]), str(src), str(tmp_path / "out"))


def test_rebuild_replaces_a_previous_dataset(tmp_path):
    src = make_carla_epe(tmp_path / "src", {"a": 3, "b": 3, "c": 3}, size=(192, 108))
    out = tmp_path / "out"
    run(cfg(), str(src), str(out))
    run(cfg(max_sequences=3, test_sequences=["b"], val_sequences=["c"], max_frames_per_sequence=2), str(src), str(out))
    ds = DatasetReader(out)
    assert ds.sequences() == ["a", "b", "c"] and ds.meta("a").frames == ("000000", "000001")
    assert not (out / ".building").exists()
    assert not (out / "sequences" / "a" / "rgb" / "000002.png").exists()  # nothing stale left

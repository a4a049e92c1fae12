"""The predict command: files written per frame (shapes, dtypes, original resolution), scale,
colour mapping by hand, STEPS vs MD2 outputs, the CLI, and errors that name the file."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import matplotlib
import numpy as np
import pytest
import torch

from fixtures_tiny import make_tiny_dataset
from stages import io
from stages.dag import train
from stages.config import ConfigError, build, deep_merge
from stages.methods.train_stage_config import TrainStageConfig
from stages.methods.predictor import load_predictor
from stages.apps.predict import PredictError, collect_inputs, colorize_depth, main, predict
from stages.training import CheckpointError
from stages.training.checkpoint import FORMAT

NET = 64  # network size of the tiny checkpoints (the smallest the 5-level encoder takes)

TINY = {
    "init": "scratch",
    "model": {"encoder_layers": 18, "encoder_width": 0.125, "pose_layers": 18, "pose_width": 0.125,
              "num_scales": 2, "disc_width": 0.125, "pool_size": 4},
    "data": {"height": NET, "width": NET, "val_split": ""},
    "engine": {"max_steps": 1, "batch_size": 1, "log_every": 1, "ckpt_every": 1, "device": "cpu", "seed": 3},
}


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    """best.pt of one training step of md2 and of steps (SIE from scratch, no GAN prior, M_uc)
    on a 3-frame tiny dataset, through the real train stage."""
    root = tmp_path_factory.mktemp("predict_ckpt")
    data = make_tiny_dataset(root / "data", height=NET, width=NET, n_frames=3)
    out = {}
    for method, extra in (("md2", {}), ("steps", {"sie_init": "scratch", "mask": "muc", "loss": {"gan_weight": 0.0}})):
        cfg = build(TrainStageConfig, deep_merge(TINY, {"method": method, **extra}), "test")
        summary = train.run(cfg, data, root / method, progress=False)
        out[method] = Path(summary["best_checkpoint"])
    return out


def _image(seed: int, height: int, width: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB with a smooth structure and a strong colour cast (red left, blue right)."""
    rng = np.random.default_rng(seed)
    small = rng.random((4, 4, 3))
    img = cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)
    ramp = np.linspace(0, 1, width)[None, :]
    img[..., 0] = 0.5 * img[..., 0] + 0.5 * (1 - ramp)
    img[..., 2] = 0.5 * img[..., 2] + 0.5 * ramp
    return (np.clip(img, 0, 1) * 80).round().astype(np.uint8)  # dark, like a night frame


def _video(path: Path, n: int, height: int, width: int) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5, (width, height))
    assert writer.isOpened(), "this OpenCV build cannot write MJPG/avi"
    for i in range(n):
        writer.write(cv2.cvtColor(_image(10 + i, height, width), cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def _error(capsys, argv: list[str]) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    return capsys.readouterr().err


# ----------------------------------------------------------------------------- outputs


def test_steps_folder_and_video_write_every_file_at_the_original_size(checkpoints, tmp_path):
    folder = tmp_path / "frames"
    io.write_png(folder / "f10.png", _image(0, 50, 70))
    io.write_png(folder / "f2.png", _image(1, 64, 64))
    (folder / "notes.txt").write_text("not an image: ignored")
    video = _video(tmp_path / "clip.avi", 3, 40, 96)
    out = tmp_path / "out"
    frames = predict(checkpoints["steps"], [folder, video], out, batch_size=2, progress=False)

    # numbers compare as numbers: f2 before f10; video frames <stem>_<index:06d>
    assert [f["name"] for f in frames] == ["f2", "f10", "clip_000000", "clip_000001", "clip_000002"]
    sizes = {"f2": (64, 64), "f10": (50, 70), "clip_000000": (40, 96), "clip_000001": (40, 96),
             "clip_000002": (40, 96)}
    for f in frames:
        h, w = sizes[f["name"]]
        assert (f["height"], f["width"]) == (h, w)
        depth = np.load(out / f"{f['name']}_depth.npy")
        assert depth.dtype == np.float32 and depth.shape == (h, w)
        assert np.all(np.isfinite(depth)) and depth.min() >= 0.1 - 1e-4 and depth.max() <= 100.0 + 1e-3
        assert f["depth_median"] == pytest.approx(float(np.median(depth)))
        colour = io.read_png(out / f"{f['name']}_depth.png")
        assert colour.shape == (h, w, 3) and colour.dtype == np.uint8
        assert io.read_png(out / f"{f['name']}_enhanced.png").shape == (h, w, 3)
        mask = io.read_png(out / f"{f['name']}_mask.png", color=False)
        assert mask.shape == (h, w) and mask.dtype == np.uint8 and mask.max() > 0
        assert set(f["files"]) == {"depth_npy", "depth_png", "enhanced", "mask"}
    assert frames[2]["index"] == 0 and frames[4]["index"] == 2 and frames[4]["source"] == str(video)

    meta = json.loads((out / "metadata.json").read_text())
    assert meta["checkpoint"] == str(checkpoints["steps"]) and meta["method"] == "steps"
    assert meta["scale_note"].startswith("depth is up to an unknown scale")
    assert meta["network_size"] == [NET, NET] and meta["notes"] == []
    assert len(meta["frames"]) == 5
    assert not list(out.glob(".*tmp*")), "no temporary files left behind"


def test_md2_writes_no_enhanced_or_mask_and_says_so(checkpoints, tmp_path, capsys):
    io.write_png(tmp_path / "a.png", _image(0, 48, 80))
    out = tmp_path / "out"
    frames = predict(checkpoints["md2"], [tmp_path / "a.png"], out, progress=False)
    assert sorted(p.name for p in out.iterdir()) == ["a_depth.npy", "a_depth.png", "metadata.json"]
    assert set(frames[0]["files"]) == {"depth_npy", "depth_png"}
    note = [line for line in capsys.readouterr().err.splitlines() if line.startswith("note:")]
    assert len(note) == 1 and "'md2'" in note[0] and "_enhanced.png" in note[0] and "_mask.png" in note[0]
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["method"] == "md2" and meta["notes"] == note


def test_depth_at_network_size_equals_the_predictor_on_the_rgb_frame(checkpoints, tmp_path):
    # catches a BGR/RGB mix-up (the SIE's gray and the nets see a colour cast) and any resize
    rgb = _image(3, NET, NET)
    io.write_png(tmp_path / "x.png", rgb)
    predict(checkpoints["steps"], tmp_path / "x.png", tmp_path / "out", save=("depth_npy", "mask"), progress=False)
    ref = load_predictor(checkpoints["steps"]).predict(torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255)
    got = np.load(tmp_path / "out" / "x_depth.npy")
    assert np.allclose(got, ref["depth"][0, 0].numpy(), rtol=1e-5, atol=1e-5)
    mask = io.read_png(tmp_path / "out" / "x_mask.png", color=False)
    expected = (ref["bridge_mask"][0, 0].clamp(0, 1) * 255).round().to(torch.uint8).numpy()
    assert np.array_equal(mask, expected)
    bgr_ref = load_predictor(checkpoints["steps"]).predict(
        torch.from_numpy(rgb[..., ::-1].copy()).permute(2, 0, 1)[None].float() / 255)
    assert not np.allclose(got, bgr_ref["depth"][0, 0].numpy(), rtol=1e-5, atol=1e-5)


def test_scale_multiplies_depth_and_median_sets_it(checkpoints, tmp_path):
    io.write_png(tmp_path / "a.png", _image(0, 40, 72))
    kw = {"save": ("depth_npy",), "progress": False}
    predict(checkpoints["md2"], [tmp_path / "a.png"], tmp_path / "raw", **kw)
    predict(checkpoints["md2"], [tmp_path / "a.png"], tmp_path / "scaled", scale=2.5, **kw)
    predict(checkpoints["md2"], [tmp_path / "a.png"], tmp_path / "median", median_depth_m=12.0, **kw)
    raw, scaled, med = (np.load(tmp_path / d / "a_depth.npy") for d in ("raw", "scaled", "median"))
    assert np.allclose(scaled, 2.5 * raw, rtol=1e-6)
    assert float(np.median(med)) == pytest.approx(12.0, rel=1e-5)
    assert np.allclose(med / raw, med.flat[0] / raw.flat[0], rtol=1e-5)  # one factor for the frame
    meta = json.loads((tmp_path / "scaled" / "metadata.json").read_text())
    assert meta["scale"] == 2.5 and "scale = 2.5" in meta["scale_note"] and "unknown" not in meta["scale_note"]
    with pytest.raises(ConfigError, match="not both"):
        predict(checkpoints["md2"], [tmp_path / "a.png"], tmp_path / "x", scale=2.0, median_depth_m=5.0)
    with pytest.raises(ConfigError, match=r"predict\.scale"):
        predict(checkpoints["md2"], [tmp_path / "a.png"], tmp_path / "x", scale=-1.0)


def test_other_network_size_keeps_the_original_output_size(checkpoints, tmp_path):
    io.write_png(tmp_path / "a.png", _image(0, 40, 72))
    predict(checkpoints["steps"], [tmp_path / "a.png"], tmp_path / "out", height=64, width=96, progress=False)
    assert np.load(tmp_path / "out" / "a_depth.npy").shape == (40, 72)
    assert io.read_png(tmp_path / "out" / "a_mask.png", color=False).shape == (40, 72)
    meta = json.loads((tmp_path / "out" / "metadata.json").read_text())
    assert meta["network_size"] == [64, 96] and meta["trained_size"] == [NET, NET]


# ----------------------------------------------------------------------------- colour mapping


def test_colorize_depth_fixed_range_known_values():
    cmap = matplotlib.colormaps["magma"]
    depth = np.array([[1.0, 4.0, 2.0, 0.5, 100.0]])
    # inverse depth 1, 0.25, 0.5, 2, 0.01 over [1/4, 1/1]: t = 1, 0, 1/3, clipped 1, clipped 0
    expected = cmap(np.array([[1.0, 0.0, 1 / 3, 1.0, 0.0]]), bytes=True)[..., :3]
    got = colorize_depth(depth, "magma", depth_range=(1.0, 4.0))
    assert got.shape == (1, 5, 3) and got.dtype == np.uint8
    assert np.array_equal(got, expected)
    assert got[0, 0].sum() > got[0, 1].sum()  # near is bright in magma


def test_colorize_depth_per_image_percentiles_and_constant_map():
    depth = 1.0 / np.linspace(0.01, 1.0, 101).reshape(1, 101)  # inverse depth 0.01 .. 1 evenly
    got = colorize_depth(depth, "gray")
    # 5th / 95th percentile of inverse depth: 0.0595 / 0.9505 -> the ends of the map
    assert np.array_equal(got[0, 0], [0, 0, 0]) and np.array_equal(got[0, -1], [255, 255, 255])
    assert 0 < got[0, 50, 0] < 255
    flat = colorize_depth(np.full((2, 3), 7.0), "gray")
    assert np.array_equal(flat, np.full((2, 3, 3), matplotlib.colormaps["gray"](0.5, bytes=True)[0]))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        colorize_depth(np.ones((1, 2, 2)))


# ----------------------------------------------------------------------------- inputs


def test_collect_inputs_sorts_naturally_and_refuses_clashing_names(tmp_path):
    for name in ("f10.png", "f2.png", "f1.jpg"):
        io.write_png(tmp_path / "a" / name, _image(0, 8, 8))
    assert [s.name for s in collect_inputs([tmp_path / "a"])] == ["f1", "f2", "f10"]
    io.write_png(tmp_path / "b" / "f2.png", _image(0, 8, 8))
    with pytest.raises(PredictError, match=r"a/f2\.png and .*b/f2\.png"):
        collect_inputs([tmp_path / "a", tmp_path / "b"])
    with pytest.raises(PredictError, match="no inputs"):
        collect_inputs([])
    (tmp_path / "c.txt").write_text("x")
    with pytest.raises(PredictError, match=r"unsupported input .*c\.txt"):
        collect_inputs([tmp_path / "c.txt"])


# ----------------------------------------------------------------------------- command line


def test_cli_runs_via_main(checkpoints, tmp_path, capsys):
    io.write_png(tmp_path / "a.png", _image(0, 40, 72))
    video = _video(tmp_path / "v.avi", 3, 40, 64)
    out = tmp_path / "out"
    argv = [str(checkpoints["steps"].parent.parent), str(tmp_path / "a.png"), str(video), "--out", str(out),
            "--save", "depth_npy", "mask", "--depth-range", "0.5", "50", "--colormap", "viridis", "--no-progress"]
    assert main(argv) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["a_depth.npy", "a_mask.png", "metadata.json"] + [
        f"v_{i:06d}_{k}" for i in range(3) for k in ("depth.npy", "mask.png")]
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["checkpoint"] == str(checkpoints["steps"])  # the stage folder resolves to best.pt
    assert meta["depth_png"]["range"] == {"near": 0.5, "far": 50.0} and meta["depth_png"]["colormap"] == "viridis"


def test_cli_errors_name_the_file(checkpoints, tmp_path, capsys):
    ckpt = str(checkpoints["md2"])
    io.write_png(tmp_path / "ok.png", _image(0, 8, 8))
    ok = str(tmp_path / "ok.png")
    out = ["--out", str(tmp_path / "out")]

    assert "checkpoint not found: " + str(tmp_path / "nope.pt") in _error(capsys, [str(tmp_path / "nope.pt"), ok, *out])

    torch.save({"encoder.weight": torch.zeros(2)}, tmp_path / "foreign.pt")
    err = _error(capsys, [str(tmp_path / "foreign.pt"), ok, *out])
    assert str(tmp_path / "foreign.pt") in err and "not a nightsteps checkpoint" in err and "'format'" in err

    torch.save({"format": FORMAT, "modules": {}}, tmp_path / "notask.pt")
    err = _error(capsys, [str(tmp_path / "notask.pt"), ok, *out])
    assert str(tmp_path / "notask.pt") in err and "missing key 'task'" in err

    (tmp_path / "bad.png").write_bytes(b"this is not a PNG")
    assert f"unreadable image {tmp_path / 'bad.png'}" in _error(capsys, [ckpt, str(tmp_path / "bad.png"), *out])

    (tmp_path / "empty").mkdir()
    assert f"folder {tmp_path / 'empty'} holds no images" in _error(capsys, [ckpt, str(tmp_path / "empty"), *out])

    (tmp_path / "broken.avi").write_bytes(np.random.default_rng(0).bytes(4096))
    assert f"cannot open video {tmp_path / 'broken.avi'}" in _error(capsys, [ckpt, str(tmp_path / "broken.avi"), *out])

    assert f"input not found: {tmp_path / 'gone.png'}" in _error(capsys, [ckpt, str(tmp_path / "gone.png"), *out])

    err = _error(capsys, [ckpt, ok, *out, "--height", "100"])
    assert "predict.height (--height): 100 must be a multiple of 32" in err
    err = _error(capsys, [ckpt, ok, *out, "--width", "32"])
    assert "predict.width (--width): 32 must be a multiple of 32 (the encoder's stride) and at least 64" in err

    assert "not a matplotlib colour map" in _error(capsys, [ckpt, ok, *out, "--colormap", "nocmap"])
    assert not (tmp_path / "out").exists(), "nothing is written when the inputs or options are wrong"


def test_cli_precision_bf16(checkpoints, tmp_path, capsys, monkeypatch):
    from stages.depth import fused_inference

    io.write_png(tmp_path / "a.png", _image(0, 40, 72))
    argv = [str(checkpoints["md2"]), str(tmp_path / "a.png"), "--save", "depth_npy", "--no-progress"]
    if fused_inference.bf16_supported():
        assert main([*argv, "--out", str(tmp_path / "fp32")]) == 0
        assert main([*argv, "--out", str(tmp_path / "bf16"), "--precision", "bf16"]) == 0
        d32, d16 = (np.load(tmp_path / k / "a_depth.npy") for k in ("fp32", "bf16"))
        assert d16.shape == d32.shape and np.allclose(d16, d32, rtol=0.05)
    monkeypatch.setattr(fused_inference, "bf16_supported", lambda: False)
    err = _error(capsys, [*argv, "--out", str(tmp_path / "no"), "--precision", "bf16"])
    assert "--precision bf16" in err and "no native bfloat16" in err
    assert not (tmp_path / "no").exists()

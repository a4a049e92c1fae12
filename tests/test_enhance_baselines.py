import numpy as np
import pytest
from skimage.metrics import peak_signal_noise_ratio

from fixtures_tiny import make_tiny_dataset
from stages import io
from stages.dag.baselines import METHODS, BaselinesConfig, enhance_image, mh_keep_share, run
from stages.config import ConfigError, build
from stages.datasets.schema import DatasetReader
from stages.imaging import exposure_shares, luminance


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_tiny_dataset(tmp_path_factory.mktemp("ds") / "tiny")


def test_enhance_image_every_method(tiny):
    rgb = DatasetReader(tiny).rgb("night_000", "000000")
    cfg = BaselinesConfig()
    for m in METHODS:
        out = enhance_image(rgb, m, cfg)
        assert out.shape == rgb.shape and out.dtype == np.uint8, m
    assert np.array_equal(enhance_image(rgb, "none", cfg), rgb)
    with pytest.raises(ValueError, match="unknown method 'gamma'"):
        enhance_image(rgb, "gamma", cfg)


def test_mh_keep_share_known_value():
    img = np.zeros((2, 2, 3), np.uint8)
    img[0, 0] = 20
    img[0, 1] = 100
    img[1, 0] = 201
    assert mh_keep_share(img, 20, 200) == pytest.approx(0.5)


def test_run_writes_statistics(tiny, tmp_path):
    cfg = build(BaselinesConfig, {"max_images": 2, "figure_frames": 1}, "baselines")
    out = run(cfg, tiny, tmp_path / "b", headline_path=tmp_path / "metrics" / "enhancement_tiny.json")
    data = io.read_json(tmp_path / "b" / "enhancement.json")
    # the small git-tracked file dvc exp show compares: four statistics per enhancer, rounded
    head = io.read_json(tmp_path / "metrics" / "enhancement_tiny.json")["night_test"]
    assert list(head) == list(METHODS)
    assert head["clahe"] == {k: round(data["methods"]["clahe"][k], 4) for k in ("psnr", "ssim", "dark_lift", "under")}
    assert data["n_images"] == 2 and data["day_reference"] is True
    assert list(data["methods"]) == list(METHODS)
    assert data["config"]["max_images"] == 2
    assert out["methods"] == data["methods"]
    reader = DatasetReader(tiny)
    frames = reader.split("night_test")[:2]
    psnr = np.mean([peak_signal_noise_ratio(reader.day_rgb(*f), reader.rgb(*f), data_range=255) for f in frames])
    none = data["methods"]["none"]
    assert none["psnr"] == pytest.approx(psnr)
    shares = [exposure_shares(reader.rgb(*f)) for f in frames]
    assert none["under"] == pytest.approx(np.mean([s["under"] for s in shares]))
    assert none["over"] == pytest.approx(np.mean([s["over"] for s in shares]))
    # on this dark scene CLAHE lifts the under-exposed pixels and gets closer to the day view
    assert data["methods"]["clahe"]["under"] < none["under"]
    assert data["methods"]["clahe"]["psnr"] > none["psnr"]
    assert 0 < data["methods"]["clahe"]["ssim"] <= 1
    md = (tmp_path / "b" / "enhancement.md").read_text()
    assert "| nlm+clahe |" in md and f"| none | {none['psnr']:.3f} |" in md
    png = io.read_png(tmp_path / "b" / "enhancement.png")
    assert png.shape[0] > 50 and png.shape[1] > 50


def test_run_without_day_reference(tmp_path):
    root = make_tiny_dataset(tmp_path / "t")
    meta = io.read_json(root / "sequences" / "night_000" / "meta.json")
    meta["layers"] = [layer for layer in meta["layers"] if layer != "day_rgb"]
    io.write_json(root / "sequences" / "night_000" / "meta.json", meta)
    cfg = build(BaselinesConfig, {"methods": ["none", "clahe"], "max_images": 1, "figure_frames": 0}, "baselines")
    out = run(cfg, root, tmp_path / "b", headline_path=tmp_path / "head.json")
    assert out["day_reference"] is False
    assert "psnr" not in io.read_json(tmp_path / "head.json")["night_test"]["clahe"]  # not measured: left out
    assert "has no day_rgb layer for sequences ['night_000']" in out["message"]
    assert out["methods"]["clahe"]["psnr"] is None and out["methods"]["clahe"]["under"] is not None
    assert "| clahe | - | - |" in (tmp_path / "b" / "enhancement.md").read_text()
    assert not (tmp_path / "b" / "enhancement.png").exists()


def test_config_validation():
    with pytest.raises(ConfigError, match=r"baselines.methods: \['he', 'retinex'\]"):
        build(BaselinesConfig, {"methods": ["he", "retinex"]}, "baselines")
    with pytest.raises(ConfigError, match=r"mh_low \(210.0\) must not exceed mh_high"):
        build(BaselinesConfig, {"mh_low": 210}, "baselines")
    with pytest.raises(ConfigError, match="under_max"):
        build(BaselinesConfig, {"under_max": 0.95}, "baselines")
    with pytest.raises(ConfigError, match="baselines.clahe_clip_limit"):
        build(BaselinesConfig, {"clahe_clip_limit": 0}, "baselines")


def _sie_checkpoint(path, offset: float):
    """A pretrain_sie-style checkpoint whose SIE starts at illumination ~ input + ``offset``."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_methods_config import tiny_cfg

    from stages.enhance.sie import SIE
    from stages.methods.train_stage_config import task_hparams
    from stages.training import save_checkpoint
    from stages.training.checkpoint import FORMAT

    cfg = tiny_cfg(method="sie", sie={"init_offset": offset})
    save_checkpoint(path, {"format": FORMAT, "kind": "best", "modules": {"sie": SIE(cfg.sie).state_dict()},
                           "task": task_hparams(cfg), "config": {}})
    return path


def test_dark_lift_known_value():
    from stages.dag.baselines import dark_lift

    rgb = np.full((2, 2, 3), 200, np.uint8)
    rgb[0, 0] = 5  # the one under-exposed pixel (luma 5/255 < 0.05)
    out = rgb.copy()
    out[0, 0] = 20
    assert dark_lift(luminance(rgb), out, 0.05) == pytest.approx(4.0)
    assert dark_lift(luminance(np.full((2, 2, 3), 200, np.uint8)), rgb, 0.05) is None


def test_sie_row_and_its_figures(tiny, tmp_path):
    from stages.dag.baselines import SIE_ROW, SIEEnhancer
    from stages.training import CheckpointError

    ckpt = _sie_checkpoint(tmp_path / "sie.pt", offset=0.12)
    c = build(BaselinesConfig, {"max_images": 2, "figure_frames": 1, "methods": ["none", "clahe"]}, "baselines")
    out = run(c, tiny, tmp_path / "b", sie_checkpoint=ckpt)
    rows = io.read_json(tmp_path / "b" / "enhancement.json")["methods"]
    assert list(rows) == ["none", "clahe", SIE_ROW] and out["methods"] == rows
    sie = rows[SIE_ROW]
    # x <= 1 everywhere, so I / x never darkens: the dark regions get brighter, fewer pixels stay under-exposed
    assert sie["dark_lift"] > 1.0 and sie["under"] < rows["none"]["under"]
    assert 0 < sie["input_mean"] < sie["illumination_mean"] <= 1 and 0 < sie["ssim"] <= 1
    assert rows["none"]["dark_lift"] == pytest.approx(1.0)
    for name in ("sie.png", "illumination.png"):
        assert io.read_png(tmp_path / "b" / name).shape[0] > 50, name
    assert "| sie |" in (tmp_path / "b" / "enhancement.md").read_text()

    reader = DatasetReader(tiny)
    enhanced, x = SIEEnhancer(ckpt)(reader.rgb(*reader.split("night_test")[0]))
    assert enhanced.dtype == np.uint8 and x.shape == enhanced.shape[:2] and 1e-4 <= x.min() and x.max() <= 1

    # without the checkpoint: no SIE row and no SIE figures
    run(c, tiny, tmp_path / "plain")
    assert SIE_ROW not in io.read_json(tmp_path / "plain" / "enhancement.json")["methods"]
    assert not (tmp_path / "plain" / "sie.png").exists()
    with pytest.raises(CheckpointError, match="missing.pt"):
        run(c, tiny, tmp_path / "c", sie_checkpoint=tmp_path / "missing.pt")


def test_one_sie_row_per_seed_and_their_mean(tiny, tmp_path):
    # the DAG's form: a {seed} template and the seeds of params.yaml; the SIEs differ (offsets
    # 0.12 and 0.3), so the rows differ and the mean row lies between them
    from stages.dag.baselines import SIE_ROW

    for seed, offset in ((7, 0.12), (3, 0.3)):
        _sie_checkpoint(tmp_path / f"seed{seed}" / "best.pt", offset=offset)
    (tmp_path / "params.yaml").write_text("seeds: [7, 3]\n")
    c = build(BaselinesConfig, {"max_images": 2, "figure_frames": 1, "methods": ["none"]}, "baselines")
    template = str(tmp_path / "seed{seed}" / "best.pt")
    out = run(c, tiny, tmp_path / "b", sie_checkpoint=template, params_path=tmp_path / "params.yaml")
    rows = out["methods"]
    assert list(rows) == ["none", SIE_ROW, "sie seed 7", "sie seed 3"]
    one = run(c, tiny, tmp_path / "one", sie_checkpoint=tmp_path / "seed7" / "best.pt")["methods"][SIE_ROW]
    assert rows["sie seed 7"] == one  # a seed's row is that SIE scored alone
    for key in ("psnr", "dark_lift", "illumination_mean"):
        assert rows[SIE_ROW][key] == pytest.approx((rows["sie seed 7"][key] + rows["sie seed 3"][key]) / 2), key
    assert rows["sie seed 3"]["illumination_mean"] > rows["sie seed 7"]["illumination_mean"]
    assert "| sie seed 3 |" in (tmp_path / "b" / "enhancement.md").read_text()
    assert (tmp_path / "b" / "sie.png").exists()
    (tmp_path / "params.yaml").write_text("seeds: [3]\n")  # one seed: its SIE is row sie
    single = run(c, tiny, tmp_path / "d", sie_checkpoint=template, params_path=tmp_path / "params.yaml")["methods"]
    assert list(single) == ["none", SIE_ROW] and single[SIE_ROW] == rows["sie seed 3"]
    with pytest.raises(ConfigError, match=r"names \{seed\} but no params_path"):
        run(c, tiny, tmp_path / "c", sie_checkpoint=template)

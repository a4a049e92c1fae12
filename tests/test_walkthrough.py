"""notebooks/walkthrough.ipynb (committed clean; runs end to end on a smoke dataset) and its
helpers in stages/apps/walkthrough.py (known values, shapes, errors)."""
from __future__ import annotations

import ast
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from stages.apps import walkthrough as wt
from stages.datasets import realism, schema
from stages.depth.losses import ROBUST_L1_EPS2
from fixtures_tiny import make_tiny_dataset
from test_methods_config import batch as tiny_batch
from test_methods_config import tiny_cfg

NOTEBOOK = Path(__file__).resolve().parent.parent / "notebooks" / "walkthrough.ipynb"
FIGURES = ("1_triplet.png", "1_day_vs_night.png", "2_photometric_error.png", "3_classical.png",
           "4_sie_stages.png", "4_enhanced.png", "4_bridge.png", "4_masks.png", "5_step_mask.png",
           "6_prediction.png")
# the floor of the photometric error of identical images: 0.15 * sqrt(0 + 1e-6)
PE_FLOOR = 0.15 * ROBUST_L1_EPS2 ** 0.5


# ----------------------------------------------------------------------------- the notebook


def _cells():
    return json.loads(NOTEBOOK.read_text())["cells"]


def test_committed_notebook_has_no_outputs_and_no_execution_counts():
    code = [c for c in _cells() if c["cell_type"] == "code"]
    assert code, "the walkthrough has no code cells"
    for i, cell in enumerate(code):
        assert cell.get("outputs") == [], f"code cell {i} has outputs: strip them before committing"
        assert cell.get("execution_count") is None, f"code cell {i} has an execution count"


def test_parameters_cell_holds_the_documented_plain_values():
    tagged = [c for c in _cells() if "parameters" in c.get("metadata", {}).get("tags", [])]
    assert len(tagged) == 1, "exactly one cell must be tagged 'parameters' (papermill)"
    values = {}
    for node in ast.parse("".join(tagged[0]["source"])).body:
        assert isinstance(node, ast.Assign), "the parameters cell holds assignments only"
        values[node.targets[0].id] = ast.literal_eval(node.value)  # plain values, nothing derived
    assert values["data_dir"] == "data/synthnight"
    assert values["workdir"] == "artifacts/walkthrough"
    assert values["train_steps"] == 30
    assert values["render_if_missing"] is True


def _text_outputs(nb: dict) -> str:
    parts = []
    for cell in nb["cells"]:
        for out in cell.get("outputs", []):
            if out["output_type"] == "stream":
                parts.append("".join(out["text"]))
            for key in ("text/plain", "text/markdown"):
                if key in out.get("data", {}):
                    parts.append("".join(out["data"][key]))
    return "\n".join(parts)


@pytest.mark.slow
def test_walkthrough_runs_top_to_bottom_on_a_rendered_smoke_dataset(tmp_path):
    papermill = pytest.importorskip("papermill")
    work = tmp_path / "work"
    out_path = tmp_path / "walkthrough.out.ipynb"
    papermill.execute_notebook(
        str(NOTEBOOK), str(out_path), cwd=str(tmp_path), kernel_name="python3", progress_bar=False,
        parameters={"data_dir": str(tmp_path / "no_dataset_here"), "workdir": str(work), "train_steps": 3,
                    "artifacts_dir": str(tmp_path / "artifacts"), "params_path": str(tmp_path / "params.yaml")})
    nb = json.loads(out_path.read_text())
    assert not [o for c in nb["cells"] for o in c.get("outputs", []) if o["output_type"] == "error"]
    # the smoke dataset was rendered into the work folder, every figure written
    assert (work / "synthnight" / "dataset.json").is_file()
    for name in FIGURES:
        assert (work / "figures" / name).is_file(), f"figure {name} was not written"
    assert (work / "steps_one_step" / "checkpoints" / "last.pt").is_file()
    text = _text_outputs(nb)
    for name in ("photometric", "smoothness", "gan_g", "sie_loss", "L_SIE", "L_Gen", "bridge_mask_mean"):
        assert name in text, f"loss '{name}' is not printed"
    assert "optimised for 3 steps" in text
    assert "run `make repro` first" in text  # no trained model under the (empty) artifacts_dir
    # the generator loss recomposed from its printed parts equals the task's G
    g, recomposed = map(float, re.search(r"G = (\S+) \(recomposed from the parts: (\S+)\)", text).groups())
    assert g == pytest.approx(recomposed, rel=1e-3)
    # the SIE receives the depth losses' gradient (joint), the frozen day prior none
    grads = next(c for c in nb["cells"] if "step[\"G\"].backward()" in "".join(c["source"]))
    result = next(o for o in grads["outputs"] if "text/plain" in o.get("data", {}))
    shown = ast.literal_eval("".join(result["data"]["text/plain"]))
    assert shown["sie"] > 0 and shown["depth"] > 0 and shown["day_prior"] == 0.0


# ----------------------------------------------------------------------------- paths, data


def test_resolve_keeps_absolute_and_anchors_relative_paths(tmp_path):
    assert wt.resolve(tmp_path / "a") == tmp_path / "a"
    assert wt.resolve("data/x", root=tmp_path) == tmp_path / "data" / "x"
    assert wt.resolve("data/x") == wt.REPO_ROOT / "data" / "x"
    assert (wt.REPO_ROOT / "stages" / "apps" / "walkthrough.py").is_file()


def test_ensure_dataset_uses_an_existing_dataset_and_refuses_a_missing_one(tmp_path):
    root = make_tiny_dataset(tmp_path / "tiny")
    assert wt.ensure_dataset(root, tmp_path / "work", render_if_missing=False) == root
    with pytest.raises(FileNotFoundError, match=r"no dataset at .*nothing.*dvc repro generate"):
        wt.ensure_dataset(tmp_path / "nothing", tmp_path / "work", render_if_missing=False)
    assert not (tmp_path / "work").exists()


@pytest.mark.parametrize("size, expected", [((48, 160), (64, 160)), ((96, 320), (96, 320)),
                                            ((100, 50), (96, 64)), ((384, 768), (384, 768)), ((1, 1), (64, 64))])
def test_network_size_rounds_to_multiples_of_32(size, expected):
    assert wt.network_size(*size) == expected


def test_network_size_rejects_empty_images():
    with pytest.raises(ValueError, match="positive, got 0x10"):
        wt.network_size(0, 10)


def test_most_exposed_picks_the_frame_with_most_unexpected_pixels(tmp_path):
    root = make_tiny_dataset(tmp_path / "tiny", n_frames=4)
    reader = schema.DatasetReader(root)
    entries = reader.split("night_train")
    shares = [float((reader.regions(*e) != 0).mean()) for e in entries]
    assert wt.most_exposed(reader, entries) == int(np.argmax(shares))
    with pytest.raises(ValueError, match="no entries"):
        wt.most_exposed(reader, [])


def test_frame_regions_fall_back_to_intensity_and_labels_resize_by_nearest(tmp_path):
    root = make_tiny_dataset(tmp_path / "tiny", night_regions=False)
    reader = schema.DatasetReader(root)
    from stages.imaging import regions_from_intensity

    labels = wt.frame_regions(reader, "night_000", "000000")
    assert np.array_equal(labels, regions_from_intensity(reader.rgb("night_000", "000000")))
    regions, moving = wt.frame_labels(reader, "night_000", "000000", (48, 64))
    assert regions.shape == (48, 64) and moving is None  # the tiny dataset has no moving layer
    assert set(np.unique(regions)) <= set(np.unique(labels))  # nearest: no new label values
    assert np.array_equal(regions[::2, ::2], labels)


def test_sequence_look_reads_the_synthnight_look_or_the_dataset_name(tmp_path):
    root = make_tiny_dataset(tmp_path / "tiny", name="robotcar")
    assert wt.sequence_look(schema.DatasetReader(root), "night_000") == "robotcar"
    other = make_tiny_dataset(tmp_path / "other", name="tiny")
    assert wt.sequence_look(schema.DatasetReader(other), "night_000") is None


# ----------------------------------------------------------------------------- geometry


def _plane_triplet(shift_px: float, depth_m: float = 10.0, h: int = 16, w: int = 24):
    """A fronto-parallel plane at depth_m; frame 2 (the source) is the target moved so that
    the GT warp samples it ``shift_px`` pixels to the right."""
    f = 20.0
    K = torch.tensor([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    g = torch.Generator().manual_seed(0)
    base = torch.rand(1, 3, h, w + 4, generator=g)
    target = base[..., 1:1 + w]
    source = base[..., 0:w]  # source(u + 1) = target(u)
    color = torch.stack([target, target, source], dim=1)  # (1, 3, 3, H, W)
    pose = torch.eye(4).repeat(1, 3, 1, 1)
    pose[0, 2, 0, 3] = shift_px * depth_m / f  # u_s = u + f * tx / Z
    depth = torch.full((1, 1, h, w), depth_m)
    return color, depth, pose, K[None]


def test_gt_warp_with_the_true_motion_reproduces_the_target():
    color, depth, pose, K = _plane_triplet(1.0)
    warped, valid, error = wt.gt_warp(color, depth, pose, K, source=2)
    assert warped.shape == (1, 3, 16, 24) and valid.shape == error.shape == (1, 1, 16, 24)
    assert torch.allclose(warped[..., :-1], color[:, 0, ..., :-1], atol=1e-5)
    assert valid[..., :-1].all() and not valid[..., -1].any()  # the last column samples outside
    # bilinear sampling at exact pixel centres leaves float rounding only: the error's floor
    assert torch.allclose(error[..., :-2], torch.full_like(error[..., :-2], PE_FLOOR), atol=1e-4)
    assert float(error[..., :-2].max()) < 2 * PE_FLOOR


def test_gt_warp_fills_unknown_depth_with_far_m():
    color, depth, pose, K = _plane_triplet(1.0)
    known, _, _ = wt.gt_warp(color, depth, pose, K, source=2)
    unknown, _, _ = wt.gt_warp(color, torch.zeros_like(depth), pose, K, source=2, far_m=10.0)
    assert torch.equal(known, unknown)


def test_gt_warp_errors_name_the_problem():
    color, depth, pose, K = _plane_triplet(1.0)
    with pytest.raises(ValueError, match="source must index a non-target frame in 1..2, got 0"):
        wt.gt_warp(color, depth, pose, K, source=0)
    with pytest.raises(ValueError, match=r"depth must be \(B, 1, H, W\)"):
        wt.gt_warp(color, depth[..., :8], pose, K, source=1)
    with pytest.raises(ValueError, match=r"color must be \(B, F, 3, H, W\)"):
        wt.gt_warp(color[:, 0], depth, pose, K, source=1)
    with pytest.raises(KeyError, match="needs with_gt=True"):
        wt.warp_item({"color": color[0], "K": K})


def test_warp_item_unpacks_a_dataset_item():
    color, depth, pose, K = _plane_triplet(1.0)
    item = {"color": color[0], "depth_gt": depth[0], "pose_gt": pose[0], "K": K.expand(4, 3, 3)}
    direct = wt.gt_warp(color, depth, pose, K, source=2)
    for a, b in zip(wt.warp_item(item), direct):
        assert torch.equal(a, b)


def test_mean_by_region_known_values():
    values = np.arange(16, dtype=np.float64).reshape(4, 4)
    regions = np.array([[1, 1, 0, 0],
                        [0, 0, 0, 0],
                        [0, 0, 0, 2],
                        [0, 0, 0, 0]])
    moving = np.zeros((4, 4), bool)
    moving[3, 0] = True
    valid = np.ones((4, 4), bool)
    valid[0, 3] = False
    out = wt.mean_by_region(values, regions, valid, moving, halo_px=1)
    assert list(out) == list(wt.REGION_ROWS)
    assert out["under"] == pytest.approx((2 / 15, 0.5))  # pixels 0, 1
    assert out["over"] == pytest.approx((1 / 15, 11.0))
    # the 3x3 ring around pixel 11 (row 2, col 3): 6, 7, 10, 14, 15
    assert out["over halo"] == pytest.approx((5 / 15, np.mean([6, 7, 10, 14, 15])))
    assert out["moving"] == pytest.approx((1 / 15, 12.0))
    normal = [2, 4, 5, 6, 7, 8, 9, 10, 13, 14, 15]  # label 0, valid, not moving
    assert out["normal"] == pytest.approx((len(normal) / 15, np.mean(normal)))
    # tensors (1, 1, H, W) accepted; no moving layer: no row, nothing excluded; empty row: nan
    t = wt.mean_by_region(torch.tensor(values)[None, None], torch.tensor(regions), halo_px=0)
    assert "moving" not in t and t["over halo"][0] == 0.0 and np.isnan(t["over halo"][1])
    with pytest.raises(ValueError, match=r"regions \(2, 2\) and values \(4, 4\) differ"):
        wt.mean_by_region(values, regions[:2, :2])


def test_realism_rows_compare_with_the_real_ranges():
    flat = np.full((16, 16, 3), 128, np.uint8)  # median 128/255 ~ 0.502, no noise
    rows = wt.realism_rows(flat, "nuscenes")
    assert [r[0] for r in rows] == list(realism.STATS)
    by_name = {r[0]: r for r in rows}
    assert by_name["median"][1] == f"{128 / 255:.4f}" and by_name["median"][4] == "NO"  # real: 0.039..0.118
    assert by_name["noise"][1] == "0.0000"
    lo, hi = realism.REAL_NIGHT_REFERENCE["nuscenes"]["median"]
    assert by_name["median"][2] == f"{lo:.4f}..{hi:.4f}"
    assert all(r[2:] == ["-", "-", "-"] for r in wt.realism_rows(flat, None))


# ----------------------------------------------------------------------------- SIE


def test_fit_sie_lowers_the_self_supervised_loss():
    from stages.enhance.sie import SIE

    torch.manual_seed(0)
    gray = torch.rand(1, 1, 16, 24) * 0.2
    sie = SIE()
    history = wt.fit_sie(sie, gray, 8, lr=1e-2)
    assert len(history) == 8 and set(history[0]) == {"loss", "fidelity", "smooth"}
    assert history[-1]["loss"] < history[0]["loss"]
    assert wt.fit_sie(sie, gray, 0) == []
    with pytest.raises(ValueError, match="steps must be >= 0, got -1"):
        wt.fit_sie(sie, gray, -1)


def test_profile_sie_config_is_the_pipelines_pretrain_sie_config(tmp_path):
    import yaml

    from stages.config import ConfigError, read_params
    from stages.tooling.pipeline import load_stage_config

    # no params file: the default profile's SIE (three-channel Phi_E), not the release's SIEConfig()
    fallback = wt.profile_sie_config(tmp_path / "missing.yaml")
    assert fallback == load_stage_config("pretrain_sie", wt.DEFAULT_PROFILE).sie
    assert fallback.illumination_channels == 3 and fallback.lr == 1e-3
    # a params file: its train_common.sie merged with pretrain_sie.sie
    params = read_params(wt.DEFAULT_PROFILE)
    params["train_common"]["sie"]["illumination_channels"] = 1
    params["pretrain_sie"]["sie"] = {"lr": 0.004}
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(params))
    cfg = wt.profile_sie_config(path)
    assert (cfg.illumination_channels, cfg.lr) == (1, 0.004)
    params["train_common"]["sie"]["stages"] = 0
    path.write_text(yaml.safe_dump(params))
    with pytest.raises(ConfigError, match="stages"):
        wt.profile_sie_config(path)


def test_load_pretrained_sie_returns_the_saved_weights_or_none(tmp_path):
    from stages.enhance.sie import SIE
    from stages.methods.train_stage_config import task_hparams
    from stages.training import CheckpointError, save_checkpoint
    from stages.training.checkpoint import FORMAT

    assert wt.load_pretrained_sie(tmp_path / "missing.pt") is None
    cfg = tiny_cfg(method="sie", sie={"calibration_channels": 4})
    torch.manual_seed(3)
    sie = SIE(cfg.sie)
    path = save_checkpoint(tmp_path / "best.pt", {"format": FORMAT, "step": 1, "modules": {"sie": sie.state_dict()},
                                                  "task": task_hparams(cfg)})
    loaded, loaded_cfg = wt.load_pretrained_sie(path)
    assert not loaded.training and loaded_cfg == cfg.sie
    for (name, a), b in zip(sie.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), name
    save_checkpoint(tmp_path / "foreign.pt", {"format": FORMAT, "modules": {}})
    with pytest.raises(CheckpointError, match="foreign.pt"):
        wt.load_pretrained_sie(tmp_path / "foreign.pt")


# ----------------------------------------------------------------------------- one step


def _tiny_steps_task():
    from stages.depth.nets import DepthNet
    from stages.methods.depth.steps import STEPSTask

    torch.manual_seed(5)
    cfg = tiny_cfg(method="steps", mask="muc", sie_init="scratch")
    return STEPSTask(cfg, day_prior=DepthNet(18, 0.125, 2)), cfg


def test_ready_for_manual_step_sets_what_the_engine_sets():
    task, _ = _tiny_steps_task()
    assert wt.ready_for_manual_step(task) is task
    assert set(task.nets) == set(task.modules())
    for name, module in task.modules().items():
        frozen = name in task.frozen_modules()
        assert module.training is not frozen, name
        assert all(p.requires_grad is not frozen for p in module.parameters()), name


def test_loss_breakdown_known_values():
    out = {"photometric": torch.tensor(0.1), "smoothness": 0.01, "gan_g": 0.5, "sie_loss": 2.0, "G": 0.0}
    rows, total = wt.loss_breakdown(out, gan_weight=4e-4, sie_weight=0.15)
    assert total == pytest.approx(0.1 + 0.01 + 4e-4 * 0.5 + 0.15 * 2.0)
    assert [r[0] for r in rows] == ["photometric", "smoothness", "gan_g", "sie_loss"]
    assert rows[3][3:] == ["0.15", "0.3"]
    rows, total = wt.loss_breakdown({"photometric": 0.2, "smoothness": 0.0}, 4e-4, 0.15)  # separate, no GAN
    assert len(rows) == 2 and total == pytest.approx(0.2)


def test_loss_breakdown_recomposes_the_steps_generator_loss():
    task, cfg = _tiny_steps_task()
    out = wt.ready_for_manual_step(task).training_step(tiny_batch(2, dark=0.3), 0)
    _, total = wt.loss_breakdown(out, cfg.loss.gan_weight, cfg.loss.sie_weight)
    assert total == pytest.approx(float(out["G"].detach()), rel=1e-5)


# ----------------------------------------------------------------------------- figures


@pytest.mark.parametrize("shape, expected", [((3, 5, 7), (5, 7, 3)), ((1, 3, 5, 7), (5, 7, 3)),
                                             ((1, 1, 5, 7), (5, 7)), ((1, 5, 7), (5, 7)), ((5, 7), (5, 7)),
                                             ((5, 7, 3), (5, 7, 3))])
def test_to_image_shapes(shape, expected):
    assert wt.to_image(torch.rand(shape)).shape == expected


def test_to_image_rejects_what_cannot_be_shown():
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        wt.to_image(np.zeros(4))


def test_figures_are_written_and_empty_input_is_refused(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = wt.panel_figure([("rgb", torch.rand(3, 8, 12), {}), ("map", torch.rand(1, 8, 12), {"cmap": "gray", "colorbar": True}),
                           ("labels", np.zeros((8, 12), np.uint8), {"vmin": 0, "vmax": 2})],
                          tmp_path / "f" / "panels.png", ncols=2, title="t")
    assert (tmp_path / "f" / "panels.png").read_bytes()[:4] == b"\x89PNG"
    assert len(fig.axes) == 5  # 4 grid cells (one unused) + 1 colour bar
    x = torch.rand(1, 1, 8, 12) + 0.5
    fig2 = wt.bridge_figure(x, torch.ones_like(x), 0.6, 1.2, tmp_path / "bridge.png")
    assert (tmp_path / "bridge.png").is_file()
    plt.close(fig)
    plt.close(fig2)
    with pytest.raises(ValueError, match="no panels"):
        wt.panel_figure([])
    with pytest.raises(ValueError, match="x has 96 pixels but the mask 4"):
        wt.bridge_figure(x, torch.ones(2, 2), 0.6, 1.2)


def test_the_notebook_finds_the_dags_checkpoints_through_the_pipelines_paths():
    """The SIE and day prior it loads after `make repro` are named by stages.tooling.pipeline,
    the same helpers dvc.yaml's layout is tested against: a hand-built path went stale once
    (the SIE moved to pretrain_sie/seed<seed>/) and the notebook silently trained a fresh SIE."""
    nb = json.loads(NOTEBOOK.read_text())
    code = "\n".join(c["source"] if isinstance(c["source"], str) else "".join(c["source"])
                     for c in nb["cells"] if c["cell_type"] == "code")
    assert "sie_checkpoint(1024, artifacts_dir)" in code and "day_checkpoint(1024, artifacts_dir)" in code
    assert '"pretrain_sie" /' not in code and '"train_day" /' not in code

"""TrainStageConfig validation, and the helpers the other tests/test_methods_*.py files and
tests/test_train_stage.py import from here: a tiny stage config and hand-made triplet
batches (textured frames, shifted sources, day frames)."""
from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from stages.config import ConfigError, build, deep_merge
from stages.datasets.schema import scale_intrinsics
from stages.methods.train_stage_config import TrainStageConfig, config_from_hparams, task_hparams

H, W = 64, 64

TINY: dict[str, Any] = {
    "init": "scratch",
    "model": {"encoder_layers": 18, "encoder_width": 0.125, "pose_layers": 18, "pose_width": 0.125,
              "num_scales": 2, "disc_width": 0.125, "pool_size": 4},
    "data": {"height": H, "width": W, "max_val_images": 2},
    "denoiser": {"width": 4, "num_blocks": 1},
    "engine": {"max_steps": 2, "batch_size": 2, "log_every": 1, "ckpt_every": 1, "device": "cpu", "seed": 3},
}


def tiny_cfg(**overrides: Any) -> TrainStageConfig:
    """A TrainStageConfig with tiny nets on 64x64 frames, updated by ``overrides`` (nested
    mappings merge)."""
    return build(TrainStageConfig, deep_merge(TINY, overrides), "test")


def tiny_K(num_scales: int = 2, height: int = H, width: int = W) -> torch.Tensor:
    """(S, 3, 3) intrinsics per scale for a (height, width) image."""
    K = np.array([[0.6 * width, 0, (width - 1) / 2], [0, 0.6 * width, (height - 1) / 2], [0, 0, 1.0]])
    return torch.tensor(np.stack([scale_intrinsics(K, 0.5**s, 0.5**s) for s in range(num_scales)]),
                        dtype=torch.float32)


def textured(seed: int, height: int = H, width: int = W, dark: float = 1.0) -> torch.Tensor:
    """(3, height + 8, width + 8) smooth random texture in [0, 1] (a margin for shifting)."""
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(3, (height + 8) // 4, (width + 8) // 4, generator=g)
    img = torch.nn.functional.interpolate(base[None], size=(height + 8, width + 8), mode="bilinear",
                                          align_corners=False)[0]
    return (img * dark).clamp(0, 1)


def sample(index: int, frame_ids=(0, -1, 1), dark: float = 1.0, with_day: bool = True,
           with_gt: bool = False) -> dict:
    """One dataset sample in the triplet dataset's layout: frame i = the texture shifted by
    i pixels to the right (a camera panning left)."""
    big = textured(index, dark=dark)
    frames = torch.stack([big[:, 4:4 + H, 4 + i:4 + i + W] for i in frame_ids])
    weights = torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
    out = {"color": frames, "gray": (frames * weights).sum(1, keepdim=True), "K": tiny_K(),
           "seq": "s", "frame": f"{index:06d}"}
    if with_day:
        out["day_color"] = textured(1000 + index)[:, 4:4 + H, 4:4 + W]
    if with_gt:
        v = torch.arange(H, dtype=torch.float32).view(H, 1).expand(H, W)
        out["depth_gt"] = (60.0 / (v + 2.0)).view(1, H, W).contiguous()
    return out


def batch(size: int = 2, **kwargs: Any) -> dict:
    """A collated batch of :func:`sample` items."""
    items = [sample(i, **kwargs) for i in range(size)]
    out: dict = {}
    for key in items[0]:
        vals = [it[key] for it in items]
        out[key] = torch.stack(vals) if isinstance(vals[0], torch.Tensor) else vals
    return out


class TinyTriplets(Dataset):
    """``n`` samples of :func:`sample` (a stand-in for the triplet dataset)."""

    def __init__(self, n: int = 4, **kwargs: Any):
        self.n, self.kwargs = n, kwargs
        self.name, self.split = "tiny", "train"

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        return sample(i, **self.kwargs)


# ----------------------------------------------------------------------------- tests


def test_defaults_are_the_release_values():
    cfg = build(TrainStageConfig, {}, "train")
    assert cfg.loss.ssim_alpha == 0.85 and cfg.loss.smoothness == 1e-3 and cfg.loss.gan_weight == 4e-4
    assert cfg.loss.sie_weight == 0.15
    assert (cfg.loss.mask_a, cfg.loss.mask_b, cfg.loss.mask_p, cfg.loss.mask_q) == (0.1, 0.9, 5.0, 5.0)
    assert cfg.loss.static_quantile == 0.2 and cfg.loss.static_momentum == 0.98
    assert cfg.sie.weight_decay == 3e-4 and cfg.model.pool_size == 50
    assert cfg.data.frame_ids == (0, -1, 1)


@pytest.mark.parametrize("mapping, key", [
    ({"method": "rnw", "mask": "muc"}, "test.mask"),
    ({"method": "md2", "joint": False}, "test.joint"),
    ({"method": "steps", "joint": False, "sie_init": "scratch"}, "test.joint"),
    ({"method": "sie", "input_enhancement": "he"}, "test.input_enhancement"),
    ({"data": {"height": 100}}, "test.data.height"),
    ({"data": {"frame_ids": [-1, 0, 1]}}, "test.data.frame_ids"),
    ({"model": {"encoder_layers": 20}}, "test.model.encoder_layers"),
    ({"loss": {"mh_low": 210}}, "test.loss.mh_low"),
    ({"method": "foo"}, "test.method"),
    ({"modle": {}}, "unknown key"),
])
def test_invalid_settings_name_the_key(mapping, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        build(TrainStageConfig, mapping, "test")


def test_hparams_round_trip_rebuilds_the_config():
    cfg = tiny_cfg(method="steps", mask="muc", input_enhancement="mcie", data={"max_val_images": 5})
    hp = task_hparams(cfg)
    assert hp["model.encoder_width"] == 0.125 and hp["method"] == "steps"
    assert "engine.max_steps" not in hp and "data.max_val_images" not in hp
    again = config_from_hparams(hp, {"max_steps": 2, "batch_size": 2})
    assert again.model == cfg.model and again.loss == cfg.loss and again.mask == "muc"
    assert again.input_enhancement == "mcie" and again.sie == cfg.sie
    with pytest.raises(ConfigError, match="unknown section"):
        config_from_hparams({**hp, "bogus.key": 1})

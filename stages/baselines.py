"""Stage ``baselines``: classical enhancement of the night test frames, scored against the
matched day views.

For each frame of ``split`` (night_test) and each method in ``methods``:

* ``none``: the input as it is;
* ``he``: global histogram equalisation (luma or per channel, ``he_mode``);
* ``clahe``: OpenCV CLAHE (``clahe_clip_limit``, ``clahe_grid``) on the luma;
* ``mcie``: RNW's clipped per-channel HE (``mcie_clip``); on single test frames the LUT is
  the frame's own (the "same LUT for -1, +1" part only matters in training);
* ``nlm``: OpenCV non-local-means denoising (``nlm_strength``);
* ``nlm+clahe``: denoise, then CLAHE (denoising first keeps CLAHE from amplifying noise).

Figures per method (means over the frames):

* PSNR (dB) and SSIM (scikit-image, ``channel_axis``, data range 255) of the enhanced night
  frame against the ``day_rgb`` layer (same pose, day lighting). Datasets without day_rgb
  get None and a message saying why;
* exposure shares of the enhanced frame: under (luma < ``under_max``) and over
  (luma > ``over_min``), the thresholds of :mod:`stages.imaging`; the ``none``
  row is "before";
* the share of pixels the hard band mask M_h (``mh_low`` <= gray <= ``mh_high`` on the
  8-bit grayscale) keeps on the enhanced frame.

Outputs in ``out_dir``: ``enhancement.json``, ``enhancement.md`` (a table) and
``enhancement.png`` (``figure_frames`` frames under each method, with the day view).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch
from skimage.metrics import peak_signal_noise_ratio, structural_similarity
from tqdm import tqdm

from stages import io
from stages.config import ConfigError, to_dict
from stages.datasets.schema import DatasetReader
from stages.enhance import classical
from stages.enhance.masks import hard_band_mask
from stages.evaluation.protocol import split_entries
from stages.imaging import RegionThresholds, exposure_shares
from stages.evaluation.report import enhancement_table, image_grid

METHODS = ("none", "he", "clahe", "mcie", "nlm", "nlm+clahe")


@dataclass(frozen=True)
class BaselinesConfig:
    """Section ``baselines`` of params.yaml."""

    methods: tuple[str, ...] = field(default=METHODS, metadata={"help": f"enhancements to score, from {list(METHODS)}"})
    split: str = field(default="night_test", metadata={"help": "split whose frames are enhanced"})
    he_mode: Literal["luma", "rgb"] = field(default="luma", metadata={"help": "global HE on the luma or per channel"})
    clahe_clip_limit: float = field(default=2.0, metadata={"gt": 0, "help": "OpenCV CLAHE clip limit"})
    clahe_grid: int = field(default=8, metadata={"min": 1, "help": "CLAHE tiles per side"})
    mcie_clip: float = field(default=0.004, metadata={"gt": 0, "max": 1, "help": "MCIE bin clip, share of pixels"})
    nlm_strength: float = field(default=10.0, metadata={"min": 0, "help": "non-local-means filter strength h"})
    mh_low: float = field(default=20.0, metadata={"min": 0, "max": 255, "help": "M_h lower bound, 0..255"})
    mh_high: float = field(default=200.0, metadata={"min": 0, "max": 255, "help": "M_h upper bound, 0..255"})
    under_max: float = field(default=RegionThresholds.under_max, metadata={"min": 0, "max": 1, "help": "luma below this is under-exposed"})
    over_min: float = field(default=RegionThresholds.over_min, metadata={"min": 0, "max": 1, "help": "luma above this is over-exposed"})
    max_images: int = field(default=0, metadata={"min": 0, "help": "score the first N frames of the split (0 = all)"})
    figure_frames: int = field(default=3, metadata={"min": 0, "help": "frames shown in enhancement.png"})

    def validate(self, section: str) -> None:
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown or not self.methods:
            raise ConfigError(f"{section}.methods: {list(self.methods)} must be a non-empty subset of {list(METHODS)}")
        if not self.mh_low <= self.mh_high:
            raise ConfigError(f"{section}: mh_low ({self.mh_low}) must not exceed mh_high ({self.mh_high})")
        self.thresholds().validate(section)

    def thresholds(self) -> RegionThresholds:
        return RegionThresholds(under_max=self.under_max, over_min=self.over_min)


def enhance_image(rgb: np.ndarray, method: str, cfg: BaselinesConfig) -> np.ndarray:
    """Apply one baseline ``method`` to an (H, W, 3) uint8 RGB image; returns the same."""
    if method == "none":
        return rgb.copy()
    if method == "he":
        return classical.equalize_hist(rgb, cfg.he_mode)
    if method == "clahe":
        return classical.clahe(rgb, cfg.clahe_clip_limit, cfg.clahe_grid)
    if method == "mcie":
        return classical.mcie([rgb], cfg.mcie_clip)[0]
    if method == "nlm":
        return classical.denoise_nlm(rgb, cfg.nlm_strength)
    if method == "nlm+clahe":
        return classical.clahe(classical.denoise_nlm(rgb, cfg.nlm_strength), cfg.clahe_clip_limit, cfg.clahe_grid)
    raise ValueError(f"baselines: unknown method {method!r}; known: {list(METHODS)}")


def mh_keep_share(rgb: np.ndarray, low: float, high: float) -> float:
    """Share of pixels of ``rgb`` ((H, W, 3) uint8) that M_h keeps, on its 8-bit grayscale
    (OpenCV RGB2GRAY, rounded to 0..255, so an integer bound such as 20 is met exactly)."""
    gray = torch.from_numpy(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float64) / 255.0)[None, None]
    return float(hard_band_mask(gray, low, high).mean())


def _mean(values: list) -> float | None:
    return float(np.mean(values)) if values else None


def run(cfg: BaselinesConfig, data_dir: str | os.PathLike, out_dir: str | os.PathLike) -> dict:
    """Enhance ``cfg.split`` with each method and write the statistics.

    Args:
        cfg: the validated section.
        data_dir: dataset root in the schema.
        out_dir: folder for enhancement.json / .md / .png (created).

    Returns:
        {"dataset", "split", "n_images", "day_reference": bool, "message", "methods":
        {method: {"psnr", "ssim", "under", "over", "mh_keep"}}} (also in enhancement.json,
        with the config).
    """
    reader = DatasetReader(data_dir)
    out_dir = Path(out_dir)
    entries = split_entries(reader, cfg.split, cfg.max_images)
    if not entries:
        raise ValueError(f"baselines: split {cfg.split} of {reader.root} is empty")
    seqs = sorted({seq for seq, _ in entries})
    no_day = [seq for seq in seqs if not reader.has(seq, "day_rgb")]
    day_reference = not no_day
    message = (
        "PSNR/SSIM against the matched day view (day_rgb layer)."
        if day_reference
        else f"PSNR/SSIM skipped: dataset {reader.info.name} has no day_rgb layer for sequences {no_day} "
        "(only synthetic data has a matched day view); exposure statistics only."
    )
    thresholds = cfg.thresholds()
    stats = {m: {"psnr": [], "ssim": [], "under": [], "over": [], "mh_keep": []} for m in cfg.methods}
    figure_rows = []
    for k, (seq, frame) in enumerate(tqdm(entries, desc="baselines", disable=len(entries) < 20)):
        rgb = reader.rgb(seq, frame)
        day = reader.day_rgb(seq, frame) if day_reference else None
        row = [(f"{seq} {frame}", rgb)] if k < cfg.figure_frames else None
        for method in cfg.methods:
            out = enhance_image(rgb, method, cfg)
            s = stats[method]
            if day is not None:
                s["psnr"].append(peak_signal_noise_ratio(day, out, data_range=255))
                s["ssim"].append(structural_similarity(day, out, channel_axis=-1, data_range=255))
            shares = exposure_shares(out, thresholds)
            s["under"].append(shares["under"])
            s["over"].append(shares["over"])
            s["mh_keep"].append(mh_keep_share(out, cfg.mh_low, cfg.mh_high))
            if row is not None and method != "none":
                row.append((method, out))
        if row is not None:
            if day is not None:
                row.append(("day reference", day))
            figure_rows.append(row)
    methods = {m: {k: _mean(v) for k, v in s.items()} for m, s in stats.items()}
    summary = {
        "dataset": reader.info.name,
        "split": cfg.split,
        "n_images": len(entries),
        "day_reference": day_reference,
        "message": message,
        "methods": methods,
    }
    io.write_json(out_dir / "enhancement.json", {**summary, "config": to_dict(cfg)})
    text = (
        f"# Classical enhancement on {reader.info.name} / {cfg.split} ({len(entries)} frames)\n\n"
        f"{message} Exposure shares: luma < {thresholds.under_max:g} (under), > {thresholds.over_min:g} "
        f"(over); M_h keeps {cfg.mh_low:g} <= gray <= {cfg.mh_high:g} (8-bit grayscale). Row `none` is the input.\n\n"
        + enhancement_table(summary)
    )
    io.write_text(out_dir / "enhancement.md", text)
    if figure_rows:
        image_grid(figure_rows, out_dir / "enhancement.png", title=f"{reader.info.name} {cfg.split}: input and baselines")
        summary["figure"] = str(out_dir / "enhancement.png")
    return summary

"""Stage ``baselines``: classical enhancement of the night test frames, scored against the
matched day views.

For each frame of ``split`` (night_test) and each method in ``methods``:

* ``none``: the input as it is;
* ``he``: global histogram equalisation (luma or per channel, ``he_mode``);
* ``clahe``: OpenCV CLAHE (``clahe_clip_limit``, ``clahe_grid``) on the luma;
* ``mcie``: RNW's clipped per-channel HE (``mcie_clip``); on single test frames the LUT is
  the frame's own (the "same LUT for -1, +1" part only matters in training);
* ``nlm``: OpenCV non-local-means denoising (``nlm_strength``);
* ``nlm+clahe``: denoise, then CLAHE (denoising first keeps CLAHE from amplifying noise);
* ``sie``: the pretrained SIE of stage pretrain_sie (when ``sie_checkpoint`` is given): its
  stage-1 illumination x is estimated at the resolution the SIE trained at, upsampled
  (bilinear) to the frame, and the frame divided by it, I' = clamp(I / x, 0, 1). Given a
  template with ``{seed}`` (the DAG's: one SIE per seed), every seed of ``params_path`` is
  scored as row ``sie seed <s>`` and row ``sie`` is their mean (each statistic averaged over
  the seeds' rows), so that the table shows whether every seed's SIE enhances, not one.

Figures per method (means over the frames):

* PSNR (dB) and SSIM (scikit-image, ``channel_axis``, data range 255) of the enhanced night
  frame against the ``day_rgb`` layer (same pose, day lighting). Datasets without day_rgb
  get None and a message saying why;
* exposure shares of the enhanced frame: under (luma < ``under_max``) and over
  (luma > ``over_min``), the thresholds of :mod:`stages.imaging`; the ``none``
  row is "before";
* the share of pixels the hard band mask M_h (``mh_low`` <= gray <= ``mh_high`` on the
  8-bit grayscale) keeps on the enhanced frame;
* ``dark_lift``: how many times brighter the dark regions get, the mean luma of the enhanced
  frame over the input's under-exposed pixels (input luma < ``under_max``) divided by the
  input's mean luma there (None for a frame without such pixels).

Outputs in ``out_dir``: ``enhancement.json``, ``enhancement.md`` (a table) and
``enhancement.png`` (``figure_frames`` frames under each method, with the day view); with the
SIE also ``sie.png`` (input, illumination x, enhanced frame, day view) and
``illumination.png`` (does x track the input? the mean x per input-luma bin beside the
identity, and the luma histograms of input and enhanced frames).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping

import cv2
import numpy as np
import torch
from skimage.metrics import peak_signal_noise_ratio, structural_similarity
from tqdm import tqdm

from stages import io
from stages.config import ConfigError, read_params, to_dict
from stages.datasets.schema import DatasetReader
from stages.enhance import classical
from stages.enhance.masks import hard_band_mask
from stages.evaluation.scoring import split_entries
from stages.imaging import RegionThresholds, exposure_shares, luminance
from stages.evaluation.tables_and_figures import enhancement_table, image_grid

METHODS = ("none", "he", "clahe", "mcie", "nlm", "nlm+clahe")
#: the learned enhancer's row, scored when the stage is given the pretrain_sie checkpoint
SIE_ROW = "sie"
#: the placeholder of ``sie_checkpoint`` that stands for each seed of params.yaml's ``seeds``
SEED_FIELD = "{seed}"
#: input-luma bins of the illumination figure
LUMA_BINS = np.linspace(0.0, 1.0, 41)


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


class SIEEnhancer:
    """The pretrained SIE as a NumPy enhancer of full-size frames.

    Args:
        checkpoint: the pretrain_sie checkpoint (file or stage folder); the SIE and the
            resolution it trained at come from the config the checkpoint stores.

    Calling it on an (H, W, 3) uint8 RGB frame returns (enhanced (H, W, 3) uint8,
    illumination x (H, W) float32 in [ILLUMINATION_MIN, 1]): x is estimated on the frame resized (area)
    to the training resolution and upsampled back (bilinear), so the SIE sees the noise and
    scale it learned on; I' = clamp(I / x, 0, 1) at full size.
    """

    def __init__(self, checkpoint: str | os.PathLike):
        from stages.methods.upstream_checkpoints import load_pretrained_sie

        self.sie, cfg = load_pretrained_sie(checkpoint)
        self.sie.eval()
        self.size = (cfg.data.height, cfg.data.width)

    @torch.no_grad()
    def __call__(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import torch.nn.functional as F

        from stages.enhance.sie import ILLUMINATION_MIN, enhance
        from stages.imaging import to_gray

        frame = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255.0
        small = F.interpolate(frame, size=self.size, mode="area")
        x = self.sie.estimate_illumination(to_gray(small))
        x = F.interpolate(x, size=frame.shape[-2:], mode="bilinear", align_corners=False).clamp(ILLUMINATION_MIN, 1.0)
        out = enhance(frame, x)[0].permute(1, 2, 0).numpy()
        return (out * 255.0).round().astype(np.uint8), x[0, 0].numpy().astype(np.float32)


def dark_lift(y_in: np.ndarray, enhanced: np.ndarray, under_max: float) -> float | None:
    """Mean luma of ``enhanced`` ((H, W, 3) uint8) over the pixels where the input's luma
    ``y_in`` ((H, W) in [0, 1], :func:`stages.imaging.luminance` of the input frame) is below
    ``under_max``, divided by the input's mean luma there; None without such pixels or when
    they are all black."""
    dark = y_in < under_max
    if not dark.any() or y_in[dark].mean() <= 0:
        return None
    return float(luminance(enhanced)[dark].mean() / y_in[dark].mean())


def _gray_rgb(x: np.ndarray) -> np.ndarray:
    """(H, W) float in [0, 1] -> (H, W, 3) uint8 gray, for the figure grid."""
    g = (np.clip(x, 0.0, 1.0) * 255.0).round().astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=2)


def illumination_figure(sums: np.ndarray, counts: np.ndarray, hist_in: np.ndarray, hist_out: np.ndarray,
                        path: Path, title: str) -> None:
    """``illumination.png``: left, the SIE's mean illumination x per input-luma bin (the
    identity is what exact tracking of the input would give); right, the luma histograms of
    the input and enhanced frames over all scored pixels (log counts). ``sums`` / ``counts``
    are per :data:`LUMA_BINS` bin; the histograms are counts on the same bins."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    centres = (LUMA_BINS[:-1] + LUMA_BINS[1:]) / 2
    fig = Figure(figsize=(9, 3.4), dpi=100)
    FigureCanvasAgg(fig)
    ax, bx = fig.subplots(1, 2)
    seen = counts > 0
    ax.plot(centres[seen], sums[seen] / counts[seen], "o-", ms=3, label="mean x")
    ax.plot([0, 1], [0, 1], "k--", lw=0.8, label="x = input")
    ax.set(xlabel="input luma", ylabel="illumination x", xlim=(0, 1), ylim=(0, 1.02), title="does x track the input?")
    ax.legend(fontsize=8)
    width = LUMA_BINS[1] - LUMA_BINS[0]
    bx.bar(centres, hist_in, width=width, alpha=0.6, label="input")
    bx.bar(centres, hist_out, width=width, alpha=0.6, label="enhanced I / x")
    bx.set(xlabel="luma", ylabel="pixels", yscale="log", title="luma histograms")
    bx.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with io.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")


def mh_keep_share(rgb: np.ndarray, low: float, high: float) -> float:
    """Share of pixels of ``rgb`` ((H, W, 3) uint8) that M_h keeps, on its 8-bit grayscale
    (OpenCV RGB2GRAY, rounded to 0..255, so an integer bound such as 20 is met exactly)."""
    gray = torch.from_numpy(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float64) / 255.0)[None, None]
    return float(hard_band_mask(gray, low, high).mean())


def _mean(values: list) -> float | None:
    return float(np.mean(values)) if values else None


#: the enhancement statistics of the git-tracked headline file (what ``dvc exp show`` compares)
HEADLINE_STATS = ("psnr", "ssim", "dark_lift", "under")


def headline(summary: Mapping[str, Any]) -> dict:
    """The small git-tracked metrics file: ``{split: {method: {psnr, ssim, dark_lift, under}}}``
    (rounded to 4 decimals; a statistic the run could not measure, e.g. PSNR without a matched
    day view, is left out)."""
    rows = {}
    for method, stats in summary["methods"].items():
        rows[method] = {k: round(float(stats[k]), 4) for k in HEADLINE_STATS if stats.get(k) is not None}
    return {summary["split"]: rows}


def sie_rows(sie_checkpoint: str | os.PathLike | None, params_path: str | os.PathLike | None = None) -> dict[str, str]:
    """Row name -> pretrain_sie checkpoint of the SIE rows to score ({} without an SIE).

    A plain path is row ``sie``. A path with ``{seed}`` is formatted with each seed of
    ``params_path``'s ``seeds``: rows ``sie seed <s>`` in that order (the first one's figures are
    drawn; :func:`run` adds their mean as row ``sie``); with a single seed, that SIE is row ``sie``.

    Raises:
        ConfigError: a ``{seed}`` template without ``params_path``.
    """
    if sie_checkpoint in (None, ""):
        return {}
    path = str(sie_checkpoint)
    if SEED_FIELD not in path:
        return {SIE_ROW: path}
    if params_path in (None, ""):
        raise ConfigError(f"baselines: sie_checkpoint {path!r} names {SEED_FIELD} but no params_path gives the seeds")
    from stages.tooling.pipeline import seeds_of

    seeds = seeds_of(read_params(params_path), params_path)
    if len(seeds) == 1:
        return {SIE_ROW: path.replace(SEED_FIELD, str(seeds[0]))}
    return {f"{SIE_ROW} seed {s}": path.replace(SEED_FIELD, str(s)) for s in seeds}


def run(cfg: BaselinesConfig, data_dir: str | os.PathLike, out_dir: str | os.PathLike,
        sie_checkpoint: str | os.PathLike | None = None, headline_path: str | os.PathLike | None = None,
        params_path: str | os.PathLike | None = None) -> dict:
    """Enhance ``cfg.split`` with each method and write the statistics.

    Args:
        cfg: the validated section.
        data_dir: dataset root in the schema.
        out_dir: folder for enhancement.json / .md / .png (created).
        sie_checkpoint: the pretrain_sie checkpoint; given (not None / ""), the SIE is scored
            as row ``sie`` and its figures are drawn. With ``{seed}`` in it, one row per seed of
            ``params_path`` and their mean as ``sie`` (:func:`sie_rows`).
        headline_path: the small git-tracked metrics file (metrics/enhancement_<ds>.json,
            :func:`headline`); None or "" = don't write it.
        params_path: params.yaml, read for ``seeds`` when ``sie_checkpoint`` is a template.

    Returns:
        {"dataset", "split", "n_images", "day_reference": bool, "message", "methods":
        {method: {"psnr", "ssim", "under", "over", "mh_keep", "dark_lift"}}} (also in
        enhancement.json, with the config); with the SIE, ``methods["sie"]`` (and each
        ``methods["sie seed <s>"]``) also has "illumination_mean" and "input_mean" (grayscale,
        [0, 1]).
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
    sies = {row: SIEEnhancer(path) for row, path in sie_rows(sie_checkpoint, params_path).items()}
    # the figures show the first SIE (seed 1024 in the DAG)
    figure_sie = next(iter(sies), None)
    rows_of = list(cfg.methods) + list(sies)
    stats = {m: {"psnr": [], "ssim": [], "under": [], "over": [], "mh_keep": [], "dark_lift": []} for m in rows_of}
    figure_rows, sie_figure_rows = [], []
    n_bins = len(LUMA_BINS) - 1
    x_sums, x_counts = np.zeros(n_bins), np.zeros(n_bins)
    hist_in, hist_out = np.zeros(n_bins), np.zeros(n_bins)
    x_means: dict[str, list] = {row: [] for row in sies}
    in_means: list[float] = []
    for k, (seq, frame) in enumerate(tqdm(entries, desc="baselines", disable=len(entries) < 20)):
        rgb = reader.rgb(seq, frame)
        y_rgb = luminance(rgb)  # the input's luma, shared by every row of this frame
        day = reader.day_rgb(seq, frame) if day_reference else None
        row = [(f"{seq} {frame}", rgb)] if k < cfg.figure_frames else None
        for method in rows_of:
            if method in sies:
                out, x = sies[method](rgb)
                x_means[method].append(float(x.mean()))
                if method == figure_sie:
                    y_in, y_out = y_rgb.ravel(), luminance(out).ravel()
                    bins = np.clip(np.digitize(y_in, LUMA_BINS) - 1, 0, n_bins - 1)
                    x_sums += np.bincount(bins, weights=x.ravel(), minlength=n_bins)
                    x_counts += np.bincount(bins, minlength=n_bins)
                    hist_in += np.histogram(y_in, LUMA_BINS)[0]
                    hist_out += np.histogram(y_out, LUMA_BINS)[0]
                    in_means.append(float(y_in.mean()))
                    if k < cfg.figure_frames:
                        sie_figure_rows.append([(f"{seq} {frame}", rgb), ("illumination x", _gray_rgb(x)),
                                                ("enhanced I / x", out), ("day reference", day)])
            else:
                out = enhance_image(rgb, method, cfg)
            s = stats[method]
            if day is not None:
                s["psnr"].append(peak_signal_noise_ratio(day, out, data_range=255))
                s["ssim"].append(structural_similarity(day, out, channel_axis=-1, data_range=255))
            shares = exposure_shares(out, thresholds)
            s["under"].append(shares["under"])
            s["over"].append(shares["over"])
            s["mh_keep"].append(mh_keep_share(out, cfg.mh_low, cfg.mh_high))
            lift = dark_lift(y_rgb, out, thresholds.under_max)
            if lift is not None:
                s["dark_lift"].append(lift)
            if row is not None and method != "none":
                row.append((method, out))
        if row is not None:
            if day is not None:
                row.append(("day reference", day))
            figure_rows.append(row)
    methods = {m: {k: _mean(v) for k, v in s.items()} for m, s in stats.items()}
    for row in sies:
        methods[row].update(illumination_mean=_mean(x_means[row]), input_mean=_mean(in_means))
    if len(sies) > 1:
        # the seeds' mean first, then each seed (a statistic no seed measured stays None)
        seeds_rows = [methods.pop(row) for row in sies]
        mean_row = {k: _mean([r[k] for r in seeds_rows if r[k] is not None]) for k in seeds_rows[0]}
        methods.update({SIE_ROW: mean_row, **dict(zip(sies, seeds_rows))})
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
        f"(over); M_h keeps {cfg.mh_low:g} <= gray <= {cfg.mh_high:g} (8-bit grayscale). Row `none` is the input; dark lift = mean luma of the enhanced frame over the input's "
        f"under-exposed pixels / the input's mean luma there.\n\n"
        + enhancement_table(summary)
    )
    io.write_text(out_dir / "enhancement.md", text)
    if headline_path not in (None, ""):
        io.write_json(headline_path, headline(summary))
    if figure_rows:
        image_grid(figure_rows, out_dir / "enhancement.png", title=f"{reader.info.name} {cfg.split}: input and baselines")
        summary["figure"] = str(out_dir / "enhancement.png")
    if sies:
        if sie_figure_rows:
            image_grid(sie_figure_rows, out_dir / "sie.png",
                       title=f"{reader.info.name} {cfg.split}: the pretrained {figure_sie} (input, illumination, enhanced)")
        illumination_figure(x_sums, x_counts, hist_in, hist_out, out_dir / "illumination.png",
                            f"pretrained {figure_sie} on {reader.info.name} {cfg.split} ({len(entries)} frames)")
    return summary

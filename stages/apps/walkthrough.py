"""Helpers of ``notebooks/walkthrough.ipynb``, the notebook that teaches the STEPS method.

The notebook stays a sequence of small cells in the paper's vocabulary (I_t, x, I', M_uc,
M_h); everything longer than a few lines lives here, tested in ``tests/test_walkthrough.py``:

* :func:`resolve` and :func:`ensure_dataset`: paths relative to the repository root (the
  kernel of an interactively opened notebook runs in ``notebooks/``), and a smoke-size
  SynthNight rendered on demand so the notebook runs anywhere;
* :func:`network_size`, :func:`most_exposed`, :func:`sequence_look`: picking sizes and frames;
* :func:`gt_warp`, :func:`warp_item`, :func:`frame_labels` and :func:`mean_by_region`: the
  photometric error of a triplet warped with the *ground-truth* depth and pose, summarised
  per exposure region;
* :func:`realism_rows`: a night frame's grayscale statistics beside the real-frame ranges;
* :func:`profile_sie_config`, :func:`fit_sie` and :func:`load_pretrained_sie`: the SIE of the
  pipeline's profile optimised on one frame, or the pretrain_sie checkpoint;
* :func:`ready_for_manual_step` and :func:`loss_breakdown`: one STEPS training step taken
  apart;
* :func:`panel_figure` and :func:`bridge_figure`: the figures, written to the work folder.

Images are torch float32 in [0, 1], (B, 3, H, W) RGB or (B, 1, H, W) grayscale; depth in
metres; poses ``T_target_to_source`` (the project's conventions).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import cv2
import numpy as np
import torch

from stages import io
from stages.datasets import realism, schema
from stages.depth.geometry import warp
from stages.depth.losses import photometric_error
from stages.depth.nets import MIN_INPUT_SIZE
from stages.imaging import REGION_NORMAL, REGION_OVER, REGION_UNDER, luminance, regions_from_intensity

#: the repository root: the folder holding ``dvc.yaml`` above this package, else the cwd
REPO_ROOT = (Path(__file__).resolve().parents[2]
             if (Path(__file__).resolve().parents[2] / "dvc.yaml").is_file() else Path.cwd())

#: region rows of :func:`mean_by_region`, in display order
REGION_ROWS = ("normal", "under", "over", "over halo", "moving")


# ----------------------------------------------------------------------------- paths, data

def resolve(path: str | os.PathLike, root: str | os.PathLike | None = None) -> Path:
    """``path`` itself when absolute, else ``root / path`` (default root: :data:`REPO_ROOT`),
    so the notebook's paths mean the same under papermill (run from the root) and in Jupyter
    (kernel in ``notebooks/``)."""
    p = Path(path).expanduser()
    return p if p.is_absolute() else Path(root if root is not None else REPO_ROOT) / p


def ensure_dataset(data_dir: str | os.PathLike, workdir: str | os.PathLike, render_if_missing: bool = True,
                   **smoke_overrides: Any) -> Path:
    """The dataset root to use: ``data_dir`` when it holds a dataset (``dataset.json``), else a
    smoke-size SynthNight rendered into ``workdir/synthnight`` (kept and reused when a finished
    one is already there).

    Args:
        data_dir: dataset root in the schema (e.g. data/synthnight, made by ``dvc repro generate``).
        workdir: the notebook's work folder.
        render_if_missing: render the smoke dataset when ``data_dir`` has none; False raises.
        **smoke_overrides: changes to :data:`stages.dag.generate.SMOKE`.

    Raises:
        FileNotFoundError: no dataset at ``data_dir`` and ``render_if_missing`` is False.
    """
    data_dir, workdir = Path(data_dir), Path(workdir)
    if (data_dir / "dataset.json").is_file():
        return data_dir
    if not render_if_missing:
        raise FileNotFoundError(
            f"no dataset at {data_dir} (no {data_dir / 'dataset.json'}): run `dvc repro generate` "
            "(or `make repro`), point data_dir at a prepared dataset, or set render_if_missing = True")
    from stages.dag import generate

    out = workdir / "synthnight"
    if not (out / "dataset.json").is_file():
        generate.run(generate.smoke_config(**smoke_overrides), out, workdir / "synthnight_figures")
    return out


def network_size(height: int, width: int, multiple: int = 32, minimum: int = MIN_INPUT_SIZE) -> tuple[int, int]:
    """The depth-net input size nearest to (height, width): each side rounded to a multiple of
    ``multiple`` (the encoder's stride), at least ``minimum`` (the decoder's padding)."""
    if height < 1 or width < 1:
        raise ValueError(f"network_size: height and width must be positive, got {height}x{width}")

    def side(v: int) -> int:
        return max(minimum, int(np.floor(v / multiple + 0.5)) * multiple)

    return side(height), side(width)


def frame_regions(reader: schema.DatasetReader, seq: str, frame: str) -> np.ndarray:
    """(H, W) uint8 exposure labels (0 normal, 1 under, 2 over): the dataset's ``regions``
    layer where it has one, else the luminance thresholds of the frame
    (:func:`stages.imaging.regions_from_intensity`)."""
    if reader.has(seq, "regions"):
        return reader.regions(seq, frame)
    return regions_from_intensity(reader.rgb(seq, frame))


def most_exposed(reader: schema.DatasetReader, entries: Sequence[tuple[str, str]], max_scan: int = 200) -> int:
    """Index into ``entries`` of the frame with the largest share of under- plus over-exposed
    pixels (the most instructive night frame); at most ``max_scan`` entries, evenly spread, are
    looked at. Ties go to the earlier entry."""
    if not entries:
        raise ValueError("most_exposed: no entries")
    step = max(1, int(np.ceil(len(entries) / max_scan)))
    best, best_share = 0, -1.0
    for i in range(0, len(entries), step):
        labels = frame_regions(reader, *entries[i])
        share = float((labels != REGION_NORMAL).mean())
        if share > best_share:
            best, best_share = i, share
    return best


def sequence_look(reader: schema.DatasetReader, seq: str) -> str | None:
    """The night look ("nuscenes" or "robotcar") whose real-frame statistics a sequence is
    compared with: SynthNight's ``meta.extra["look"]``, else the dataset name when it is one
    of the looks, else None."""
    look = reader.meta(seq).extra.get("look")
    if look in realism.REAL_NIGHT_REFERENCE:
        return look
    name = reader.info.name
    return name if name in realism.REAL_NIGHT_REFERENCE else None


# ----------------------------------------------------------------------------- geometry

def gt_warp(color: torch.Tensor, depth: torch.Tensor, pose: torch.Tensor, K: torch.Tensor, source: int,
            far_m: float = 100.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Synthesise frame 0 from frame ``source`` of a triplet with ground-truth geometry:
    I_t-hat = I_s<proj(D_t, P_t->s, K)> (paper Eqs. 1-2), and its photometric error (Eq. 3).

    Args:
        color: (B, F, 3, H, W) frames in [0, 1], index 0 the target.
        depth: (B, 1, H, W) GT depth of frame 0, metres; 0 (unknown: sky, beyond range) is
            replaced by ``far_m``, where the parallax of a small motion is below a pixel.
        pose: (B, F, 4, 4) GT ``T_target_to_source`` per frame.
        K: (B, 3, 3) intrinsics at (H, W), pixels.
        source: index along F of the source frame (not 0).
        far_m: depth given to unknown pixels, metres.

    Returns:
        ``(warped, valid, error)``: (B, 3, H, W) the warped source, (B, 1, H, W) {0, 1} where it
        projects inside the source, and (B, 1, H, W) the per-pixel photometric error
        (0.85 SSIM + 0.15 L1, :func:`stages.depth.losses.photometric_error`).
    """
    if color.ndim != 5 or color.shape[2] != 3:
        raise ValueError(f"gt_warp: color must be (B, F, 3, H, W), got {tuple(color.shape)}")
    if not 0 < source < color.shape[1]:
        raise ValueError(f"gt_warp: source must index a non-target frame in 1..{color.shape[1] - 1}, got {source}")
    if depth.shape != (color.shape[0], 1, *color.shape[-2:]):
        raise ValueError(f"gt_warp: depth must be (B, 1, H, W) = {(color.shape[0], 1, *color.shape[-2:])}, "
                         f"got {tuple(depth.shape)} (use the dataset at its stored size)")
    filled = torch.where(depth > 0, depth, torch.full_like(depth, far_m))
    warped, valid = warp(color[:, source], filled, pose[:, source], K)
    return warped, valid, photometric_error(warped, color[:, 0])


def warp_item(item: Mapping[str, Any], source: int = 2, far_m: float = 100.0):
    """:func:`gt_warp` on one triplet-dataset item (``TripletDataset(..., with_gt=True)`` at
    its stored size, so "depth_gt" matches "color"): frame ``source`` (default 2, i.e. +1 for
    frame_ids (0, -1, 1)) warped into frame 0 with "depth_gt", "pose_gt" and scale-0 "K".

    Raises:
        KeyError: the item lacks "depth_gt" or "pose_gt" (a dataset without dense GT or poses).
    """
    missing = [k for k in ("depth_gt", "pose_gt") if k not in item]
    if missing:
        raise KeyError(f"warp_item: the item has no {missing} (needs with_gt=True and a dataset with dense "
                       f"depth and poses); keys: {sorted(item)}")
    return gt_warp(item["color"][None], item["depth_gt"][None], item["pose_gt"][None], item["K"][None, 0],
                   source, far_m)


def frame_labels(reader: schema.DatasetReader, seq: str, frame: str,
                 size: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """(regions, moving) of a frame: (H, W) uint8 labels from :func:`frame_regions` and the
    (H, W) bool moving-object mask (None when the dataset has none), resized to ``size`` =
    (height, width) by nearest neighbour when given (labels must not be interpolated)."""
    regions = frame_regions(reader, seq, frame)
    moving = reader.moving(seq, frame) > 0 if reader.has(seq, "moving") else None
    if size is not None and regions.shape != tuple(size):
        h, w = size
        regions = cv2.resize(regions, (w, h), interpolation=cv2.INTER_NEAREST)
        if moving is not None:
            moving = cv2.resize(moving.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
    return regions, moving


def _halo(over: np.ndarray, px: int) -> np.ndarray:
    """Pixels within ``px`` of an over-exposed pixel but not over-exposed: the glare ring."""
    if px <= 0 or not over.any():
        return np.zeros_like(over)
    grown = cv2.dilate(over.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)).astype(bool)
    return grown & ~over


def mean_by_region(values: torch.Tensor | np.ndarray, regions: torch.Tensor | np.ndarray,
                   valid: torch.Tensor | np.ndarray | None = None, moving: torch.Tensor | np.ndarray | None = None,
                   halo_px: int = 2) -> dict[str, tuple[float, float]]:
    """Share of pixels and mean of ``values`` per exposure region of one image.

    Rows (:data:`REGION_ROWS`): "normal", "under", "over" (static pixels of each label),
    "over halo" (static pixels within ``halo_px`` of an over-exposed one, not over-exposed
    themselves: glare; these pixels are also in the row of their own label), "moving" (pixels
    on independently moving objects, any label). Only ``valid`` pixels count; shares are of
    the valid pixels.

    Args:
        values: (H, W) (or (1, 1, H, W)) per-pixel values, e.g. a photometric error or M_uc.
        regions: (H, W) labels 0 normal, 1 under, 2 over (same size as ``values``).
        valid: (H, W) bool / {0, 1}, or None for all pixels.
        moving: (H, W) bool / {0, 1}, or None when unknown (then no "moving" row and no
            pixel is excluded as moving).
        halo_px: width of the glare ring, pixels.

    Returns:
        {row: (share in [0, 1], mean or nan when the row has no pixel)}.
    """
    def plain(a, name):
        a = a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
        a = np.squeeze(a)
        if a.ndim != 2:
            raise ValueError(f"mean_by_region: {name} must be one (H, W) map, got shape {a.shape}")
        return a

    v = plain(values, "values").astype(np.float64)
    r = plain(regions, "regions")
    if r.shape != v.shape:
        raise ValueError(f"mean_by_region: regions {r.shape} and values {v.shape} differ in size")
    ok = np.ones(v.shape, bool) if valid is None else plain(valid, "valid").astype(bool)
    mov = np.zeros(v.shape, bool) if moving is None else plain(moving, "moving").astype(bool)
    static = ok & ~mov
    over = r == REGION_OVER
    masks = {
        "normal": static & (r == REGION_NORMAL),
        "under": static & (r == REGION_UNDER),
        "over": static & over,
        "over halo": static & _halo(over, halo_px),
    }
    if moving is not None:
        masks["moving"] = ok & mov
    n = max(int(ok.sum()), 1)
    return {name: (float(m.sum()) / n, float(v[m].mean()) if m.any() else float("nan")) for name, m in masks.items()}


# ----------------------------------------------------------------------------- realism

def realism_rows(rgb: np.ndarray, look: str | None) -> list[list[str]]:
    """One row per statistic of :mod:`stages.datasets.realism`: name, value of this frame,
    real range, accepted range, within? (``look`` None: the range columns say "-").

    Args:
        rgb: (H, W, 3) uint8 or float [0, 1] RGB night frame.
        look: "nuscenes", "robotcar" or None.
    """
    stats = realism.image_statistics(luminance(rgb))
    if look is None:
        return [[k, f"{stats[k]:.4f}", "-", "-", "-"] for k in realism.STATS]
    real = realism.REAL_NIGHT_REFERENCE[look]
    accepted = realism.reference_bounds(look)
    within = realism.check_against_reference(stats, look)
    return [[k, f"{stats[k]:.4f}", f"{real[k][0]:.4f}..{real[k][1]:.4f}",
             f"{accepted[k][0]:.4f}..{accepted[k][1]:.4f}", "yes" if within[k] else "NO"] for k in realism.STATS]


# ----------------------------------------------------------------------------- SIE

#: the complete profile that a missing params file falls back to (``make profile NAME=default``
#: writes params.yaml from it)
DEFAULT_PROFILE = REPO_ROOT / "profiles" / "default.yaml"


def profile_sie_config(params_path: str | os.PathLike = "params.yaml"):
    """The :class:`~stages.enhance.sie.SIEConfig` that the pipeline's ``pretrain_sie`` stage
    builds from ``params_path`` (``train_common.sie`` merged with ``pretrain_sie.sie``), so that
    a SIE fitted here has the pipeline's architecture and loss weights (the default profile's
    three-channel Phi_E, not the release's one channel: docs/method.md section 4).

    A missing ``params_path`` falls back to :data:`DEFAULT_PROFILE`.

    Raises:
        ConfigError: the file's sections are incomplete or hold a bad value (named).
    """
    from stages.tooling.pipeline import load_stage_config

    path = Path(params_path)
    return load_stage_config("pretrain_sie", path if path.is_file() else DEFAULT_PROFILE).sie


def fit_sie(sie: torch.nn.Module, gray: torch.Tensor, steps: int, lr: float = 1e-3, cfg=None) -> list[dict[str, float]]:
    """Optimise the SIE alone on ``gray`` with its self-supervised loss (paper Eqs. 10, 11, 13:
    fidelity MSE(x^n, I^n) + 24-neighbour smoothness, summed over the stages), Adam.

    Args:
        sie: a :class:`stages.enhance.sie.SIE` (trained in place, left in train mode).
        gray: (B, 1, H, W) in [0, 1], I.
        steps: optimiser steps (>= 0).
        lr: Adam learning rate.
        cfg: the :class:`~stages.enhance.sie.SIEConfig` with the loss weights (default: the
            released ones; the notebook passes :func:`profile_sie_config`'s).

    Returns:
        per step (before its update) {"loss", "fidelity", "smooth"} floats.
    """
    from stages.enhance.sie import SIEConfig, sie_loss_from_config

    if steps < 0:
        raise ValueError(f"fit_sie: steps must be >= 0, got {steps}")
    cfg = cfg or SIEConfig()
    sie.train()
    opt = torch.optim.Adam(sie.parameters(), lr=lr)
    history = []
    for _ in range(steps):
        terms = sie_loss_from_config(sie(gray), cfg)
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        opt.step()
        history.append({k: float(v.detach()) for k, v in terms.items()})
    return history


def load_pretrained_sie(path: str | os.PathLike):
    """``(sie, sie_config)``: the SIE of a pretrain_sie checkpoint in eval mode, built from the
    config the checkpoint stores, and that :class:`~stages.enhance.sie.SIEConfig` (so that a
    training config built around it describes these weights); None when ``path`` does not exist.

    Raises:
        CheckpointError: the file exists but holds no SIE that fits.
    """
    from stages.methods import upstream_checkpoints as checkpoints

    path = Path(path)
    if not path.is_file():
        return None
    sie, cfg = checkpoints.load_pretrained_sie(path)
    return sie.eval(), cfg.sie


# ----------------------------------------------------------------------------- one training step

def ready_for_manual_step(task) -> Any:
    """Put an engine task in the state :class:`stages.training.Trainer` puts it in before its
    first step (frozen modules: no gradient, eval mode; the rest: train mode; the plain modules
    bound as ``task.nets``), so ``task.training_step`` can be called by hand. Returns ``task``."""
    frozen = set(task.frozen_modules())
    for name, module in task.modules().items():
        if name in frozen:
            module.requires_grad_(False).eval()
        else:
            module.train()
    task.bind(task.modules())
    return task


def loss_breakdown(out: Mapping[str, Any], gan_weight: float, sie_weight: float) -> tuple[list[list[str]], float]:
    """The generator loss of one STEPS step (``STEPSTask.training_step``'s dict) as table rows,
    and the total recomposed from its parts.

    L_G = L_DE + gan_weight * L_Gen + sie_weight * L_SIE (paper Eq. 15 with the release's
    weights), L_DE = photometric (M_uc-weighted, Eq. 14) + smoothness.

    Returns:
        (rows of [term, symbol, value, weight, contribution], recomposed total). Terms absent
        from ``out`` (e.g. no SIE loss when ``joint: false``) are left out of both.
    """
    def val(key: str) -> float:
        v = out[key]
        return float(v.detach()) if isinstance(v, torch.Tensor) else float(v)

    parts = [
        ("photometric", "L'_p x M_uc", 1.0),
        ("smoothness", "mu L'_ds", 1.0),
        ("gan_g", "L_Gen", gan_weight),
        ("sie_loss", "L_SIE", sie_weight),
    ]
    rows, total = [], 0.0
    for key, symbol, weight in parts:
        if key not in out:
            continue
        value = val(key)
        rows.append([key, symbol, f"{value:.5g}", f"{weight:g}", f"{weight * value:.5g}"])
        total += weight * value
    return rows, total


# ----------------------------------------------------------------------------- figures

def to_image(t: torch.Tensor | np.ndarray) -> np.ndarray:
    """A displayable numpy image: (3, H, W) / (1, 3, H, W) -> (H, W, 3), (1, H, W) / (H, W) ->
    (H, W); float tensors are detached and moved to the CPU."""
    a = t.detach().float().cpu().numpy() if isinstance(t, torch.Tensor) else np.asarray(t)
    while a.ndim > 3 and a.shape[0] == 1:
        a = a[0]
    if a.ndim == 3 and a.shape[0] in (1, 3) and a.shape[-1] not in (1, 3):
        a = a[0] if a.shape[0] == 1 else a.transpose(1, 2, 0)
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim not in (2, 3):
        raise ValueError(f"to_image: cannot display an array of shape {a.shape}")
    return a


def panel_figure(panels: Sequence[tuple[str, Any, Mapping[str, Any]]], path: str | os.PathLike | None = None,
                 ncols: int = 3, title: str = "", panel_width: float = 3.6):
    """A grid of labelled images, saved as a PNG (atomically) when ``path`` is given.

    Args:
        panels: (label, image, options): image as accepted by :func:`to_image`; options are
            ``imshow`` keywords (cmap, vmin, vmax, ...) plus ``colorbar`` (bool).
        path: PNG to write, or None.
        ncols: panels per row.
        title: figure title.
        panel_width: inches per panel.

    Returns:
        the matplotlib Figure (pyplot-managed, so Jupyter shows it).
    """
    import matplotlib.pyplot as plt
    from mpl_toolkits.axes_grid1 import make_axes_locatable

    if not panels:
        raise ValueError("panel_figure: no panels")
    images = [to_image(img) for _, img, _ in panels]
    ncols = max(1, min(ncols, len(panels)))
    nrows = int(np.ceil(len(panels) / ncols))
    h, w = images[0].shape[:2]
    fig, axes = plt.subplots(nrows, ncols, squeeze=False,
                             figsize=(panel_width * ncols, panel_width * h / w * nrows + 0.5 * nrows + 0.3))
    for ax in axes.flat[len(panels):]:
        ax.set_axis_off()
    for ax, (label, _, opts), img in zip(axes.flat, panels, images):
        opts = dict(opts)
        colorbar = opts.pop("colorbar", False)
        opts.setdefault("interpolation", "nearest")
        if img.ndim == 3:
            img = np.clip(img, 0, 1) if img.dtype != np.uint8 else img
        shown = ax.imshow(img, **opts)
        # a frame but no ticks: white mask pixels stay visible against the background
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(label, fontsize=9)
        if colorbar:
            # a colour bar as tall as the image, whatever its aspect
            cax = make_axes_locatable(ax).append_axes("right", size="3%", pad=0.05)
            fig.colorbar(shown, cax=cax)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    if path is not None:
        with io.atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=100, format="png", metadata={"Software": None})
    return fig


def bridge_figure(x: torch.Tensor, mask: torch.Tensor, la: float, lb: float, path: str | os.PathLike | None = None,
                  bins: int = 100):
    """The paper's Fig. 3 idea: the histogram of the illumination map x with the bridge
    bounds la, lb, and the bridge curve M_uc(x) (the mask of each pixel plotted against its x,
    so the curve is the one the loss used, not a re-derivation).

    Args:
        x: (H, W) (or (1, 1, H, W)) illumination the mask was fitted to.
        mask: M_uc of the same pixels, (H, W) in (0, 1].
        la, lb: the bounds (:func:`stages.enhance.masks.bridge_bounds`).
        path: PNG to write, or None.
        bins: histogram bins.

    Returns:
        the matplotlib Figure.
    """
    import matplotlib.pyplot as plt

    xv = to_image(x).reshape(-1).astype(np.float64)
    mv = to_image(mask).reshape(-1).astype(np.float64)
    if xv.shape != mv.shape:
        raise ValueError(f"bridge_figure: x has {xv.size} pixels but the mask {mv.size}")
    fig, ax = plt.subplots(figsize=(7.0, 3.2))
    ax.hist(xv, bins=bins, color="0.6")
    ax.set_xlabel("illumination x (last SIE stage, before the upper clamp)")
    ax.set_ylabel("pixels")
    for bound, name, colour in ((la, "la", "tab:blue"), (lb, "lb", "tab:red")):
        ax.axvline(bound, color=colour, linestyle="--", linewidth=1)
        ax.text(bound, ax.get_ylim()[1] * 0.95, f" {name} = {bound:.3f}", color=colour, fontsize=8, va="top")
    twin = ax.twinx()
    order = np.argsort(xv)
    twin.plot(xv[order], mv[order], color="tab:green", linewidth=1.5, label="M_uc(x)")
    twin.set_ylim(0, 1.05)
    twin.set_ylabel("M_uc", color="tab:green")
    fig.tight_layout()
    if path is not None:
        with io.atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=100, format="png", metadata={"Software": None})
    return fig


__all__ = ["REPO_ROOT", "REGION_ROWS", "resolve", "ensure_dataset", "network_size", "frame_regions",
           "most_exposed", "sequence_look", "gt_warp", "warp_item", "frame_labels", "mean_by_region", "realism_rows", "fit_sie",
           "load_pretrained_sie", "ready_for_manual_step", "loss_breakdown", "to_image", "panel_figure",
           "bridge_figure"]

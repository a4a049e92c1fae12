"""Results tables (markdown) and figures (PNG) from metrics files, saved predictions and the
baselines stage's enhancement statistics.

Inputs it reads:

* metrics files ``<metrics_dir>/<method>.json`` written by :mod:`stages.dag.evaluate`:
  ``{"method", "dataset", "kind": "method"|"sanity", "<split>": {"<gt_kind>": result}}``
  with ``result`` as returned by :func:`stages.evaluation.scoring.evaluate_predictions`;
* saved predictions ``<predictions_dir>/<method>/<seq>__<frame>.npy`` ((h, w) float32
  depth, metres) and optionally ``<seq>__<frame>.enhanced.png`` (the method's enhanced
  input), with ``<predictions_dir>/index.json`` = ``{"split", "frames": [[seq, frame], ...]}``;
* ``<baselines_dir>/enhancement.json`` from :mod:`stages.dag.baselines`.

Numbers are printed with 3 decimals; a missing value prints as "-".

Figures are drawn with matplotlib's object API (``Figure`` + Agg canvas), which leaves the
caller's pyplot state and backend alone.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping, Sequence

import cv2
import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from stages import io
from stages.evaluation.metrics import METRIC_NAMES, DepthProtocol, align_prediction
from stages.evaluation.statistics import ChainDifference, chain_comparisons, compare_methods, gap_closed, seeded_values

#: how a protocol record's ``name`` is written beside a table (a record without one is STEPS's)
PROTOCOL_LABELS = {"steps": "STEPS (the RNW / STEPS release's)", "md4all": "md4all"}
METRIC_HEADERS = {"abs_rel": "AbsRel", "sq_rel": "SqRel", "rmse": "RMSE", "rmse_log": "RMSElog",
                  "a1": "a1", "a2": "a2", "a3": "a3"}
SANITY_ORDER = ("sanity_noisy_gt", "sanity_ground_plane", "sanity_constant")
REGIONS = ("normal", "under", "over")


# ----------------------------------------------------------------------------- loading

def _by_method(folder: Path) -> dict[str, dict]:
    """The ``*.json`` files of ``folder`` that carry a "method" key, keyed by it."""
    out = {}
    for path in sorted(folder.glob("*.json")):
        data = io.read_json(path)
        if isinstance(data, dict) and "method" in data:
            out[data["method"]] = data
    return out


def load_per_image(metrics_dir: str | os.PathLike) -> dict[str, dict]:
    """``<metrics_dir>/per_image/<method>.json`` keyed by method ({} when the folder is absent)."""
    folder = Path(metrics_dir) / "per_image"
    return _by_method(folder) if folder.is_dir() else {}


def load_metrics(metrics_dir: str | os.PathLike) -> dict[str, dict]:
    """Every metrics file in ``metrics_dir`` keyed by its method name (files without a
    "method" key are ignored). Errors name the file."""
    metrics_dir = Path(metrics_dir)
    if not metrics_dir.is_dir():
        raise FileNotFoundError(f"missing metrics folder: {metrics_dir}")
    return _by_method(metrics_dir)


def order_methods(methods: Sequence[str], order: Sequence[str] = ()) -> list[str]:
    """``order`` first (those present), then the other trained methods by name, then the
    sanity rows (noisy GT, ground plane, constant)."""
    first = [m for m in order if m in methods]
    sanity = [m for m in SANITY_ORDER if m in methods and m not in first]
    rest = sorted(m for m in methods if m not in first and m not in sanity)
    return first + rest + sanity


def result_of(data: Mapping, split: str, gt_kind: str) -> dict | None:
    """The result for (split, gt_kind) in one method's metrics file, or None."""
    node = data.get(split)
    return node.get(gt_kind) if isinstance(node, Mapping) else None


# ----------------------------------------------------------------------------- tables

def fmt(value, decimals: int = 3) -> str:
    """A number with ``decimals`` decimals; None/NaN -> "-"; ints as they are."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, int):
        return str(value)
    value = float(value)
    if not np.isfinite(value):
        return "-"
    return f"{value:.{decimals}f}"


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence]) -> str:
    """A GitHub-markdown table; cells already strings or formatted with :func:`fmt`."""
    cells = [[c if isinstance(c, str) else fmt(c) for c in row] for row in rows]
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in cells]
    return "\n".join(lines) + "\n"


def metric_cell(result: Mapping, key: str, seeds: int = 1) -> str:
    """``"0.123"``, or ``"0.123 ± 0.004"`` (mean ± sample std over seeds, ddof 1) for a variant
    trained with several seeds (``result["seed_std"]``, written by the evaluate stage)."""
    std = (result.get("seed_std") or {}).get(key)
    return fmt(result.get(key)) if std is None or seeds < 2 else f"{fmt(result.get(key))} ± {fmt(std)}"


def _seeds(data: Mapping) -> int:
    return len(data.get("seeds") or [])


def metrics_table(metrics: Mapping[str, dict], split: str, gt_kind: str, order: Sequence[str] = ()) -> str:
    """Table I shape: one row per method with a result for (split, gt_kind); variants trained
    with several seeds show mean ± std over seeds and their seed count."""
    rows = []
    for m in order_methods(list(metrics), order):
        r = result_of(metrics[m], split, gt_kind)
        if r is not None:
            rows.append([m] + [metric_cell(r, k, _seeds(metrics[m])) for k in METRIC_NAMES]
                        + [r["protocol"]["n_images"], _seeds(metrics[m]) or "-"])
    if not rows:
        return f"_No results for {split} / {gt_kind} GT._\n"
    return markdown_table(["Method"] + [METRIC_HEADERS[k] for k in METRIC_NAMES] + ["images", "seeds"], rows)


def headroom_table(metrics: Mapping[str, dict], split: str, gt_kind: str, floor: str, ceiling: str,
                   order: Sequence[str] = (), key: str = "abs_rel", per_image: Mapping[str, Mapping] | None = None,
                   pooled: tuple[float | None, int] | None = None) -> str:
    """The night penalty and how much of it each method recovers: ``floor`` (Monodepth2 on raw
    night frames) against ``ceiling`` (an oracle row: the matched day views), and per
    method the share of the floor-to-ceiling gap it closes (:func:`gap_closed`)."""
    lo, hi = result_of(metrics.get(floor, {}), split, gt_kind), result_of(metrics.get(ceiling, {}), split, gt_kind)
    if lo is None or hi is None:
        return f"_Needs both {floor} and {ceiling} on {split} / {gt_kind} GT._\n"
    penalty = lo[key] / hi[key] - 1.0 if hi[key] > 0 else float("nan")
    night = [m for m in order_methods(list(metrics), order)
             if result_of(metrics[m], split, gt_kind) is not None and metrics[m].get("kind") == "method"
             and _seeds(metrics[m])]  # night runs only (the day prior and the references have no seeds)
    runs = seeded_runs(per_image or {}, split, gt_kind, key)
    chains = chain_statistic(runs, [(floor, ceiling)] + [(m, floor) for m in night if m != floor], pooled)
    penalty_chains = chains.get(f"{floor}-{ceiling}")
    over_chains = (f"; over chains {penalty_chains.format()}, MDE {penalty_chains.format_mde()}"
                   if penalty_chains is not None else "")
    lines = [f"Night penalty: {floor} {fmt(lo[key])} against {ceiling} {fmt(hi[key])} "
             f"({METRIC_HEADERS[key]}), {penalty * 100:+.0f}%{over_chains}.\n\n"]
    rows = []
    for m in night:
        r = result_of(metrics[m], split, gt_kind)
        share = gap_closed(r[key], lo[key], hi[key])
        rows.append([m, metric_cell(r, key, _seeds(metrics[m])), "-" if share is None else f"{share * 100:.0f}%",
                     *chain_cells(chains, m, floor)])
    return lines[0] + markdown_table(["Method", METRIC_HEADERS[key], f"share of the {floor} to {ceiling} gap closed",
                                      f"change to {floor} over chains [95%]", "MDE (80% power)"], rows)


def ablation_table(metrics: Mapping[str, dict], per_image: Mapping[str, Mapping], split: str, gt_kind: str,
                   steps: Sequence[tuple[str, str]], key: str = "abs_rel",
                   pooled: tuple[float | None, int] | None = None) -> str:
    """Table II shape: each ablation step (label, variant) with its mean ± std over seeds, the
    paired bootstrap interval of its difference to the previous present step, the t interval
    over the paired seeds, and that difference per sequence (:meth:`PairedDifference.format_sequences`)."""
    runs = seeded_runs(per_image, split, gt_kind, key)
    present = [(label, v) for label, v in steps if result_of(metrics.get(v, {}), split, gt_kind) is not None]
    chains = chain_statistic(runs, [(a, b) for (_, b), (_, a) in zip(present, present[1:])], pooled)
    rows, previous = [], None
    for label, variant in present:
        r = result_of(metrics[variant], split, gt_kind)
        found = compare_methods(runs, [(variant, previous)]) if previous is not None else []
        d = found[0][2] if found else None
        change, seed_t, per_sequence = (d.format(), d.format_seed_t(), d.format_sequences()) if d else ("-", "-", "-")
        rows.append([label, variant, metric_cell(r, key, _seeds(metrics[variant])),
                     *chain_cells(chains, variant, previous or ""), change, seed_t, per_sequence])
        previous = variant
    if not rows:
        return f"_None of the ablation variants was scored on {split} / {gt_kind} GT._\n"
    return markdown_table(["Step", "Variant", METRIC_HEADERS[key], *CHAIN_HEADERS,
                           "change to the row above, bootstrap [95%]", "t over the seeds [95%]",
                           "change per sequence"], rows)


def seeded_runs(per_image: Mapping[str, Mapping], split: str, gt_kind: str, key: str = "abs_rel"
                ) -> dict[str, dict[str, dict[str, float]]]:
    """variant -> seed -> {image -> ``key``} (:func:`stages.evaluation.statistics.seeded_values`)."""
    return seeded_values(per_image, split, gt_kind, key)


def load_pooled(metrics_dir: str | os.PathLike, split: str, gt_kind: str) -> tuple[float | None, int] | None:
    """(sigma, nu) pooled over every pair of the run and its A/A rows, from the evaluate stage's
    ``differences.json`` (:func:`stages.dag.evaluate.differences`); None when it is absent
    (each table then pools over its own pairs)."""
    path = Path(metrics_dir) / "differences.json"
    if not path.is_file():
        return None
    node = (io.read_json(path).get(split) or {}).get(gt_kind)
    return None if node is None else (node["pooled"]["sigma"], int(node["pooled"]["nu"]))


def chain_statistic(runs: Mapping[str, Mapping], pairs: Sequence[tuple[str, str]],
                    pooled: tuple[float | None, int] | None) -> dict[str, ChainDifference]:
    """:func:`stages.evaluation.statistics.chain_comparisons` of ``pairs`` with the run's
    pooled sigma (or, without it, pooled over these pairs)."""
    return chain_comparisons(runs, pairs, pooled)


def chain_cells(found: Mapping[str, ChainDifference], a: str, b: str) -> list[str]:
    """The two cells beside a paired difference: the chain statistic (mean [95% interval], or
    "no effect larger than <MDE>") and its MDE with nu; "-" when the pair was not compared."""
    d = found.get(f"{a}-{b}")
    return [d.format(), d.format_mde()] if d is not None else ["-", "-"]


CHAIN_HEADERS = ["over chains: mean [95%, pooled sigma]", "MDE (80% power)"]


def significance_table(per_image: Mapping[str, Mapping], split: str, gt_kind: str,
                       pairs: Sequence[Sequence[str]], key: str = "abs_rel",
                       pooled: tuple[float | None, int] | None = None) -> str:
    """Paired bootstrap 95% intervals of ``key`` differences A - B over images and seeds
    (:func:`stages.evaluation.statistics.compare_methods`) for the ``pairs`` present, beside
    the Student-t interval over the paired seeds' differences (``seed_t``; "-" without it), after
    the chain statistic and its MDE (:func:`chain_cells`; ``pooled``: :func:`load_pooled`)."""
    runs = seeded_runs(per_image, split, gt_kind, key)
    found = compare_methods(runs, [tuple(p) for p in pairs])
    if not found:
        return f"_No per-image results of the compared variants on {split} / {gt_kind} GT._\n"
    chains = chain_statistic(runs, [tuple(p) for p in pairs], pooled)
    rows = [[f"{a} - {b}", *chain_cells(chains, a, b), d.format(), d.format_seed_t(), str(d.seeds_a),
             str(d.seeds_b), str(d.images), d.format_sequences()] for a, b, d in found]
    return markdown_table([f"{METRIC_HEADERS[key]} difference", *CHAIN_HEADERS,
                           "bootstrap over images and seeds [95%]", "t over the seeds [95%]",
                           "seeds A", "seeds B", "images", "per sequence"], rows)


def dense_sparse_table(metrics: Mapping[str, dict], split: str, order: Sequence[str] = ()) -> str:
    """Table III shape: each method scored against dense and against sparse (LiDAR) GT."""
    rows = []
    for m in order_methods(list(metrics), order):
        for kind in ("dense", "sparse"):
            r = result_of(metrics[m], split, kind)
            if r is not None:
                rows.append([m, kind] + [r.get(k) for k in METRIC_NAMES])
    if not rows:
        return f"_No dense or sparse results for {split}._\n"
    return markdown_table(["Method", "GT"] + [METRIC_HEADERS[k] for k in METRIC_NAMES], rows)


def region_table(metrics: Mapping[str, dict], split: str, gt_kind: str, order: Sequence[str] = ()) -> str:
    """Per-region RMSE and AbsRel (Fig. 6 of the paper as a table), with the number of
    images in which each region was scored."""
    rows = []
    for m in order_methods(list(metrics), order):
        r = result_of(metrics[m], split, gt_kind)
        if r is None:
            continue
        reg = r.get("regions", {})
        row = [m]
        for name in REGIONS:
            x = reg.get(name, {})
            row += [x.get("rmse"), x.get("abs_rel"), x.get("n_images", 0)]
        rows.append(row)
    if not rows:
        return f"_No per-region results for {split} / {gt_kind} GT._\n"
    headers = ["Method"] + [f"{h} {name}" for name in REGIONS for h in ("RMSE", "AbsRel", "n")]
    return markdown_table(headers, rows)


def region_significance_table(per_image: Mapping[str, Mapping], split: str, gt_kind: str,
                              pairs: Sequence[Sequence[str]], key: str = "abs_rel") -> str:
    """Where a method's gain sits (the paper's Fig. 5 as intervals): for each pair (A, B)
    present and each exposure region, the mean per-image difference of the region's ``key``,
    A - B, with its paired bootstrap 95% interval over the images in which the region has GT
    and over seeds, the t interval over the paired seeds, and the difference per sequence."""
    by_region = {region: seeded_runs(per_image, split, gt_kind, f"regions.{region}.{key}") for region in REGIONS}
    rows = []
    for a, b in (tuple(p) for p in pairs):
        for region in REGIONS:
            for _, _, d in compare_methods(by_region[region], [(a, b)]):
                rows.append([f"{a} - {b}", region, d.format(), d.format_seed_t(), str(d.images), d.format_sequences()])
    if not rows:
        return f"_No per-image region results of the compared variants on {split} / {gt_kind} GT._\n"
    return markdown_table([f"{METRIC_HEADERS[key]} difference", "region", "mean [95% interval]",
                           "t over the seeds [95%]", "images", "per sequence"], rows)


def enhancement_table(enhancement: Mapping) -> str:
    """The baselines stage's per-method means as a table."""
    methods = enhancement.get("methods", {})
    if not methods:
        return "_No enhancement results._\n"
    rows = [[m, v.get("psnr"), v.get("ssim"), v.get("under"), v.get("over"), v.get("mh_keep"), v.get("dark_lift")]
            for m, v in methods.items()]
    return markdown_table(["Method", "PSNR (dB)", "SSIM", "under share", "over share", "M_h keep share",
                           "dark lift (x)"], rows)


def protocol_summary(metrics: Mapping[str, dict], split: str, gt_kind: str) -> str:
    """One line stating the protocol of (split, gt_kind), or a warning when methods differ."""
    records = {}
    for m, data in metrics.items():
        r = result_of(data, split, gt_kind)
        if r is not None:
            p = {k: v for k, v in r["protocol"].items() if k not in ("method", "n_images")}
            records.setdefault(repr(sorted(p.items())), (p, []))[1].append(m)
    if not records:
        return ""
    if len(records) > 1:
        groups = "; ".join(f"{', '.join(ms)}: cap {p['cap_m']} m, scaling {p['median_scaling']}"
                           for p, ms in records.values())
        return f"**Warning: the methods were scored under different protocols** ({groups}).\n"
    p, _ = next(iter(records.values()))
    crop = "none" if p["crop"] is None else str(p["crop"])
    family = PROTOCOL_LABELS[p.get("name", "steps")]
    unscaled = "; also without median scaling (second table)" if p.get("unscaled") else ""
    return (
        f"Protocol: {family}; dataset {p['dataset']}, split {p['split']}, {p['gt_kind']} GT, valid "
        f"{p['min_depth_m']:g} < gt < {p['cap_m']:g} m, median scaling {'on' if p['median_scaling'] else 'off'}, "
        f"prediction resized ({p['resize']}) to GT size, crop {crop}, clip {'on' if p['clip'] else 'off'}, "
        f"mean of per-image metrics; regions from {p['region_source']}{unscaled}.\n"
    )


def protocol_label(metrics: Mapping[str, dict], split: str, gt_kind: str) -> str:
    """"STEPS protocol" / "md4all protocol" for (split, gt_kind), from the first method scored
    on it (:func:`protocol_summary` warns when methods differ); "no results" when none was."""
    for data in metrics.values():
        r = result_of(data, split, gt_kind)
        if r is not None:
            return f"{PROTOCOL_LABELS[r['protocol'].get('name', 'steps')].split(' (')[0]} protocol"
    return "no results"


def protocol_splits(metrics: Mapping[str, dict], name: str) -> list[str]:
    """The splits some method was scored on under protocol ``name`` ("steps" or "md4all"),
    in the order the metrics files list them."""
    found: list[str] = []
    for data in metrics.values():
        for split, by_kind in data.items():
            if split in found or not isinstance(by_kind, Mapping):
                continue
            records = [r["protocol"] for r in by_kind.values() if isinstance(r, Mapping) and "protocol" in r]
            if records and records[0].get("name", "steps") == name:
                found.append(split)
    return found


def unscaled_table(metrics: Mapping[str, dict], split: str, gt_kind: str, order: Sequence[str] = ()) -> str:
    """Table I shape without median scaling: the ``unscaled`` figures of a protocol that keeps
    them (md4all's), one row per method that has them."""
    rows = []
    for m in order_methods(list(metrics), order):
        r = result_of(metrics[m], split, gt_kind)
        if r is not None and "unscaled" in r:
            rows.append([m] + [r["unscaled"][k] for k in METRIC_NAMES] + [r["protocol"]["n_images"]])
    if not rows:
        return f"_No unscaled results for {split} / {gt_kind} GT._\n"
    return markdown_table(["Method"] + [METRIC_HEADERS[k] for k in METRIC_NAMES] + ["images"], rows)


# ----------------------------------------------------------------------------- figures

def colorize(values: np.ndarray, vmin: float, vmax: float, cmap: str = "magma",
             mask: np.ndarray | None = None) -> np.ndarray:
    """(H, W) values -> (H, W, 3) uint8 RGB through a matplotlib colour map; pixels outside
    ``mask`` are black."""
    v = np.clip((np.asarray(values, dtype=np.float64) - vmin) / max(vmax - vmin, 1e-12), 0, 1)
    rgb = (colormaps[cmap](v)[..., :3] * 255).round().astype(np.uint8)
    if mask is not None:
        rgb[~mask] = 0
    return rgb


def depth_to_rgb(depth: np.ndarray, cap_m: float, cmap: str = "magma") -> np.ndarray:
    """Colour-map a depth map (metres) as inverse depth (near = bright), the usual display,
    over [1 / cap_m, 1 / p5] so that the nearest 5 % saturate; unknown (<= 0) is black."""
    depth = np.asarray(depth, dtype=np.float64)
    known = depth > 0
    inv = np.where(known, 1.0 / np.maximum(depth, 1e-6), 0.0)
    hi = np.percentile(inv[known], 95) if known.any() else 1.0
    return colorize(inv, 1.0 / cap_m, max(hi, 1.0 / cap_m + 1e-6), cmap, known)


def error_to_rgb(pred: np.ndarray, gt: np.ndarray, protocol: DepthProtocol, name: str,
                 vmax: float = 0.5) -> np.ndarray:
    """Per-pixel abs_rel |gt - pred| / gt of the protocol-aligned prediction (same resize,
    median scale and clip as the numbers), at GT size; 0 .. ``vmax`` mapped dark to bright,
    pixels without valid GT black; with sparse GT (< 30 % valid) each point is drawn 3x3 (its
    neighbourhood's largest error). (H, W, 3) uint8."""
    aligned, mask, _ = align_prediction(pred, gt, protocol, name)
    err = np.zeros_like(aligned)
    gt = np.asarray(gt, dtype=np.float64)
    err[mask] = np.abs(gt[mask] - aligned[mask]) / gt[mask]
    if mask.mean() < 0.3:
        # sparse GT (LiDAR): thicken the points so that they show at figure size
        kernel = np.ones((3, 3), np.uint8)
        grown = cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)
        err = cv2.dilate(err.astype(np.float32), kernel).astype(np.float64)
        mask = grown
    return colorize(err, 0.0, vmax, "inferno", mask)


def image_grid(rows: Sequence[Sequence[tuple[str, np.ndarray | None]]], path: str | os.PathLike,
               title: str = "", cell_width: int = 256) -> None:
    """Save a grid of labelled images as a PNG, atomically.

    The cells are pasted into one mosaic (nearest-neighbour resize to a common cell size) and
    drawn as a single image with text labels: far cheaper than one matplotlib Axes per cell.

    Args:
        rows: rows of (label, (H, W, 3) uint8 RGB image or None for an empty cell).
        path: the PNG to write.
        title: figure title.
        cell_width: cell width in pixels; the height follows the first image's aspect.
    """
    n_rows = len(rows)
    n_cols = max((len(r) for r in rows), default=0)
    first = next((img for row in rows for _, img in row if img is not None), None)
    if n_rows == 0 or n_cols == 0 or first is None:
        raise ValueError(f"image_grid: nothing to draw for {path}")
    cw = int(cell_width)
    ch = max(1, int(round(cw * first.shape[0] / first.shape[1])))
    label_h, gap = 18, 4
    height = n_rows * (ch + label_h + gap)
    width = n_cols * (cw + gap)
    mosaic = np.full((height, width, 3), 255, dtype=np.uint8)
    for i, row in enumerate(rows):
        for j, (_, img) in enumerate(row):
            if img is None:
                continue
            if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                raise ValueError(f"image_grid: cell ({i}, {j}) of {path} must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
            y, x = i * (ch + label_h + gap) + label_h, j * (cw + gap)
            mosaic[y : y + ch, x : x + cw] = cv2.resize(img, (cw, ch), interpolation=cv2.INTER_NEAREST)
    dpi = 100
    top = 24 if title else 0
    fig = Figure(figsize=(width / dpi, (height + top) / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, height / (height + top)))
    ax.imshow(mosaic, interpolation="nearest")
    ax.set_axis_off()
    for i, row in enumerate(rows):
        for j, (label, _) in enumerate(row):
            ax.text(j * (cw + gap) + 2, i * (ch + label_h + gap) + label_h - 4, label, fontsize=8, va="bottom")
    if title:
        fig.text(0.01, 1 - 4 / (height + top), title, fontsize=10, va="top")
    with io.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)

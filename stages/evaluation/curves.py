"""Learning curves of training runs, read from their DVCLive histories: the figure, and the
table that says whether each run's validation curve has flattened.

A run is a DVCLive folder (``<run>/dvclive``, as :mod:`stages.dag.train` writes it); runs are
given as ``{variant: {seed: live_dir}}`` so that the seeds of one variant share a colour (seed
None for a run outside the seed matrix, such as the day prior).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping

from stages import io
from stages.training.tracking import read_history

#: the first of these a run has logged is drawn (validation AbsRel for depth runs)
CURVE_METRICS = ("val/abs_rel", "val/loss", "train/loss")
#: a curve has flattened when its last two validations differ by at most this share
FLAT_TOLERANCE = 0.02
#: one line style per seed, in the order the seeds first appear (dotted, ":", is the
#: learning-rate drops' vertical lines)
SEED_STYLES = ("-", "--", "-.", (0, (4, 1, 1, 1, 1, 1)))
#: the learning rate whose drops the figure marks: the depth and pose nets' group of a night run,
#: else the generator's (the only group of the day prior, the SIE and the denoiser)
LR_METRICS = ("lr/G/depth_pose", "lr/G")


def first_history(live_dir: str | os.PathLike, metrics: tuple[str, ...] = CURVE_METRICS
                  ) -> tuple[str, list[tuple[int, float]]] | None:
    """(metric, [(step, value), ...]) of the first of ``metrics`` the run logged, else None."""
    for metric in metrics:
        try:
            return metric, read_history(live_dir, metric)
        except FileNotFoundError:
            continue
    return None


def lr_drops(live_dir: str | os.PathLike, metrics: tuple[str, ...] = LR_METRICS) -> list[tuple[int, float]]:
    """Where the run's learning rate fell from one plateau to another (the first of ``metrics``
    it logged), as ``[(step, new / old), ...]``: ``step`` is the last logged step at the old
    rate, which is the schedule's milestone when ``log_every`` divides it (the default
    profile's); [] when the run logged no rate or the rate never stepped down. Warm-up rises
    are not drops, and neither is a rate that decays at every log (a cosine schedule): a drop
    needs the same rate at the log before it (or none before) and at the log after it (or none
    after)."""
    for metric in metrics:
        try:
            history = read_history(live_dir, metric)
        except FileNotFoundError:
            continue
        rates = [v for _, v in history]
        drops = []
        for i in range(len(history) - 1):
            (s0, v0), v1 = history[i], rates[i + 1]
            plateau_before = i == 0 or rates[i - 1] == v0
            plateau_after = i + 2 >= len(rates) or rates[i + 2] == v1
            if 0 < v1 < v0 and plateau_before and plateau_after:
                drops.append((s0, v1 / v0))
        return drops
    return []


def draw_curves(live_dirs: Mapping[str, Mapping[int, Path]], path: str | os.PathLike, title: str = "",
                metrics: tuple[str, ...] = CURVE_METRICS):
    """One panel: each run's first logged metric of ``metrics`` against the step, one colour
    per variant and one line style per seed (the same style for a seed in every variant, named
    in the legend when there are several seeds), and a dotted grey line where a run's learning
    rate fell (:func:`lr_drops`, labelled with the factor). Saves ``path`` (PNG, atomically) and
    returns the figure."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    fig = Figure(figsize=(8.0, 3.4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    seeds = list(dict.fromkeys(seed for by_seed in live_dirs.values() for seed in by_seed if seed is not None))
    style = {seed: SEED_STYLES[k % len(SEED_STYLES)] for k, seed in enumerate(seeds)}
    drawn = set()
    handles = []
    drops: dict[int, set[float]] = {}  # step -> the factors of the runs whose rate fell there
    for i, (variant, by_seed) in enumerate(live_dirs.items()):
        labelled = False
        for seed, live in by_seed.items():
            found = first_history(live, metrics)
            if found is None:
                continue
            metric, history = found
            steps, values = zip(*history)
            ax.plot(steps, values, color=f"C{i % 10}", ls=style.get(seed, "-"), alpha=0.85, marker="o", ms=2.5, lw=1.2)
            if not labelled:
                handles.append(Line2D([], [], color=f"C{i % 10}", marker="o", ms=2.5, label=f"{variant} ({metric})"))
                labelled = True
            drawn.add(metric)
            for step, factor in lr_drops(live):
                drops.setdefault(step, set()).add(round(factor, 3))
    for step, factors in sorted(drops.items()):
        ax.axvline(step, color="0.55", ls=":", lw=1.0, zorder=0)
        # at the foot of the line: the legend takes the top corners
        ax.annotate("lr x" + "/".join(f"{f:g}" for f in sorted(factors)), (step, 0.0), xycoords=("data", "axes fraction"),
                    xytext=(2, 2), textcoords="offset points", ha="left", va="bottom", fontsize=7, color="0.3",
                    bbox={"boxstyle": "square,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.8})
    ax.set_xlabel("step")
    ax.set_ylabel(" / ".join(sorted(drawn)) or "nothing logged")
    if title:
        ax.set_title(title, fontsize=10)
    if drawn:
        if len(seeds) > 1:
            handles += [Line2D([], [], color="0.25", ls=style[seed], label=f"seed {seed}") for seed in seeds]
        # beside the panel, not over the curves
        ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    with io.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return fig


def flattening(history: list[tuple[int, float]], tolerance: float = FLAT_TOLERANCE) -> dict | None:
    """The last two points of a validation curve and whether they agree within
    ``tolerance`` (relative to the earlier one); None with fewer than two points.

    Returns:
        {"steps": (s_prev, s_last), "values": (v_prev, v_last), "change": (v_last - v_prev) /
        |v_prev|, "flat": bool}.
    """
    if len(history) < 2:
        return None
    (s0, v0), (s1, v1) = history[-2], history[-1]
    change = (v1 - v0) / abs(v0) if v0 else float("inf")
    return {"steps": (s0, s1), "values": (v0, v1), "change": change, "flat": abs(change) <= tolerance}


def flattening_table(live_dirs: Mapping[str, Mapping[int, Path]], metrics: tuple[str, ...] = CURVE_METRICS,
                     tolerance: float = FLAT_TOLERANCE) -> str:
    """Markdown: per run, the metric, its last two validations, their relative change and
    "yes" when it is within ``tolerance``."""
    from stages.evaluation.tables_and_figures import fmt, markdown_table

    rows = []
    for variant, by_seed in live_dirs.items():
        for seed, live in by_seed.items():
            found = first_history(live, metrics)
            flat = flattening(found[1], tolerance) if found else None
            if flat is None:
                rows.append([variant, "-" if seed is None else seed, found[0] if found else "-", "-", "-", "-", "fewer than 2 points"])
                continue
            (s0, s1), (v0, v1) = flat["steps"], flat["values"]
            rows.append([variant, "-" if seed is None else seed, found[0], f"{fmt(v0)} (step {s0})", f"{fmt(v1)} (step {s1})",
                         f"{100 * flat['change']:+.1f}%", "yes" if flat["flat"] else "no"])
    if not rows:
        return "_No training curves found._\n"
    return markdown_table(["Run", "seed", "metric", "second-last", "last", "change",
                           f"flattened (within {100 * tolerance:g}%)"], rows)

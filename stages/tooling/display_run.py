"""The display cell of the training notebooks: a run's summary and its learning curves, read
from the DVCLive layout :class:`stages.training.tracking.DvcLiveLogger` writes. Kept apart from
:mod:`stages.tooling.display` so that the notebooks of stages that train nothing do not depend
on the training package.
"""
from __future__ import annotations

import os
from pathlib import Path

from stages.training.tracking import read_history


def plot_history(live_dir: str | os.PathLike, group: str = "train", max_panels: int = 6):
    """A matplotlib figure with one panel per metric logged under ``group`` (e.g. "train",
    "val"), for the stage notebooks; None when nothing was logged under it."""
    import matplotlib.pyplot as plt

    folder = Path(live_dir) / "plots" / "metrics" / group
    paths = sorted(folder.glob("*.tsv"))[:max_panels] if folder.is_dir() else []
    if not paths:
        return None
    fig, axes = plt.subplots(1, len(paths), figsize=(3.2 * len(paths), 2.6), squeeze=False)
    for ax, path in zip(axes[0], paths):
        steps, values = zip(*read_history(live_dir, f"{group}/{path.stem}"))
        ax.plot(steps, values)
        ax.set_title(f"{group}/{path.stem}", fontsize=9)
        ax.set_xlabel("step")
    fig.tight_layout()
    return fig


#: The metric groups :func:`show_run` draws, one figure each: losses under ``train``,
#: validation metrics under ``val`` (the learning rates under ``lr`` are in ``dvc plots``).
CURVE_GROUPS = ("train", "val")


def show_run(out_dir: str | os.PathLike) -> None:
    """The display cell of the training notebooks: a run's ``summary.json`` pretty-printed and
    its learning curves (one :func:`plot_history` figure per group of :data:`CURVE_GROUPS` that
    ``out_dir/dvclive`` holds), shown with IPython's rich display. Returns None (no ``Out[]``
    line); a missing summary raises FileNotFoundError naming it."""
    import json

    import matplotlib.pyplot as plt
    from IPython.display import display

    summary = Path(out_dir) / "summary.json"
    if not summary.is_file():
        raise FileNotFoundError(f"nothing to show: {summary} does not exist")
    print(json.dumps(json.loads(summary.read_text()), indent=1))
    for group in CURVE_GROUPS:
        figure = plot_history(Path(out_dir) / "dvclive", group)
        if figure is not None:
            display(figure)
            # closed once shown: the inline backend would draw every open figure again at the
            # end of the cell
            plt.close(figure)

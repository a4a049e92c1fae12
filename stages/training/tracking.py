"""Metric logging for the training engine (rank 0 only), with DVCLive as the default backend.

Layout written by :class:`DvcLiveLogger` under ``<out_dir>/dvclive/``::

    metrics.json                      latest value of every metric and the step (``dvc metrics``)
    plots/metrics/train/<loss>.tsv    "step<TAB><loss>" rows (``dvc plots show``)
    plots/metrics/lr/<opt>.tsv        learning rate of each optimiser (and param group)
    plots/metrics/val/<metric>.tsv    validation metrics

The step axis is the engine's completed-step count. On resume, rows logged after the
checkpoint being resumed (the job died before it could checkpoint them) are removed first, so
the continued run appends to a history that matches an uninterrupted one instead of
repeating steps. ``dvcyaml=None`` (default) writes no dvc.yaml: inside the pipeline the
project's dvc.yaml declares ``<out_dir>/dvclive/plots/metrics`` as plots (x: step).
"""
from __future__ import annotations

import csv
import io as _stdio
import logging
import os
from pathlib import Path
from typing import Mapping, Protocol

from stages import io

log = logging.getLogger(__name__)


class MetricLogger(Protocol):
    """What the engine calls; ``start(resume_step)`` gets None for a fresh run."""

    def start(self, resume_step: int | None) -> None: ...

    def log(self, values: Mapping[str, float], step: int) -> None: ...

    def end(self) -> None: ...


class NullLogger:
    """Logs nothing (non-zero ranks, or ``logger="none"``)."""

    def start(self, resume_step: int | None) -> None:
        pass

    def log(self, values: Mapping[str, float], step: int) -> None:
        pass

    def end(self) -> None:
        pass


def truncate_history(live_dir: str | os.PathLike, last_step: int) -> int:
    """Drop rows with ``step > last_step`` from every TSV/CSV under ``live_dir/plots/metrics``.
    Returns how many rows were removed."""
    root = Path(live_dir) / "plots" / "metrics"
    removed = 0
    if not root.is_dir():
        return 0
    for path in sorted(root.rglob("*")):
        if path.suffix not in (".tsv", ".csv") or not path.is_file():
            continue
        delim = "\t" if path.suffix == ".tsv" else ","
        with open(path, newline="", encoding="utf-8") as fobj:
            rows = list(csv.DictReader(fobj, delimiter=delim))
            fieldnames = list(rows[0].keys()) if rows else None
        if not rows or "step" not in fieldnames:
            continue
        keep = [r for r in rows if int(float(r["step"])) <= last_step]
        if len(keep) == len(rows):
            continue
        removed += len(rows) - len(keep)
        buf = _stdio.StringIO()
        writer = csv.DictWriter(buf, fieldnames, delimiter=delim, lineterminator=os.linesep)
        writer.writeheader()
        writer.writerows(keep)
        io.write_text(path, buf.getvalue())
    return removed


def read_history(live_dir: str | os.PathLike, name: str) -> list[tuple[int, float]]:
    """``[(step, value), ...]`` of metric ``name`` (e.g. "train/loss") as logged."""
    path = Path(live_dir) / "plots" / "metrics" / f"{name}.tsv"
    if not path.is_file():
        raise FileNotFoundError(f"no history for metric '{name}': {path}")
    with open(path, newline="", encoding="utf-8") as fobj:
        rows = list(csv.DictReader(fobj, delimiter="\t"))
    col = os.path.basename(name)
    return [(int(r["step"]), float(r[col])) for r in rows]


class DvcLiveLogger:
    """DVCLive backend. ``live_dir``: usually ``<out_dir>/dvclive``."""

    def __init__(self, live_dir: str | os.PathLike, dvcyaml: str | None = None,
                 report: str | None = None):
        self.live_dir = Path(live_dir)
        self.dvcyaml, self.report = dvcyaml, report
        self._live = None

    def start(self, resume_step: int | None) -> None:
        from dvclive import Live  # imported lazily: it pulls in dvc, which costs ~0.5 s

        if resume_step is not None:
            n = truncate_history(self.live_dir, resume_step)
            if n:
                log.info("dvclive: dropped %d rows logged after step %d (not checkpointed)",
                         n, resume_step)
        self._live = Live(dir=str(self.live_dir), resume=resume_step is not None,
                          save_dvc_exp=False, dvcyaml=self.dvcyaml, report=self.report)

    def log(self, values: Mapping[str, float], step: int) -> None:
        if self._live is None:
            raise RuntimeError("DvcLiveLogger.log called before start()")
        self._live.step = step
        for name, value in values.items():
            self._live.log_metric(name, float(value))
        self._live.make_summary()

    def end(self) -> None:
        if self._live is not None:
            self._live.end()
            self._live = None

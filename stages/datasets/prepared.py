"""What the ``prepare_*`` stages (nuScenes, RobotCar, CARLA-EPE) share: the stored-size check,
the split lists they collect while writing sequences, and the closing writes that turn a
folder of frames into a dataset (split files, ``prepare.json``, ``dataset.json``, then the
build marker removed; see :func:`stages.datasets.schema.reset_dataset_dir`)."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from stages import io
from stages.config import ConfigError, to_dict
from stages.datasets import schema

# the depth network downsamples by 2^5
NETWORK_STRIDE = 32


def check_stored_size(cfg: Any, section: str, keys: Sequence[str] = ("width", "height")) -> None:
    """Raise ConfigError naming ``section.key`` when a stored size is not a multiple of 32."""
    for key in keys:
        value = getattr(cfg, key)
        if value % NETWORK_STRIDE:
            raise ConfigError(f"{section}.{key}: {value} must be a multiple of {NETWORK_STRIDE} "
                              "(the depth network downsamples by 32)")


def K_tuple(K: np.ndarray) -> tuple[tuple[float, ...], ...]:
    """A (3, 3) intrinsics array as the nested float tuple :class:`schema.SequenceMeta` holds."""
    return tuple(tuple(float(v) for v in row) for row in np.asarray(K))


class SplitLists:
    """The five split lists of a dataset being written, filled sequence by sequence.

    Training splits list the interior frames only: a training sample is a triplet
    (frames -1, 0, +1), so the first and last frame of a sequence cannot be a target.
    """

    def __init__(self, extra: Sequence[str] = ()) -> None:
        """``extra``: split names beyond the schema's five (a second protocol's test lists)."""
        self.entries: dict[str, list[tuple[str, str]]] = {name: [] for name in (*schema.SPLITS, *extra)}

    def add_train(self, condition: str, seq: str, frames: Sequence[str]) -> None:
        """``frames`` of sequence ``seq`` in time order; adds ``frames[1:-1]`` to ``<condition>_train``."""
        self.add(f"{condition}_train", seq, frames[1:-1])

    def add(self, split: str, seq: str, frames: Iterable[str]) -> None:
        if split not in self.entries:
            raise ValueError(f"unknown split {split!r}; the schema has {list(self.entries)}")
        self.entries[split] += [(seq, f) for f in frames]

    def counts(self) -> dict[str, int]:
        return {k: len(v) for k, v in self.entries.items()}


def finish_prepared(out: Path, cfg: Any, splits: SplitLists, summary: dict, source: str, notes: str,
                    start: float) -> dict:
    """Close a prepared dataset at ``out``: write the split files, ``prepare.json`` (the config
    and the summary) and ``dataset.json``, then mark the build finished.

    Args:
        out: the folder returned by :func:`schema.reset_dataset_dir`.
        cfg: the stage config dataclass: ``name``, ``width`` and ``height`` (stored pixels)
            and ``depth_cap_m`` (metres) go into ``dataset.json``.
        splits: the split lists collected while writing.
        summary: stage-specific summary items (sequence and frame counts, held-out parts,
            what was skipped); the dataset path, split counts, stored size and seconds are added.
        source, notes: the dataset's origin and how it was converted, for ``dataset.json``.
        start: ``time.time()`` at the start of the stage.

    Returns:
        The full summary, as written to ``prepare.json``.
    """
    for name, split_entries in splits.entries.items():
        schema.write_split(out, name, split_entries)
    full = {"dataset": str(out), **summary, "splits": splits.counts(), "size": [cfg.width, cfg.height],
            "seconds": round(time.time() - start, 2)}
    io.write_json(out / "prepare.json", {"config": to_dict(cfg), "summary": full})
    schema.write_dataset_info(out, schema.DatasetInfo(name=cfg.name, source=source, height=cfg.height, width=cfg.width,
                                                      depth_cap_m=cfg.depth_cap_m, notes=notes))
    schema.finish_dataset_dir(out)
    return full

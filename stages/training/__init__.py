"""One training engine for every trained stage: see :mod:`stages.training.engine` for the
loop, :mod:`stages.training.task` for what a method implements, :mod:`stages.training.data`
for the data order, :mod:`stages.training.checkpoint` for the files.

The names below are imported on first use (PEP 562), so that a light reader of one submodule
(the report's learning curves: :func:`stages.training.tracking.read_history`) does not pull in
the engine and the depth nets."""
from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "CheckpointError": "checkpoint", "load_checkpoint": "checkpoint", "load_weights": "checkpoint",
    "save_checkpoint": "checkpoint",
    "build_eval_loader": "data", "build_loader": "data", "to_device": "data",
    "NonFiniteLossError": "engine", "TrainConfig": "engine", "Trainer": "engine", "lr_factor": "engine",
    "seed_everything": "engine",
    "Task": "task", "TaskBase": "task",
    "DvcLiveLogger": "tracking", "NullLogger": "tracking", "read_history": "tracking",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))

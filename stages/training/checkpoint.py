"""Checkpoint files of the training engine: atomic save, safe load, compatibility checks, RNG
capture.

A training checkpoint (``checkpoints/last.pt``) is a dict readable with
``torch.load(path, weights_only=True)``::

    format        "nightsteps-train/1"
    kind          "last" (full training state) or "best" (weights for model selection)
    step          completed optimiser iterations (the next step to run)
    modules       {name: state_dict} for every module of the task, frozen ones included
    optimizers    {name: optimizer.state_dict()}          ("last" only)
    scaler        GradScaler state or None                ("last" only)
    ranks         [{"rng": ..., "extra": task.extra_state(), "bad_steps": int}, ...] per rank
    log_window    running sums of the losses since the last log ("last" only)
    last_results  {"val_metrics": latest validation or None, "losses": latest logged loss
                  means} ("last" only; what a resume with no step left reports)
    best          {"metric": name, "mode": "min"|"max", "value": float, "step": int,
                  "validation": {"images": n, ...the Trainer's val_settings} or None} or None
    config        the TrainConfig as plain data
    task          the task's hparams() (compared on resume)
    world_size    number of processes that trained it
    metrics       validation metrics at this step ("best" only)

Learning-rate schedules are a pure function of the step, so no scheduler state is stored.
"""
from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from torch import nn

from stages.config import InputError
from stages.io import atomic_path, load_torch

FORMAT = "nightsteps-train/1"


class CheckpointError(InputError, RuntimeError):
    """A checkpoint is missing, unreadable, or does not fit the run; the message names the file."""


def save_checkpoint(path: str | os.PathLike, state: Mapping[str, Any]) -> Path:
    """Write ``state`` to ``path`` atomically: a temporary file beside it, flushed to disk, then
    renamed, so a crash at any moment leaves either the old file or the new one."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fobj:
            torch.save(dict(state), fobj)
            fobj.flush()
            os.fsync(fobj.fileno())
    return path


def safe_torch_load(path: str | os.PathLike) -> Any:
    """:func:`stages.io.load_torch` (weights only, one-line errors naming the file) raising
    :class:`CheckpointError`; a missing file is named as a missing checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    return load_torch(path, CheckpointError)


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` onto the CPU (``weights_only``)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    state = safe_torch_load(path)
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"{path} is not a nightsteps training checkpoint "
                              f"(format {found!r}, expected {FORMAT!r})")
    return state


def module_mismatches(saved: Mapping[str, torch.Tensor], module: nn.Module, name: str) -> list[str]:
    """Differences between a saved state dict and ``module``: missing / unexpected keys and
    shape changes, one line each (empty when it loads strictly)."""
    current = module.state_dict()
    out = []
    for key in sorted(set(current) - set(saved)):
        out.append(f"{name}.{key}: in the model but not in the checkpoint")
    for key in sorted(set(saved) - set(current)):
        out.append(f"{name}.{key}: in the checkpoint but not in the model")
    for key in sorted(set(saved) & set(current)):
        a, b = saved[key], current[key]
        if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.shape != b.shape:
            out.append(f"{name}.{key}: shape {tuple(a.shape)} in the checkpoint, "
                       f"{tuple(b.shape)} in the model")
    return out


def _fail(path: Path, problems: list[str]) -> None:
    shown = problems[:12]
    more = f"\n  ... and {len(problems) - len(shown)} more" if len(problems) > len(shown) else ""
    raise CheckpointError(f"cannot resume from {path}: it does not match this run:\n  "
                          + "\n  ".join(shown) + more)


def check_compatible(path: str | os.PathLike, state: Mapping[str, Any],
                     modules: Mapping[str, nn.Module], optimizer_names: list[str] | None,
                     config: Mapping[str, Any], resume_keys: tuple[str, ...],
                     task_hparams: Mapping[str, Any], world_size: int) -> None:
    """Raise :class:`CheckpointError` listing every mismatch between ``state`` and this run.

    ``resume_keys``: the TrainConfig keys whose change would make the continued run differ
    from an uninterrupted one; other keys (max_steps, logging cadence, device) may change.
    ``optimizer_names``: None skips the optimiser check (loading weights only).
    """
    path = Path(path)
    problems: list[str] = []
    saved_modules = state.get("modules", {})
    for name in sorted(set(modules) - set(saved_modules)):
        problems.append(f"module '{name}' is not in the checkpoint (it has {sorted(saved_modules)})")
    for name in sorted(set(saved_modules) - set(modules)):
        problems.append(f"the checkpoint has module '{name}' that this task does not")
    for name in sorted(set(modules) & set(saved_modules)):
        problems.extend(module_mismatches(saved_modules[name], modules[name], name))
    if optimizer_names is not None:
        saved_opts = sorted(state.get("optimizers", {}))
        if saved_opts != sorted(optimizer_names):
            problems.append(f"optimisers {saved_opts} in the checkpoint, {sorted(optimizer_names)} here")
    saved_cfg = state.get("config", {})
    for key in resume_keys:
        if key in config and saved_cfg.get(key) != config[key]:
            problems.append(f"engine.{key}: {saved_cfg.get(key)!r} in the checkpoint, "
                            f"{config[key]!r} now")
    saved_task = state.get("task", {})
    for key in sorted(set(saved_task) | set(task_hparams)):
        if saved_task.get(key) != task_hparams.get(key):
            problems.append(f"task hparam {key}: {saved_task.get(key)!r} in the checkpoint, "
                            f"{task_hparams.get(key)!r} now")
    saved_ws = state.get("world_size", 1)
    if optimizer_names is not None and saved_ws != world_size:
        problems.append(f"trained with world size {saved_ws}, resumed with {world_size} "
                        "(the global batch and data order would change)")
    if problems:
        _fail(path, problems)


def load_weights(path: str | os.PathLike, modules: Mapping[str, nn.Module],
                 strict: bool = True, state: Mapping[str, Any] | None = None) -> dict:
    """Load module weights from a training checkpoint (``last.pt`` or ``best.pt``) into
    ``modules`` (only the names given; other saved modules are ignored). Returns the
    checkpoint's metadata (step, best, config, metrics) without the tensors.

    ``state``: what :func:`load_checkpoint` already read from ``path`` (read here when None),
    so that a caller that inspects the checkpoint first reads the file once.

    Raises:
        CheckpointError: naming the file and each missing module or shape mismatch.
    """
    path = Path(path)
    state = load_checkpoint(path) if state is None else state
    saved = state.get("modules", {})
    problems = [f"module '{n}' is not in the checkpoint (it has {sorted(saved)})"
                for n in modules if n not in saved]
    if strict:
        for n, m in modules.items():
            if n in saved:
                problems.extend(module_mismatches(saved[n], m, n))
    if problems:
        raise CheckpointError(f"cannot load weights from {path}:\n  " + "\n  ".join(problems))
    for n, m in modules.items():
        m.load_state_dict(saved[n], strict=strict)
    return {k: v for k, v in state.items() if k in ("step", "kind", "best", "config", "task", "metrics")}


# ----------------------------------------------------------------------------- RNG states

def capture_rng() -> dict:
    """The torch (CPU and every CUDA device), numpy and python global RNG states, as plain
    tensors / numbers so ``weights_only`` loading accepts them."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    version, words, gauss_next = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "gauss": float(gauss)},
        "python": {"version": version, "words": list(words), "gauss_next": gauss_next},
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }
    return state


def restore_rng(state: Mapping[str, Any]) -> None:
    """Inverse of :func:`capture_rng`."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["gauss"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["words"]), p["gauss_next"]))
    cuda = state.get("cuda") or []
    if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)

"""The one training loop every trained stage uses (day prior, MD2 / HE / RNW baselines, SIE
pretraining, STEPS).

Interface::

    cfg = build(TrainConfig, params["train_day"]["engine"], "train_day.engine")
    seed_everything(cfg.seed)                    # before building the networks
    task = MyTask(...)                           # a stages.training.task.TaskBase subclass
    trainer = Trainer(task, cfg, out_dir, train_dataset, val_dataset, resume=True)
    summary = trainer.fit()                      # small dict, see Trainer.fit

Writes under ``out_dir``::

    checkpoints/last.pt    full training state every ``ckpt_every`` steps and at the end
    checkpoints/best.pt    weights at the best ``task.selection_metric`` on the val split
    dvclive/               metrics.json and plots/metrics/{train,lr,val}/*.tsv (rank 0)

Units: the primary unit is the *step* (one optimiser iteration of each optimiser on one
batch of ``batch_size`` samples per process); ``max_steps``, ``ckpt_every``, ``val_every``,
``log_every``, ``step_at`` and ``warmup_steps`` all count steps. An epoch is
``len(train_dataset) / (batch_size * world_size)`` steps; a schedule given in epochs (the
release halves the lr at epoch 15 of 30) is converted by the stage: ``step_at = [15 *
steps_per_epoch]``. Skipped (non-finite) steps still consume their batch and count.

Resume: ``resume=True`` continues from ``out_dir/checkpoints/last.pt`` when it exists (and
starts fresh otherwise); ``resume=<path>`` requires that file. A fresh start
(``resume=False``, or True with no last.pt) deletes any ``last.pt`` / ``best.pt`` left in
``out_dir`` by an earlier run. For an unchanged config the
resumed run ends with exactly the weights of an uninterrupted run: weights, optimiser
states, GradScaler, every rank's RNG states and task extra state, the running log window
and the best-so-far are restored, the data order is a function of the step (see
:mod:`stages.training.data`), and validation runs with the RNG states set aside. Config keys
that would change the trajectory (:attr:`TrainConfig.RESUME_KEYS`, plus ``max_steps`` under
the cosine schedule), the task's ``hparams()``, module names and shapes, optimiser names and
the world size must match; anything else (``max_steps``, cadence, ``device``,
``num_workers``) may change. The best-so-far is only comparable on one validation set: it
carries the set's size and the ``val_settings`` given, and a resume on another set drops it
(best.pt is replaced at the next validation); a best.pt written after last.pt (a kill
between the two saves) is kept with its record. A resume with no step left reports the
finished run's last validation and loss means, stored in last.pt.

Non-finite losses: the step is skipped and logged; after ``max_bad_steps`` consecutive
skipped steps :class:`NonFiniteLossError` names the loss, its value and the step. No
checkpoint is written while a streak of skipped steps is running, so ``last.pt`` stays the
last good one.

Precision and devices: ``device`` "cpu" | "cuda" | "auto"; ``amp`` runs ``training_step``
under autocast, bfloat16 on CPU, float16 with a GradScaler on CUDA (losses are
backpropagated outside autocast; the camera geometry stays float32,
:func:`stages.depth.geometry.float32_geometry`); on a CPU without native bfloat16 it is
refused (oneDNN would emulate it, slower than float32). ``deterministic`` asks torch for deterministic
algorithms (warn-only: CUDA grid_sample backward has no deterministic kernel) and disables
the cuDNN autotuner.

Distributed: launched with torchrun (``WORLD_SIZE`` > 1), each process trains on its slice of
every global batch, trainable modules are wrapped in DistributedDataParallel (frozen ones are
not), gradients are averaged across ranks so all ranks hold identical weights, rank 0 alone
validates, logs and writes checkpoints (barriers around each save).
"""
from __future__ import annotations

import contextlib
import logging
import math
import os
import random
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Iterator, Mapping

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from tqdm.auto import tqdm

from stages.config import ConfigError, to_dict
from stages.training import distributed as dist_utils
from stages.training.checkpoint import (FORMAT, CheckpointError, capture_rng, check_compatible,
                                        load_checkpoint, restore_rng, save_checkpoint)
from stages.training.batchnorm import recalibrated_batchnorm
from stages.training.data import (build_calibration_loader, build_eval_loader, build_loader, clone_tensors,
                                  describe_dataset, tensor_bytes, to_device)
from stages.training.streams import stream_seed
from stages.training.task import Task
from stages.training.tracking import DvcLiveLogger, MetricLogger, NullLogger

log = logging.getLogger(__name__)

#: the largest validation set kept in memory between validations (Trainer._validation_batches):
#: the default profile's 100 night_val frames (64x192 with their day views, GT and regions at
#: 96x320) take about 83 MiB; a paper-size validation set that does not fit is read from disk at
#: every validation, as before
VALIDATION_CACHE_BYTES = 512 * 2**20


def set_deterministic_algorithms(mode: bool, warn_only: bool) -> None:
    """``torch.use_deterministic_algorithms(mode, warn_only=warn_only)`` for eager code.

    The public call also imports ``torch._inductor.config``, only to set the compiler's own
    flag: 2.5-4 s per process on a 2-core host, a large share of a short training stage
    (docs/performance.md). This project never compiles, so unless inductor is already loaded
    (someone compiled in this process) only the eager flag is set; the kernels chosen are the
    same either way.
    """
    if "torch._inductor.config" in sys.modules:
        torch.use_deterministic_algorithms(mode, warn_only=warn_only)
    else:
        torch._C._set_deterministic_algorithms(mode, warn_only=warn_only)


@dataclass(frozen=True)
class TrainConfig:
    """Settings of the training loop (one ``train`` mapping per trained stage)."""

    seed: int = field(default=1024, metadata={"min": 0, "help": "seeds data order, per-sample "
                                              "randomness and the training RNG streams"})
    max_steps: int = field(default=1000, metadata={"gt": 0, "help": "optimiser iterations in total"})
    batch_size: int = field(default=4, metadata={"gt": 0, "help": "samples per step per process"})
    num_workers: int = field(default=0, metadata={"min": 0, "help": "DataLoader worker processes"})
    optimizer: str = field(default="adam", metadata={"choices": ("adam", "adamw"),
                                                     "help": "adam: L2 weight decay; adamw: decoupled"})
    lr: float = field(default=1e-4, metadata={"gt": 0, "help": "base learning rate (a param group "
                                              "may set its own)"})
    weight_decay: float = field(default=0.0, metadata={"min": 0, "help": "default weight decay"})
    betas: tuple[float, float] = field(default=(0.9, 0.999), metadata={"min": 0, "max": 0.999999,
                                                                       "help": "Adam betas"})
    schedule: str = field(default="constant", metadata={"choices": ("constant", "step", "cosine"),
                                                        "help": "learning-rate schedule"})
    step_at: tuple[int, ...] = field(default=(), metadata={"gt": 0, "help": "schedule=step: steps "
                                                           "at which the lr is multiplied by gamma"})
    gamma: float = field(default=0.5, metadata={"gt": 0, "help": "schedule=step: factor per milestone"})
    warmup_steps: int = field(default=0, metadata={"min": 0, "help": "linear warm-up steps "
                                                   "(any schedule)"})
    min_lr_ratio: float = field(default=0.0, metadata={"min": 0, "max": 1,
                                                       "help": "schedule=cosine: final lr / base lr"})
    grad_clip: float = field(default=0.0, metadata={"min": 0, "help": "max gradient L2 norm per "
                                                    "optimiser; 0 = off"})
    ckpt_every: int = field(default=500, metadata={"gt": 0, "help": "steps between last.pt saves"})
    val_every: int = field(default=0, metadata={"min": 0, "help": "steps between validations; "
                                                "0 = only at the end"})
    val_batch_size: int = field(default=0, metadata={"min": 0, "help": "0 = batch_size"})
    log_every: int = field(default=10, metadata={"gt": 0, "help": "steps between logged means"})
    device: str = field(default="auto", metadata={"choices": ("cpu", "cuda", "auto")})
    amp: bool = field(default=False, metadata={"help": "autocast: bfloat16 on CPU, float16 + "
                                               "GradScaler on CUDA"})
    deterministic: bool = field(default=True, metadata={"help": "deterministic torch algorithms"})
    max_bad_steps: int = field(default=5, metadata={"gt": 0, "help": "consecutive non-finite steps "
                                                    "before failing"})
    ema_decay: float = field(default=0.0, metadata={"min": 0, "max": 0.9999, "help": "exponential moving "
                             "average of the trained weights, validated and saved as best.pt; 0 = off"})
    redraw_stream: str = field(default="", metadata={"choices": ("", "order", "sample", "step"), "help":
                               "the A/A arm's one random stream drawn from another seed (stages/training/streams.py); "
                               "'' = every stream from seed"})
    bn_recalibration_batches: int = field(default=0, metadata={"min": 0, "help": "before each validation, "
                                          "BatchNorm statistics re-estimated on this many fixed training batches "
                                          "(precise BN, saved with best.pt; tasks with a batchnorm_inputs hook); "
                                          "0 = training's running averages"})

    # keys whose change would make a resumed run differ from an uninterrupted one
    RESUME_KEYS: ClassVar[tuple[str, ...]] = (
        "seed", "batch_size", "optimizer", "lr", "weight_decay", "betas", "schedule", "step_at",
        "gamma", "warmup_steps", "min_lr_ratio", "grad_clip", "amp", "ema_decay")

    def validate(self, section: str) -> None:
        if list(self.step_at) != sorted(set(self.step_at)):
            raise ConfigError(f"{section}.step_at: {list(self.step_at)} must be strictly increasing")
        if self.schedule == "step" and not self.step_at:
            raise ConfigError(f"{section}.step_at: schedule 'step' needs at least one milestone")
        if self.warmup_steps >= self.max_steps:
            raise ConfigError(f"{section}.warmup_steps: {self.warmup_steps} must be below "
                              f"max_steps ({self.max_steps})")

    def resume_keys(self) -> tuple[str, ...]:
        # redraw_stream only when set: checkpoints written before the key existed hold none
        return (self.RESUME_KEYS + (("max_steps",) if self.schedule == "cosine" else ())
                + (("redraw_stream",) if self.redraw_stream else ()))


class NonFiniteLossError(RuntimeError):
    """Too many consecutive steps had a NaN/inf loss (or gradient)."""


def lr_factor(cfg: TrainConfig, step: int) -> float:
    """Multiplier of each param group's base lr at ``step`` (0-based): linear warm-up
    ``(step + 1) / warmup_steps`` for the first ``warmup_steps`` steps, times the schedule:
    constant 1; step ``gamma ** (number of milestones <= step)``; cosine from 1 at the end of
    warm-up to ``min_lr_ratio`` at ``max_steps``."""
    warm = (step + 1) / cfg.warmup_steps if step < cfg.warmup_steps else 1.0
    if cfg.schedule == "constant":
        f = 1.0
    elif cfg.schedule == "step":
        f = cfg.gamma ** sum(1 for m in cfg.step_at if step >= m)
    else:
        span = max(cfg.max_steps - cfg.warmup_steps, 1)
        progress = min(max((step - cfg.warmup_steps) / span, 0.0), 1.0)
        f = cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))
    return warm * f


def ema_decay_at(decay: float, updates: int) -> float:
    """The EMA's decay for its ``updates``-th update (1-based): ``min(decay, (1 + t) / (10 + t))``
    with t = updates - 1, the warm-up of TensorFlow's ExponentialMovingAverage with
    num_updates, so the first averages follow the net instead of its random start."""
    t = updates - 1
    return min(decay, (1.0 + t) / (10.0 + t))


class WeightAverage:
    """An exponential moving average of modules' weights (parameters and floating buffers such
    as BatchNorm's running statistics; integer buffers are copied).

    After each optimiser step, ``shadow = d * shadow + (1 - d) * current`` with
    d = :func:`ema_decay_at`. Why: at the default budget the depth nets' validation AbsRel
    jumps by up to 0.09 between validations 50 steps apart (docs/findings.md#the-day-prior-and-its-bounds);
    the average of the iterates is a smoother, usually better, point than any one of them.

    Args:
        modules: {name: module} to average (the trained ones).
        decay: the target decay in (0, 1).
    """

    def __init__(self, modules: Mapping[str, nn.Module], decay: float):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"ema decay must be in (0, 1), got {decay!r}")
        self.modules, self.decay, self.updates = dict(modules), float(decay), 0
        self.shadow = {n: {k: v.detach().clone() for k, v in m.state_dict().items()}
                       for n, m in self.modules.items()}

    @torch.no_grad()
    def update(self) -> None:
        self.updates += 1
        weight = 1.0 - ema_decay_at(self.decay, self.updates)
        for name, m in self.modules.items():
            shadow = self.shadow[name]
            floats, currents = [], []
            for k, v in m.state_dict().items():
                if v.is_floating_point():
                    floats.append(shadow[k])
                    currents.append(v.detach())
                else:
                    shadow[k].copy_(v)
            if floats:
                torch._foreach_lerp_(floats, currents, weight)

    @contextlib.contextmanager
    def swapped_in(self):
        """Run the block with the averaged weights loaded into the modules, then put the
        trained weights back (bit for bit)."""
        saved = {n: {k: v.detach().clone() for k, v in m.state_dict().items()} for n, m in self.modules.items()}
        try:
            for n, m in self.modules.items():
                m.load_state_dict(self.shadow[n])
            yield
        finally:
            for n, m in self.modules.items():
                m.load_state_dict(saved[n])

    def state_dict(self) -> dict:
        return {"updates": self.updates, "shadow": self.shadow}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if set(state["shadow"]) != set(self.shadow):
            raise CheckpointError(f"the checkpoint's weight average covers {sorted(state['shadow'])}, "
                                  f"this run trains {sorted(self.shadow)}")
        self.updates = int(state["updates"])
        for n, tensors in state["shadow"].items():
            for k, v in tensors.items():
                self.shadow[n][k].copy_(v)


def seed_everything(seed: int) -> None:
    """Seed the torch (CPU and CUDA), numpy and python global RNGs."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def _rank_seed(seed: int, rank: int) -> int:
    # each rank gets its own training stream (dropout, image pools), all derived from seed
    return int(np.random.SeedSequence([seed, 0x7EA1, rank]).generate_state(1, dtype=np.uint32)[0])


def _param_key(p: torch.Tensor) -> int:
    return id(p)


class Trainer:
    """Trains ``task`` for ``cfg.max_steps`` steps on ``train_dataset``.

    Args:
        task: a :class:`~stages.training.task.Task` (usually a TaskBase subclass).
        cfg: the loop settings.
        out_dir: folder for ``checkpoints/`` and ``dvclive/``.
        train_dataset: map-style dataset (e.g. the night_train triplets), at least one sample.
        val_dataset: optional map-style dataset passed, batched in order, to ``task.validate``.
        resume: False (fresh start), True (continue from ``out_dir/checkpoints/last.pt`` if it
            exists) or a checkpoint path that must exist.
        logger: "dvclive" (default), "none", or a MetricLogger (rank 0 only).
        collate_fn: DataLoader collate function (default: torch's default_collate).
        progress: show a tqdm bar (rank 0).
        train_name, val_name: names used in error messages when a dataset has no ``name`` /
            ``split`` attribute.
        val_settings: what chooses the validation set beyond its length (e.g. the split and
            subset settings), plain values; stored with the best score, whose value is only
            comparable on the same set (a resume with other settings starts the best afresh).
    """

    def __init__(self, task: Task, cfg: TrainConfig, out_dir: str | os.PathLike, train_dataset,
                 val_dataset=None, *, resume: bool | str | os.PathLike = False,
                 logger: str | MetricLogger = "dvclive", collate_fn=None, progress: bool = True,
                 train_name: str = "train", val_name: str = "val",
                 val_settings: Mapping[str, Any] | None = None):
        if not isinstance(cfg, TrainConfig):
            raise TypeError(f"cfg must be a TrainConfig, got {type(cfg).__name__}")
        missing = [m for m in ("modules", "param_groups", "training_step", "frozen_modules",
                               "optimizer_order", "bind", "setup", "validate", "extra_state",
                               "load_extra_state", "hparams") if not callable(getattr(task, m, None))]
        if missing:
            raise TypeError(f"{type(task).__name__} lacks {missing}; subclass "
                            "stages.training.task.TaskBase for the defaults")
        if len(train_dataset) == 0:
            raise ValueError(f"training dataset {describe_dataset(train_dataset, train_name)} is "
                             "empty: nothing to train on (check the split file and the dataset root)")
        if val_dataset is not None and len(val_dataset) == 0:
            raise ValueError(f"validation dataset {describe_dataset(val_dataset, val_name)} is empty")
        if isinstance(logger, str) and logger not in ("dvclive", "none"):
            raise ValueError(f"logger must be 'dvclive', 'none' or a MetricLogger, got {logger!r}")
        self.task, self.cfg = task, cfg
        self.out_dir = Path(out_dir)
        self.ckpt_dir = self.out_dir / "checkpoints"
        self.last_path = self.ckpt_dir / "last.pt"
        self.best_path = self.ckpt_dir / "best.pt"
        self.train_dataset, self.val_dataset = train_dataset, val_dataset
        self.validation_id = ({"images": len(val_dataset), **dict(val_settings or {})}
                              if val_dataset is not None else None)
        self.resume, self.logger_spec = resume, logger
        self.collate_fn, self.progress = collate_fn, progress
        self.step = 0

    # ------------------------------------------------------------------ setup helpers

    def _resolve_resume(self) -> Path | None:
        if self.resume is False or self.resume is None:
            return None
        if self.resume is True:
            return self.last_path if self.last_path.is_file() else None
        path = Path(self.resume)
        if not path.is_file():
            raise CheckpointError(f"resume checkpoint not found: {path}")
        return path

    def _build_optimizers(self, modules: Mapping[str, nn.Module], frozen: set[str]):
        owner: dict[int, str] = {}
        for name, module in modules.items():
            for p in module.parameters():
                owner.setdefault(_param_key(p), name)
        groups_by_opt = self.task.param_groups()
        if not groups_by_opt:
            raise ValueError(f"{type(self.task).__name__}.param_groups() named no optimiser")
        order = list(self.task.optimizer_order())
        if sorted(order) != sorted(groups_by_opt) or len(set(order)) != len(order):
            raise ValueError(f"{type(self.task).__name__}.optimizer_order() {order} must list each "
                             f"optimiser of param_groups() {list(groups_by_opt)} once")
        seen: dict[int, str] = {}
        optimizers: dict[str, torch.optim.Optimizer] = {}
        cls = torch.optim.Adam if self.cfg.optimizer == "adam" else torch.optim.AdamW
        for opt_name, groups in groups_by_opt.items():
            built = []
            for gi, group in enumerate(groups):
                if "params" not in group:
                    raise ValueError(f"param group {opt_name}[{gi}] has no 'params'")
                g = dict(group)
                g["params"] = [p for p in g["params"]]
                for p in g["params"]:
                    k = _param_key(p)
                    if k not in owner:
                        raise ValueError(f"param group {opt_name}[{gi}] holds a parameter of no "
                                         "module in modules(): it would not be checkpointed")
                    if owner[k] in frozen:
                        raise ValueError(f"param group {opt_name}[{gi}] holds parameters of the "
                                         f"frozen module '{owner[k]}'")
                    if k in seen:
                        raise ValueError(f"a parameter of module '{owner[k]}' is in optimiser "
                                         f"'{seen[k]}' and again in '{opt_name}'")
                    seen[k] = opt_name
                g.setdefault("lr", self.cfg.lr)
                g.setdefault("weight_decay", self.cfg.weight_decay)
                g["base_lr"] = g["lr"]
                built.append(g)
            optimizers[opt_name] = cls(built, lr=self.cfg.lr, betas=tuple(self.cfg.betas),
                                       weight_decay=self.cfg.weight_decay)
        for name, module in modules.items():
            if name in frozen:
                continue
            left = [n for n, p in module.named_parameters() if p.requires_grad and _param_key(p) not in seen]
            if left:
                log.warning("module '%s' has %d trainable parameter tensors in no optimiser "
                            "(e.g. %s)", name, len(left), left[0])
        return optimizers, order

    def _make_scaler(self) -> torch.amp.GradScaler | None:
        """float16 needs loss scaling (its range underflows small gradients); bfloat16 has
        float32's range and needs none."""
        if self.cfg.amp and self.device.type == "cuda":
            return torch.amp.GradScaler("cuda")
        return None

    def _set_lr(self, step: int) -> None:
        f = lr_factor(self.cfg, step)
        for opt in self.optimizers.values():
            for g in opt.param_groups:
                g["lr"] = g["base_lr"] * f

    def _lr_logs(self) -> dict[str, float]:
        out = {}
        for name, opt in self.optimizers.items():
            groups = opt.param_groups
            for i, g in enumerate(groups):
                key = f"lr/{name}" if len(groups) == 1 else f"lr/{name}/{g.get('name', i)}"
                out[key] = float(g["lr"])
        return out

    @contextlib.contextmanager
    def _autocast(self):
        if not self.cfg.amp:
            yield
            return
        dtype = torch.float16 if self.device.type == "cuda" else torch.bfloat16
        with torch.autocast(device_type=self.device.type, dtype=dtype):
            yield

    def _train_mode(self) -> None:
        for name, m in self.modules.items():
            m.train(name not in self.frozen)

    # ------------------------------------------------------------------ one step

    def _check(self, name: str, value: Any) -> torch.Tensor:
        if not isinstance(value, torch.Tensor) or value.numel() != 1:
            got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise TypeError(f"{type(self.task).__name__}.training_step: loss '{name}' must be a "
                            f"scalar tensor, got {got}")
        return value

    def _train_step(self, batch: Any, step: int) -> tuple[bool, str, dict[str, float]]:
        """Returns (ok, what went non-finite, values to log)."""
        with self._autocast():
            out = self.task.training_step(batch, step)
        if not isinstance(out, Mapping):
            raise TypeError(f"{type(self.task).__name__}.training_step must return a dict, "
                            f"got {type(out).__name__}")
        absent = [n for n in self.order if n not in out]
        if absent:
            raise KeyError(f"{type(self.task).__name__}.training_step returned no loss for "
                           f"optimiser(s) {absent} (keys: {sorted(out)}); use None to skip one")
        values: dict[str, float] = {}
        bad = ""
        scaled_steps = 0
        for name in self.order:
            v = out[name]
            if isinstance(v, torch.Tensor) or not (v is None or callable(v)):
                v = self._check(name, v)
                fv = float(v.detach().float())
                values[name] = fv
                if not math.isfinite(fv) and not bad:
                    bad = f"loss '{name}' was {fv}"
        if dist_utils.any_true(bool(bad), self.device):
            return False, bad or "a loss on another rank was non-finite", values
        for name in self.order:
            v = out[name]
            if v is None:
                continue
            if not isinstance(v, torch.Tensor):
                with self._autocast():
                    v = self._check(name, v())
                fv = float(v.detach().float())
                values[name] = fv
                bad = "" if math.isfinite(fv) else f"loss '{name}' was {fv}"
                if dist_utils.any_true(bool(bad), self.device):
                    return False, bad or "a loss on another rank was non-finite", values
            opt = self.optimizers[name]
            opt.zero_grad(set_to_none=True)
            if self.scaler is not None:
                self.scaler.scale(v.float()).backward()
                self.scaler.unscale_(opt)
            else:
                v.float().backward()
            params = [p for g in opt.param_groups for p in g["params"] if p.grad is not None]
            if self.cfg.grad_clip > 0 and params:
                norm = float(torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip))
            else:
                norm = float(torch.nn.utils.get_total_norm([p.grad for p in params])) if params else 0.0
            if self.scaler is not None:
                # fp16 overflow is routine: the scaler skips the step and lowers the scale
                self.scaler.step(opt)
                scaled_steps += 1
            elif not math.isfinite(norm):
                # gradients are all-reduced already, so every rank sees the same norm
                return False, f"gradient of loss '{name}' had norm {norm}", values
            else:
                opt.step()
            values[f"grad_norm/{name}"] = norm
        if self.scaler is not None and scaled_steps:
            self.scaler.update()
        for key, v in out.items():
            if key in self.optimizers:
                continue
            if isinstance(v, torch.Tensor) and v.numel() == 1:
                values[key] = float(v.detach().float())
            elif isinstance(v, (int, float)) and not isinstance(v, bool):
                values[key] = float(v)
            else:
                raise TypeError(f"{type(self.task).__name__}.training_step: logged value '{key}' "
                                "must be a number or a one-element tensor")
        return True, "", values

    # ------------------------------------------------------------------ validation

    def _validate(self, step: int) -> dict[str, float] | None:
        metrics = None
        if self.info.is_main:
            np_state, py_state = np.random.get_state(), random.getstate()
            devices = [self.device] if self.device.type == "cuda" else []
            # validation must not move the training RNG streams, or resume-equality would
            # depend on the validation cadence
            with torch.random.fork_rng(devices=devices):
                for m in self.modules.values():
                    m.eval()
                self.task.bind(self.modules)
                average = self.ema.swapped_in() if self.ema is not None else contextlib.nullcontext()
                try:
                    # precise BN inside the swap: the statistics are those of the weights validated
                    with torch.no_grad(), average, self._precise_batchnorm():
                        metrics = self.task.validate(to_device(b, self.device) for b in self._validation_batches())
                        if metrics is not None:
                            metrics = {k: float(v) for k, v in metrics.items()}
                            # inside the swap: with an average, best.pt holds the weights validated
                            self._update_best(metrics, step)
                finally:
                    self.task.bind(self.nets)
                    self._train_mode()
            np.random.set_state(np_state)
            random.setstate(py_state)
        dist_utils.barrier()
        return metrics

    def _validation_batches(self) -> Iterator[Any]:
        """The validation set's batches, in order. The samples are a fixed function of their
        index (``SeededSamples``), so after the first validation they are served from memory
        when they fit in ``VALIDATION_CACHE_BYTES`` (``bench/bench_validation.py`` times what
        the read costs); larger sets are read each time. The cache holds private copies and
        serves copies of them: a task that writes into its batches cannot change a later
        validation, and no DataLoader worker's shared memory is held for the run."""
        if self._val_cache is not None:
            yield from (clone_tensors(b) for b in self._val_cache)
            return
        loader = build_eval_loader(self.val_dataset, self.cfg.val_batch_size or self.cfg.batch_size,
                                   self.cfg.num_workers, self.cfg.seed, self.collate_fn)
        kept: list | None = [] if self._val_cache_fits else None
        size = 0
        for batch in loader:
            if kept is not None:
                size += tensor_bytes(batch)
                if size > VALIDATION_CACHE_BYTES:
                    kept, self._val_cache_fits = None, False
                else:
                    kept.append(clone_tensors(batch))
            yield batch
        self._val_cache = kept

    def _precise_batchnorm(self) -> contextlib.AbstractContextManager:
        """The validation's BatchNorm statistics (:mod:`stages.training.batchnorm`): with
        ``bn_recalibration_batches`` > 0 and a task that names its BatchNorm inputs, the
        plain average over a fixed set of training batches (loaded once, the same at every
        validation and after a resume); else training's running averages (a null context)."""
        hook = getattr(self.task, "batchnorm_inputs", None)
        if not self.cfg.bn_recalibration_batches or hook is None:
            return contextlib.nullcontext()
        if self._calibration_batches is None:
            self._calibration_batches = list(build_calibration_loader(
                self.train_dataset, self.cfg.bn_recalibration_batches, self.cfg.batch_size, self.cfg.seed,
                self.cfg.num_workers, self.collate_fn))
        inputs = [hook(to_device(b, self.device)) for b in self._calibration_batches]
        names = sorted({name for batch in inputs for name in batch})
        nested = [(a, b) for a in names for b in names if b.startswith(a + ".")]
        if nested:  # the inner module's BatchNorms would be reset twice and see every batch twice
            raise KeyError(f"{type(self.task).__name__}.batchnorm_inputs names '{nested[0][0]}' and its "
                           f"sub-module '{nested[0][1]}': name one of them")
        return recalibrated_batchnorm({n: self._named_module(n) for n in names}, inputs)

    def _named_module(self, name: str) -> nn.Module:
        """A module of the task by the name ``batchnorm_inputs`` gives it: a key of
        ``modules()`` ("depth") or a sub-module of one, dotted ("depth.encoder")."""
        root, _, rest = name.partition(".")
        if root not in self.modules:
            raise KeyError(f"{type(self.task).__name__}.batchnorm_inputs names '{name}', whose "
                           f"module '{root}' is not in modules() {sorted(self.modules)}")
        try:
            return self.modules[root].get_submodule(rest) if rest else self.modules[root]
        except AttributeError as exc:
            raise KeyError(f"{type(self.task).__name__}.batchnorm_inputs names '{name}': "
                           f"module '{root}' has no sub-module '{rest}'") from exc

    def _update_best(self, metrics: dict[str, float], step: int) -> None:
        name = getattr(self.task, "selection_metric", None)
        if not name:
            return
        if name not in metrics:
            raise KeyError(f"selection metric '{name}' is not among the validation metrics "
                           f"{sorted(metrics)} of {type(self.task).__name__}")
        mode = getattr(self.task, "selection_mode", "min")
        if mode not in ("min", "max"):
            raise ValueError(f"{type(self.task).__name__}.selection_mode must be 'min' or 'max', "
                             f"got {mode!r}")
        value = metrics[name]
        if not math.isfinite(value):
            log.warning("step %d: validation %s is %s; best.pt unchanged", step, name, value)
            return
        old = self.best
        better = old is None or (value < old["value"] if mode == "min" else value > old["value"])
        if better:
            self.best = {"metric": name, "mode": mode, "value": value, "step": step,
                         "validation": self.validation_id}
            save_checkpoint(self.best_path, {
                "format": FORMAT, "kind": "best", "step": step,
                "modules": {n: m.state_dict() for n, m in self.modules.items()},
                "best": self.best, "metrics": metrics, "config": to_dict(self.cfg),
                "task": self.task.hparams(), "world_size": self.info.world_size})

    # ------------------------------------------------------------------ checkpoints

    def _save_last(self, step: int) -> None:
        # on the CPU before gathering, so no rank's CUDA tensors land in rank 0's process
        mine = to_device({"rng": capture_rng(), "extra": self.task.extra_state(),
                          "bad_steps": self.bad_streak}, torch.device("cpu"))
        rank_states = dist_utils.gather_objects(mine)
        if self.info.is_main:
            save_checkpoint(self.last_path, {
                "format": FORMAT, "kind": "last", "step": step,
                "modules": {n: m.state_dict() for n, m in self.modules.items()},
                "optimizers": {n: o.state_dict() for n, o in self.optimizers.items()},
                "scaler": self.scaler.state_dict() if self.scaler is not None else None,
                "ranks": rank_states, "log_window": self.window, "best": self.best,
                "bad_steps_total": self.bad_total,
                # what the summary of a resume that has no step left to run reports
                "last_results": {"val_metrics": self.val_metrics, "losses": self.last_means},
                "ema": self.ema.state_dict() if self.ema is not None else None,
                "config": to_dict(self.cfg), "task": self.task.hparams(),
                "world_size": self.info.world_size})
        dist_utils.barrier()

    def _restore(self, path: Path) -> int:
        state = load_checkpoint(path)
        if state.get("kind") != "last":
            raise CheckpointError(f"cannot resume from {path}: it is a '{state.get('kind')}' "
                                  "checkpoint (weights only); resume needs last.pt")
        check_compatible(path, state, self.modules, list(self.optimizers), to_dict(self.cfg),
                         self.cfg.resume_keys(), self.task.hparams(), self.info.world_size)
        for n, m in self.modules.items():
            m.load_state_dict(state["modules"][n])
        for n, o in self.optimizers.items():
            o.load_state_dict(state["optimizers"][n])
        if self.scaler is not None and state.get("scaler"):
            self.scaler.load_state_dict(state["scaler"])
        mine = state["ranks"][self.info.rank]
        restore_rng(mine["rng"])
        self.task.load_extra_state(mine["extra"])
        self.bad_streak = int(mine.get("bad_steps", 0))
        self.bad_total = int(state.get("bad_steps_total", 0))
        self.window = state.get("log_window") or {"sums": {}, "count": 0}
        self.best = self._restored_best(state.get("best"), path)
        results = state.get("last_results") or {}
        self.val_metrics, self.last_means = results.get("val_metrics"), dict(results.get("losses") or {})
        if self.ema is not None:
            if not state.get("ema"):
                raise CheckpointError(f"cannot resume from {path}: it has no weight average (ema_decay "
                                      f"{self.cfg.ema_decay} here)")
            self.ema.load_state_dict(state["ema"])
        log.info("resumed from %s at step %d", path, state["step"])
        return int(state["step"])

    def _restored_best(self, saved: dict | None, resumed_from: Path) -> dict | None:
        """The best score to continue from.

        last.pt's record, with two exceptions. It is dropped (None) when this run validates on
        another set than the one it was measured on. It gives way to best.pt's record when this
        run resumes its own last.pt and best.pt is later (a kill between the two saves), within
        ``max_steps``, on the same set: the resumed run replays those steps (bit for bit on one
        machine with deterministic kernels), so the record describes the weights in best.pt.
        """
        if (saved is not None and self.validation_id is not None
                and saved.get("validation", self.validation_id) != self.validation_id):
            log.warning("the validation set differs from the checkpoint's (%s, now %s): the best score "
                        "%s=%.6g of step %d is not comparable and is dropped; %s is replaced at the next "
                        "validation (and kept as it is if none follows)", saved.get("validation"),
                        self.validation_id, saved["metric"], saved["value"], saved["step"], self.best_path)
            return None
        if resumed_from.resolve() == self.last_path.resolve() and self.best_path.is_file():
            on_disk = load_checkpoint(self.best_path).get("best")
            if (on_disk is not None and on_disk.get("validation", self.validation_id) == self.validation_id
                    and (saved is None or on_disk["step"] > saved["step"]) and on_disk["step"] <= self.cfg.max_steps):
                return on_disk
        return saved

    # ------------------------------------------------------------------ the loop

    def fit(self) -> dict:
        """Train to ``cfg.max_steps``. Returns a summary: steps, start_step, resumed_from,
        epochs, bad_steps, last_losses (means over the last log window), val_metrics (last
        validation; both restored from last.pt when a resume has no step left to run),
        best ({metric, mode, value, step, validation} or None), last_checkpoint,
        best_checkpoint, world_size, rank (this process's; only rank 0 validates, so only its
        val_metrics and best are the run's), device, amp."""
        info = dist_utils.init_distributed(self.cfg.device)
        det_prev = (torch.are_deterministic_algorithms_enabled(),
                    torch.is_deterministic_algorithms_warn_only_enabled(),
                    torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark,
                    torch.utils.deterministic.fill_uninitialized_memory)
        try:
            if self.cfg.deterministic:
                if info.device.type == "cuda":
                    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
                set_deterministic_algorithms(True, warn_only=True)
                torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = True, False
                # Deterministic mode also NaN-fills every new tensor (a debugging aid against
                # reads of uninitialised memory): about 6,000 fills and 8% of a STEPS step on
                # CPU, for results that are bit-identical without it.
                torch.utils.deterministic.fill_uninitialized_memory = False
            return self._fit(info)
        finally:
            set_deterministic_algorithms(det_prev[0], warn_only=det_prev[1])
            torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = det_prev[2:4]
            torch.utils.deterministic.fill_uninitialized_memory = det_prev[4]
            dist_utils.shutdown(info)

    def _fit(self, info: dist_utils.DistInfo) -> dict:
        cfg, task = self.cfg, self.task
        self.info, self.device = info, info.device
        if cfg.amp and self.device.type == "cpu":
            from stages.depth.fused_inference import bf16_supported

            if not bf16_supported():
                raise ConfigError("engine.amp: true asks for bfloat16 autocast, which this CPU has no native "
                                  "kernels for (AVX512-BF16 or AMX): oneDNN would emulate it, slower than "
                                  "float32; set engine.amp=false")
        self.modules = dict(task.modules())
        self.frozen = set(task.frozen_modules())
        unknown = sorted(self.frozen - set(self.modules))
        if unknown:
            raise ValueError(f"frozen_modules() names {unknown}, not in modules() {sorted(self.modules)}")
        for name, m in self.modules.items():
            m.to(self.device)
            if name in self.frozen:
                m.requires_grad_(False)
                m.eval()
        self.optimizers, self.order = self._build_optimizers(self.modules, self.frozen)
        self.scaler = self._make_scaler()
        self.bad_streak, self.bad_total = 0, 0
        self.window: dict = {"sums": {}, "count": 0}
        self.best: dict | None = None
        # the latest validation and logged loss means (restored on resume, for the summary)
        self.val_metrics: dict[str, float] | None = None
        self.last_means: dict[str, float] = {}
        self._calibration_batches: list | None = None
        self._val_cache: list | None = None  # see _validation_batches
        self._val_cache_fits = True
        trained = {n: m for n, m in self.modules.items()
                   if n not in self.frozen and any(p.requires_grad for p in m.parameters())}
        self.ema = WeightAverage(trained, cfg.ema_decay) if cfg.ema_decay > 0 and trained else None

        ckpt = self._resolve_resume()
        if ckpt is not None:
            start = self._restore(ckpt)
        else:
            start = 0
            seed_everything(_rank_seed(stream_seed(cfg, "step"), info.rank))
            if info.is_main:
                # a fresh run owns out_dir: stale checkpoints of an earlier run must not be
                # mistaken for this run's (resume=True after a crash before the first save)
                for stale in (self.last_path, self.best_path):
                    if stale.exists():
                        stale.unlink()
            dist_utils.barrier()
        self.step = start

        self.nets: dict[str, nn.Module] = {}
        for name, m in self.modules.items():
            trainable = name not in self.frozen and any(p.requires_grad for p in m.parameters())
            if info.distributed and trainable:
                self.nets[name] = DistributedDataParallel(
                    m, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                    broadcast_buffers=getattr(task, "ddp_broadcast_buffers", True),
                    find_unused_parameters=getattr(task, "ddp_find_unused_parameters", False))
            else:
                self.nets[name] = m
        task.setup(self.device)
        task.bind(self.nets)
        self._train_mode()

        if info.is_main and self.logger_spec == "dvclive":
            logger: MetricLogger = DvcLiveLogger(self.out_dir / "dvclive")
        elif info.is_main and not isinstance(self.logger_spec, str):
            logger = self.logger_spec
        else:
            logger = NullLogger()
        logger.start(start if ckpt is not None else None)

        loader = build_loader(self.train_dataset, cfg, info.rank, info.world_size, start,
                              cfg.max_steps, self.collate_fn, pin_memory=self.device.type == "cuda")
        bar = tqdm(total=cfg.max_steps, initial=start, disable=not (self.progress and info.is_main),
                   desc=f"train {self.out_dir.name}", dynamic_ncols=True)
        try:
            for step, batch in zip(range(start, cfg.max_steps), loader):
                batch = to_device(batch, self.device, non_blocking=True)
                self._set_lr(step)
                ok, what, values = self._train_step(batch, step)
                done = step + 1
                if ok:
                    self.bad_streak = 0
                    if self.ema is not None:
                        self.ema.update()
                    for k, v in values.items():
                        self.window["sums"][k] = self.window["sums"].get(k, 0.0) + v
                    self.window["count"] += 1
                else:
                    self.bad_streak += 1
                    self.bad_total += 1
                    log.warning("step %d: %s; update skipped (%d/%d consecutive)", step, what,
                                self.bad_streak, cfg.max_bad_steps)
                    if self.bad_streak >= cfg.max_bad_steps:
                        raise NonFiniteLossError(
                            f"{what} at step {step}: {self.bad_streak} consecutive non-finite steps "
                            f"(engine.max_bad_steps={cfg.max_bad_steps}); the last good checkpoint "
                            f"{self.last_path} was left as it was")
                final = done == cfg.max_steps
                if done % cfg.log_every == 0 or final:
                    logs = self._lr_logs()
                    logs["train/bad_steps"] = float(self.bad_total)
                    if self.window["count"]:
                        self.last_means = {k: s / self.window["count"] for k, s in self.window["sums"].items()}
                        logs.update({f"train/{k}": v for k, v in self.last_means.items()})
                        bar.set_postfix({k: f"{v:.4g}" for k, v in list(self.last_means.items())[:3]})
                    self.window = {"sums": {}, "count": 0}
                    logger.log(logs, done)
                if self.val_dataset is not None and ((cfg.val_every and done % cfg.val_every == 0) or final):
                    metrics = self._validate(done)
                    if metrics is not None:
                        self.val_metrics = metrics
                        logger.log({f"val/{k}": v for k, v in metrics.items()}, done)
                if (done % cfg.ckpt_every == 0 and self.bad_streak == 0) or final:
                    self._save_last(done)
                self.step = done
                bar.update(1)
        finally:
            bar.close()
            logger.end()
        dist_utils.barrier()
        n = len(self.train_dataset)
        return {
            "steps": self.step, "start_step": start,
            "resumed_from": str(ckpt) if ckpt is not None else None,
            "epochs": self.step * cfg.batch_size * info.world_size / n,
            "bad_steps": self.bad_total, "last_losses": self.last_means, "val_metrics": self.val_metrics,
            "best": self.best, "last_checkpoint": str(self.last_path),
            "best_checkpoint": str(self.best_path) if self.best is not None else None,
            "world_size": info.world_size, "rank": info.rank, "device": str(self.device), "amp": cfg.amp,
        }

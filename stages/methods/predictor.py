"""Checkpoint -> predictor: rebuild a trained depth method from its checkpoint file alone
and run exactly the preprocessing it trained with.

Every checkpoint written by :mod:`stages.dag.train` stores the resolved stage config (as the
task's hparams, see :func:`~stages.methods.train_stage_config.task_hparams`), so the networks, the
input resolution, the classical enhancement, the denoiser and the SIE are all rebuilt from
it; no params file is needed. The method's task class says which modules its inference
needs (``inference_modules``) and runs it (``frame0``): the same code validation runs.

Example::

    predictor = load_predictor("artifacts/train_night/steps/checkpoints/best.pt")
    out = predictor(batch)            # batch["color"]: (B, F, 3, h, w) or (B, 3, h, w) in [0, 1]
    out["depth"]                      # (B, 1, H, W) metres (up to scale), H x W = trained size

A predictor is also a ``predict_fn`` for :func:`stages.evaluation.scoring.evaluate_predictions`
(it returns a dict with "depth" and, for methods with an enhancer, "enhanced").
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import nn

from stages.methods.upstream_checkpoints import checkpoint_config, resolve_checkpoint, without_weight_files
from stages.methods.common import frames_of
from stages.methods.train_stage_config import TrainStageConfig
from stages.methods.registry import method_class
from stages.training import CheckpointError, load_checkpoint

#: Predictor precision -> dtype of the fast depth net
PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16}


class Predictor:
    """A trained depth method in inference mode.

    Args:
        cfg: the stage config it was trained with.
        depth: the trained depth net (copied into the fast inference form when ``fast``).
        sie: the trained SIE (STEPS, SIE+MD2), else None.
        denoiser: the trained denoiser (``cfg.denoise``), else None.
        device: where to run.
        fast: use :meth:`DepthNet.fuse_for_inference` (BatchNorm folded, channels-last,
            scale 0 only); False runs the plain net in eval mode (same output to rounding).
        precision: "fp32", or "bf16" (the fast depth net in bfloat16, about 1.5x faster on a
            CPU with native bfloat16, disparities within about 0.5%; needs ``fast``; the SIE
            and the denoiser stay float32). A ValueError names a CPU without bfloat16.
        with_mask: STEPS: also return the bridge mask M_uc (runs the SIE's three stages);
            ignored by methods without a mask output.
        info: checkpoint metadata (file, step, kind, best, metrics).

    :meth:`predict` returns (all at the network input size H x W = ``cfg.data.height x
    cfg.data.width``; the input frame is resized to it by area averaging when it differs):
    "depth" (B, 1, H, W) metres (up to the monocular scale), "disp" (B, 1, H, W) in [0, 1],
    and, for methods with an enhancer (STEPS's SIE, classical input enhancement, denoiser),
    "enhanced" (B, 3, H, W) in [0, 1] (the frame the depth net saw); STEPS adds
    "illumination" x (B, 1, H, W) (stage 1) and "bridge_mask" M_uc (B, 1, H, W) in (0, 1].
    """

    def __init__(self, cfg: TrainStageConfig, depth: nn.Module, sie: nn.Module | None = None,
                 denoiser: nn.Module | None = None, device: str | torch.device = "cpu", fast: bool = True,
                 with_mask: bool = True, info: Mapping[str, Any] | None = None, precision: str = "fp32"):
        self.task_class = method_class(cfg.method)
        if not self.task_class.is_depth:
            raise ValueError(f"Predictor: method {cfg.method!r} is not a depth method")
        self.cfg = cfg
        self.device = torch.device(device)
        depth = depth.to(self.device).eval()
        cpu = self.device.type == "cpu"
        if precision not in PRECISIONS:
            raise ValueError(f"Predictor: precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
        if precision != "fp32" and not fast:
            raise ValueError(f"Predictor: precision {precision!r} needs the fast inference net (fast=True)")
        self.precision = precision
        self.depth = (depth.fuse_for_inference((0,), channels_last=cpu, prepack=cpu, dtype=PRECISIONS[precision])
                      if fast else depth)
        self.sie = sie.to(self.device).eval() if sie is not None else None
        self.denoiser = denoiser.to(self.device).eval() if denoiser is not None else None
        self.with_mask = with_mask and self.task_class.mask_output
        self.info = dict(info or {})

    @property
    def method(self) -> str:
        return self.cfg.method

    @property
    def size(self) -> tuple[int, int]:
        """(H, W) of the network input."""
        return self.cfg.data.height, self.cfg.data.width

    @torch.no_grad()
    def predict(self, batch: Mapping[str, Any] | torch.Tensor) -> dict[str, torch.Tensor]:
        """See the class docstring. ``batch``: a triplet-dataset batch (frame 0 of "color" is
        used) or a (B, 3, h, w) / (B, F, 3, h, w) tensor."""
        color = frames_of(batch).to(self.device, torch.float32)
        nets = {name: m for name, m in (("depth", self.depth), ("sie", self.sie), ("denoiser", self.denoiser))
                if m is not None}
        out = self.task_class.frame0(self.cfg, nets, color, with_mask=self.with_mask)
        out.pop("input")
        return out

    __call__ = predict


def _load_module(module: nn.Module, state: Mapping[str, Any], name: str, file: Path) -> nn.Module:
    saved = state.get("modules", {})
    if name not in saved:
        raise CheckpointError(f"{file}: has no module '{name}' (it has {sorted(saved)})")
    try:
        module.load_state_dict(saved[name])
    except RuntimeError as exc:
        raise CheckpointError(f"{file}: module '{name}' does not fit the network rebuilt from its own config: {exc}") from exc
    return module


def load_predictor(checkpoint_path: str | os.PathLike, device: str | torch.device = "cpu", fast: bool = True,
                   with_mask: bool = True, precision: str = "fp32") -> Predictor:
    """Rebuild a trained depth method (md2 / he / rnw / steps ...) from one checkpoint.

    Args:
        checkpoint_path: a ``best.pt`` / ``last.pt`` written by :mod:`stages.dag.train`, or the
            stage's output folder (then ``checkpoints/best.pt``, else ``last.pt``).
        device: "cpu", "cuda", ...
        fast: see :class:`Predictor`.
        with_mask: see :class:`Predictor`.
        precision: see :class:`Predictor`.

    Raises:
        CheckpointError: missing or foreign file, no stored config, a non-depth method (SIE /
            denoiser checkpoints), or weights that do not fit; the message names the file.
    """
    file = resolve_checkpoint(checkpoint_path, "checkpoint")
    state = load_checkpoint(file)
    cfg = without_weight_files(checkpoint_config(state, file))
    if not cfg.is_depth:
        raise CheckpointError(f"{file}: holds a '{cfg.method}' model, not a depth model (md2, rnw, steps, ...)")
    mods = {name: _load_module(build(), state, name, file)
            for name, build in method_class(cfg.method).inference_modules(cfg).items()}
    unknown = sorted(set(mods) - {"depth", "sie", "denoiser"})
    if unknown:
        raise CheckpointError(f"{file}: method {cfg.method!r} infers with modules {unknown} that the Predictor "
                              "does not hold (depth, sie, denoiser)")
    info = {"file": str(file), "step": state.get("step"), "kind": state.get("kind"), "best": state.get("best"),
            "metrics": state.get("metrics")}
    return Predictor(cfg, mods["depth"], mods.get("sie"), mods.get("denoiser"), device=device, fast=fast,
                     with_mask=with_mask, info=info, precision=precision)

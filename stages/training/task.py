"""The contract between a training method (day prior, MD2 / HE / RNW night baselines, SIE
pretraining, STEPS) and the engine that trains it.

A task owns its networks and losses; the engine owns devices, precision, optimisers,
schedules, data order, checkpoints, logs and distribution. Subclass :class:`TaskBase` and
implement the three required methods::

    class MyTask(TaskBase):
        def __init__(self):
            super().__init__()
            self.depth, self.sie, self.disc, self.day = DepthNet(), SIE(), PatchGAN(), DepthNet()
            load_weights(day_ckpt, {"depth": self.day})

        def modules(self):              # everything checkpointed, by a stable name
            return {"depth": self.depth, "sie": self.sie, "disc": self.disc, "day_prior": self.day}

        def frozen_modules(self):       # no grad, eval mode, no DDP, in no optimiser
            return {"day_prior"}

        def param_groups(self):         # one entry per optimiser, stepped in this order
            return {"G": [{"params": self.depth.parameters()},
                          {"params": self.sie.parameters(), "weight_decay": 3e-4, "name": "sie"}],
                    "D": [{"params": self.disc.parameters()}]}

        def training_step(self, batch, step):
            depth, disc = self.nets["depth"], self.nets["disc"]   # DDP-wrapped when distributed
            fake = depth(batch["color"][:, 0])
            loss_g = photometric(...) + 4e-4 * ((disc(fake) - 1) ** 2).mean()
            real = self.nets["day_prior"](batch["day_color"])
            def loss_d():                                         # evaluated after G's update
                return 4e-4 * ((disc(real) - 1) ** 2).mean() + (disc(fake.detach()) ** 2).mean()
            return {"G": loss_g, "D": loss_d, "photometric": ph.detach()}

Step semantics (one engine iteration, ``step`` counted from 0):

1. The batch (on the device) is passed to ``training_step(batch, step)`` under autocast when
   ``amp`` is on. It returns a dict: for every optimiser name, either a scalar loss Tensor,
   a zero-argument callable returning one, or None (no update of that optimiser this step);
   every other key is a scalar (Tensor or float) that is logged as ``train/<key>``.
2. Loss tensors are checked first: if any is NaN/inf (on any rank), the whole step is skipped.
3. Then, for each optimiser name in ``optimizer_order()``: evaluate the callable (if it is
   one) and check it, zero that optimiser's gradients, backward, unscale (fp16), clip
   (``grad_clip``), step. A callable that comes out non-finite skips the rest of the step.

GAN alternation follows from 3: the generator's loss goes first and may pass through the
discriminator (the stray D gradients it leaves are zeroed before D's own backward); D's loss
must use *detached* fakes (``fake.detach()``); a non-detached fake fails loudly in backward,
because G's weights were already updated in place. Generally, a loss whose graph passes
through a module that an earlier optimiser of the same step updates must be a callable (so
with ``optimizer_order() == ["D", "G"]``, G's loss through D is a callable). Make D's loss a callable when training
with DDP, so that D's forward runs after G's backward (DDP expects forward, backward, forward,
backward per wrapped module). A module used only in some losses needs
``ddp_find_unused_parameters = True``.

Frozen modules (:meth:`frozen_modules`) are set to ``requires_grad_(False)`` and ``eval()``
once and stay so; they are checkpointed (so resume restores them) but not wrapped in DDP and
must appear in no optimiser.

Distributed runs: :meth:`bind` receives the modules to call during ``training_step`` (the
DDP wrappers for trainable modules, the plain module otherwise). Always call
``self.nets[name](...)`` rather than a stored reference or a sub-module, or the gradients are
not synchronised across ranks. Validation runs on rank 0 with the plain modules bound.

Optional hook ``batchnorm_inputs(batch) -> {module name: input}``: the input each named module
sees for that training batch (modules in eval mode, no grad); a name is a key of ``modules()``
or a dotted sub-module of one ("depth.encoder": only the part that holds the BatchNorms runs). With ``bn_recalibration_batches``
> 0 the engine runs it on a fixed set of training batches before every validation and
validates with those modules' BatchNorm statistics re-estimated over them (precise BN,
:mod:`stages.training.batchnorm`); without the hook the running averages are used.

Non-module state (EWMA thresholds, pools of past fakes) goes through ``extra_state()`` /
``load_extra_state()``: plain python numbers, strings, lists, dicts and tensors only, because
checkpoints are read with ``torch.load(weights_only=True)``. Each rank's extra state is kept;
its tensors come back on the CPU (move them in ``load_extra_state`` if needed).
"""
from __future__ import annotations

from typing import Any, Collection, Iterable, Mapping, Protocol, Sequence, runtime_checkable

import torch
from torch import nn

@runtime_checkable
class Task(Protocol):
    """What the engine needs from a method (see the module docstring for the semantics)."""

    selection_metric: str | None
    selection_mode: str
    ddp_find_unused_parameters: bool
    ddp_broadcast_buffers: bool

    def modules(self) -> dict[str, nn.Module]: ...

    def frozen_modules(self) -> Collection[str]: ...

    def param_groups(self) -> dict[str, list[dict]]: ...

    def optimizer_order(self) -> Sequence[str]: ...

    def bind(self, nets: Mapping[str, nn.Module]) -> None: ...

    def setup(self, device: torch.device) -> None: ...

    def training_step(self, batch: Any, step: int) -> dict[str, Any]: ...

    def validate(self, val_batches: Iterable[Any]) -> dict[str, float] | None: ...

    def extra_state(self) -> dict: ...

    def load_extra_state(self, state: Mapping[str, Any]) -> None: ...

    def hparams(self) -> dict: ...


class TaskBase:
    """Defaults for everything but ``modules``, ``param_groups`` and ``training_step``.

    Attributes:
        selection_metric: name of the key of :meth:`validate`'s result that picks
            ``best.pt`` (e.g. ``"abs_rel"``); None keeps no best checkpoint.
        selection_mode: ``"min"`` (lower is better) or ``"max"``.
        ddp_find_unused_parameters: passed to DDP (True when some trainable parameters get
            no gradient in some steps).
        ddp_broadcast_buffers: passed to DDP (BatchNorm running statistics from rank 0).
        nets: the modules to call in ``training_step`` (set by :meth:`bind`).
        device: set by :meth:`setup`.
    """

    selection_metric: str | None = None
    selection_mode: str = "min"
    ddp_find_unused_parameters: bool = False
    ddp_broadcast_buffers: bool = True

    def __init__(self) -> None:
        self.nets: dict[str, nn.Module] = {}
        self.device = torch.device("cpu")

    def modules(self) -> dict[str, nn.Module]:
        raise NotImplementedError(f"{type(self).__name__} must implement modules()")

    def param_groups(self) -> dict[str, list[dict]]:
        raise NotImplementedError(f"{type(self).__name__} must implement param_groups()")

    def training_step(self, batch: Any, step: int) -> dict[str, Any]:
        raise NotImplementedError(f"{type(self).__name__} must implement training_step()")

    def frozen_modules(self) -> Collection[str]:
        return ()

    def optimizer_order(self) -> Sequence[str]:
        return list(self.param_groups())

    def bind(self, nets: Mapping[str, nn.Module]) -> None:
        self.nets = dict(nets)

    def setup(self, device: torch.device) -> None:
        """Called once after the modules were moved to ``device``: move any other tensors."""
        self.device = device

    def validate(self, val_batches: Iterable[Any]) -> dict[str, float] | None:
        """Metrics on the validation batches (modules in eval mode, no grad). None: no
        validation for this task."""
        return None

    def extra_state(self) -> dict:
        return {}

    def load_extra_state(self, state: Mapping[str, Any]) -> None:
        pass

    def hparams(self) -> dict:
        """Task settings that must not change across a resume (loss weights, frame ids...)."""
        return {}

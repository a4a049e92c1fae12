"""BatchNorm statistics re-estimated on a fixed set of training batches ("precise BN").

In eval mode a BatchNorm normalises with running averages that training updates with momentum
0.1 on every forward pass, whatever the learning rate: at batch 4 they follow the last ten or
so batches, and they move between two validations even when the weights barely do. On the
night runs of the default profile that movement alone shifted night_val AbsRel by 0.008-0.009
between steps 140 and 160 of an annealed run (docs/findings.md#the-night-penalty), the size of the
differences between methods, so the best of a run's validations was partly the best draw of
those averages.

:func:`recalibrated_batchnorm` replaces them, for the duration of a validation, by the plain
average of the batch statistics over a fixed list of training batches with the current weights
(the estimate of Wu & Johnson, "Rethinking 'Batch' in BatchNorm", 2021, and detectron2's
PreciseBN): a deterministic function of the weights, so a validation curve moves only when the
weights do. The training trajectory is untouched: in training mode BatchNorm normalises with the
batch's own statistics, and the running averages are put back afterwards.
"""
from __future__ import annotations

import contextlib
from typing import Iterable, Iterator, Mapping

import torch
from torch import nn
from torch.nn.modules.batchnorm import _BatchNorm


def batchnorm_layers(module: nn.Module) -> list[_BatchNorm]:
    """Every BatchNorm of ``module`` that keeps running statistics, in module order."""
    return [m for m in module.modules() if isinstance(m, _BatchNorm) and m.track_running_stats]


@contextlib.contextmanager
def recalibrated_batchnorm(modules: Mapping[str, nn.Module],
                           inputs: Iterable[Mapping[str, torch.Tensor]]) -> Iterator[int]:
    """Within the block, the BatchNorm running statistics of ``modules`` are the plain
    average of their batch statistics over ``inputs``; on exit the previous running
    statistics, momenta and training modes come back bit for bit.

    Args:
        modules: the networks to recalibrate, by name.
        inputs: one mapping per batch, ``{name: the input of modules[name]}``; a name may be
            missing from a batch (that module then sees fewer batches). Consumed once.

    Yields:
        the number of batches that were run. With none, the running statistics are left as
        they were (nothing to average).

    Each BatchNorm ends with ``running_mean`` = the mean of the batches' means and
    ``running_var`` = the mean of their unbiased variances (PyTorch's cumulative average,
    ``momentum=None``), with ``num_batches_tracked`` = the number of batches it saw.
    """
    layers = {name: batchnorm_layers(m) for name, m in modules.items()}
    saved = {name: [(bn.momentum, bn.running_mean.clone(), bn.running_var.clone(),
                     bn.num_batches_tracked.clone()) for bn in bns] for name, bns in layers.items()}
    modes = {name: [(m, m.training) for m in module.modules()] for name, module in modules.items()}
    batches = 0
    try:
        with torch.no_grad():
            for bns in layers.values():
                for bn in bns:
                    bn.reset_running_stats()
                    bn.momentum = None
            for batch in inputs:
                ran = False
                for name, x in batch.items():
                    if name not in modules:
                        raise KeyError(f"recalibrated_batchnorm: input for '{name}', which is not among "
                                       f"the modules {sorted(modules)}")
                    if layers[name]:
                        modules[name].train()
                        modules[name](x)
                        ran = True
                batches += ran
            if batches == 0:
                _restore(layers, saved)
        _restore_modes(modes)  # the block runs in the caller's modes (the loop set training mode)
        yield batches
    finally:
        _restore(layers, saved)
        _restore_modes(modes)  # and leaves them so, whatever the block set


def _restore_modes(modes: Mapping[str, list[tuple[nn.Module, bool]]]) -> None:
    for flags in modes.values():
        for m, training in flags:
            m.training = training


def _restore(layers: Mapping[str, list[_BatchNorm]], saved: Mapping[str, list[tuple]]) -> None:
    with torch.no_grad():
        for name, bns in layers.items():
            for bn, (momentum, mean, var, count) in zip(bns, saved[name]):
                bn.momentum = momentum
                bn.running_mean.copy_(mean)
                bn.running_var.copy_(var)
                bn.num_batches_tracked.copy_(count)

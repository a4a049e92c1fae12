"""Build the engine task of a stage config, loading the checkpoints it needs.

The method's task class (:func:`~stages.methods.registry.method_class`) declares what it needs
(``checkpoint_needs``) and builds itself (``build``); this module only checks that every
needed checkpoint was given, so that a missing one fails before anything is built (each
method's ``checkpoint_needs`` says what it needs and why; ``python -m stages.tooling.architecture``
lists the registered methods).

Checkpoint arguments are files or training-stage output folders (see
:func:`~stages.methods.upstream_checkpoints.resolve_checkpoint`).
"""
from __future__ import annotations

from stages.evaluation.metrics import DepthProtocol
from stages.methods.upstream_checkpoints import PathLike, require
from stages.methods.train_stage_config import TrainStageConfig
from stages.methods.registry import method_class
from stages.training import TaskBase


def build_task(cfg: TrainStageConfig, *, day_checkpoint: PathLike = None, sie_checkpoint: PathLike = None,
               denoiser_checkpoint: PathLike = None, protocol: DepthProtocol | None = None) -> TaskBase:
    """The engine task for ``cfg`` with every checkpoint it needs loaded.

    Raises:
        CheckpointError: a needed checkpoint is not given, missing, or does not fit (the
            message names the file and the stage that writes it).
    """
    cls = method_class(cfg.method)
    files = {"day": day_checkpoint, "sie": sie_checkpoint, "denoiser": denoiser_checkpoint}
    require(files, cls.checkpoint_needs(cfg))
    return cls.build(cfg, files, protocol)

"""One training engine for every trained stage: see :mod:`stages.training.engine` for the
loop, :mod:`stages.training.task` for what a method implements, :mod:`stages.training.data`
for the data order, :mod:`stages.training.checkpoint` for the files."""
from stages.training.checkpoint import CheckpointError, load_checkpoint, load_weights, save_checkpoint
from stages.training.data import build_eval_loader, build_loader, to_device
from stages.training.engine import NonFiniteLossError, TrainConfig, Trainer, lr_factor, seed_everything
from stages.training.task import Task, TaskBase
from stages.training.tracking import DvcLiveLogger, NullLogger, read_history

__all__ = ["CheckpointError", "DvcLiveLogger", "NonFiniteLossError", "NullLogger", "Task", "TaskBase",
           "TrainConfig", "Trainer", "build_eval_loader", "build_loader", "load_checkpoint",
           "load_weights", "lr_factor", "read_history", "save_checkpoint", "seed_everything",
           "to_device"]

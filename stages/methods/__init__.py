"""The trained methods as tasks of the training engine (stages.training), and the loader
that turns any of their checkpoints back into a predictor.

* :mod:`~stages.methods.config`: :class:`TrainStageConfig`, the settings of every trained stage;
* :mod:`~stages.methods.common`: network builders, input preprocessing, frame-0 inference;
* :mod:`~stages.methods.monodepth2`: the multi-scale photometric objective, ``md2`` (also the
  day prior and HE+MonoDepth2);
* :mod:`~stages.methods.rnw`: ``rnw`` (MCIE, static mask, day prior + PatchGAN);
* :mod:`~stages.methods.steps`: ``steps`` (SIE, bridge mask M_uc, joint / separate);
* :mod:`~stages.methods.factory`: :func:`build_task` (and the SIE / denoiser stage tasks);
* :mod:`~stages.methods.predictor`: :func:`load_predictor`.
"""
from stages.methods.config import TrainStageConfig
from stages.methods.factory import build_task
from stages.methods.predictor import Predictor, load_predictor

__all__ = ["Predictor", "TrainStageConfig", "build_task", "load_predictor"]

"""The trained methods as tasks of the training engine (stages.training), one module each,
and the loader that turns any depth method's checkpoint back into a predictor.

* :mod:`~stages.methods.registry`: ``method`` name -> task class (each method module registers
  itself; adding a method is one module plus a params section);
* :mod:`~stages.methods.config`: :class:`TrainStageConfig`, the settings of every trained stage;
* :mod:`~stages.methods.common`: network builders, input preprocessing, frame-0 input / output;
* :mod:`~stages.methods.checkpoints`: the checkpoints a method needs and their loaders;
* :mod:`~stages.methods.monodepth2`: the multi-scale photometric objective, ``md2`` (also the
  day prior and HE+MonoDepth2);
* :mod:`~stages.methods.rnw`: ``rnw`` (MCIE, static mask, day prior + PatchGAN);
* :mod:`~stages.methods.steps`: ``steps`` (SIE, bridge mask M_uc, joint / separate);
* :mod:`~stages.methods.sie_md2`: ``sie_md2`` (the pretrained SIE frozen in front of MD2);
* :mod:`~stages.methods.sie_pretraining`: ``sie`` (the pretrain_sie stage);
* :mod:`~stages.methods.denoiser_training`: ``denoiser`` (the train_denoiser stage);
* :mod:`~stages.methods.factory`: :func:`build_task`;
* :mod:`~stages.methods.predictor`: :func:`load_predictor`.
"""
from stages.methods.config import TrainStageConfig
from stages.methods.factory import build_task
from stages.methods.predictor import Predictor, load_predictor

__all__ = ["Predictor", "TrainStageConfig", "build_task", "load_predictor"]

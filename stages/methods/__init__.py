"""The trained methods as tasks of the training engine (stages.training), and the loader that
turns any depth method's checkpoint back into a predictor. One module per registered method,
named as the method (``method: md2`` is :mod:`stages.methods.depth.md2`):

* ``depth/``: the depth methods, :mod:`~stages.methods.depth.md2` (the multi-scale photometric
  objective, also the day prior and HE + Monodepth2), :mod:`~stages.methods.depth.rnw` (MCIE,
  static mask, day prior + PatchGAN), :mod:`~stages.methods.depth.steps` (SIE, bridge mask
  M_uc, joint / separate), :mod:`~stages.methods.depth.sie_md2` (the pretrained SIE frozen in
  front of MD2), and the diagnostic bounds :mod:`~stages.methods.depth.md2_gt_depth` and
  :mod:`~stages.methods.depth.md2_gt_pose`;
* ``auxiliary/``: the networks trained alone, :mod:`~stages.methods.auxiliary.sie` (the
  pretrain_sie stage), :mod:`~stages.methods.auxiliary.denoiser` (train_denoiser),
  :mod:`~stages.methods.auxiliary.feature_net` (FeatDepth's feature net), on the frame of
  :mod:`~stages.methods.auxiliary.network_training`;
* the infrastructure, here: :mod:`~stages.methods.registry` (``method`` name -> task class),
  :mod:`~stages.methods.train_stage_config` (:class:`TrainStageConfig`, the settings of every
  trained stage), :mod:`~stages.methods.common` (network builders, input preprocessing, frame-0
  input / output), :mod:`~stages.methods.upstream_checkpoints` (the checkpoints of earlier
  stages a method starts from, and their loaders), :mod:`~stages.methods.training_data` (the
  datasets a method trains and validates on), :mod:`~stages.methods.factory`
  (:func:`build_task`), :mod:`~stages.methods.predictor` (:func:`load_predictor`).
"""
from stages.methods.train_stage_config import TrainStageConfig
from stages.methods.factory import build_task
from stages.methods.predictor import Predictor, load_predictor

__all__ = ["Predictor", "TrainStageConfig", "build_task", "load_predictor"]

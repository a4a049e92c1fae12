"""The auxiliary trainers: networks trained alone for the depth methods to start from or run in
front of them, one module per registered method: ``sie`` (the pretrain_sie stage), ``denoiser``
(train_denoiser) and ``feature_net`` (FeatDepth's feature net); their shared frame is
:mod:`~stages.methods.auxiliary.network_training`."""

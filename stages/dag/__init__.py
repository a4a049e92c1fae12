"""The DVC stage modules: one per stage of dvc.yaml (and prepare/dvc.yaml), each exposing
``run(cfg, **paths)`` and its config dataclass; the stage notebooks call them through
:mod:`stages.tooling.pipeline`.

generate, baselines, train (train_day, pretrain_sie, train_denoiser, train_night), evaluate
(score and evaluate), report, ablation (the ablation notebook), prepare_nuscenes,
prepare_robotcar, prepare_carla_epe.
"""

# The nightsteps pipeline. Every stage runs notebooks/<stage>.ipynb through bin/run-notebook
# (papermill with the checkout's .venv interpreter, whatever PATH holds) into
# artifacts/notebooks/ and calls a tested function in stages/. Values in ${...} come from
# params.yaml (DVC templating): `data` picks the dataset every stage reads, `night_methods` /
# `denoised_night_methods` x `seeds` the night runs (a matrix: one stage per variant and seed).
#
#   make repro                      = dvc repro report   (the whole DAG on the current profile)
#   dvc exp run -S 'train_night.steps.mask=mh'           (one experiment, compared by dvc exp show)
#   dvc exp run --queue -S 'train_night.steps.mask=mh,none' && dvc queue start
#
# Real-dataset preparation lives in prepare/dvc.yaml, which a plain `dvc repro` / `dvc exp run`
# never reaches (they read this file): `dvc repro prepare/dvc.yaml:prepare_nuscenes`, see
# docs/datasets.md. Every plain output is cached: one `cache: false` out turns DVC's run-cache
# off for its stage, and a queued experiment (which starts from a clean copy) then re-runs that
# stage and everything after it instead of restoring them. Only the git-tracked metrics and
# curves are `cache: false`.
#
# Written by `python -m stages.tooling.dvc_yaml` from stages/tooling/stage_table.py: edit the
# table, not this file (`make check` fails when they differ). The code deps of each stage are
# the stages/ files its notebook and entry point import, transitively.
stages:
  generate:
    cmd: >-
      bin/run-notebook notebooks/generate.ipynb artifacts/notebooks/generate.ipynb
      -p params_path params.yaml -p out_dir data/synthnight -p figures_dir artifacts/generate
    deps:
      - bin/run-notebook
      - notebooks/generate.ipynb
      - stages/config.py
      - stages/dag/generate.py
      - stages/datasets/realism.py
      - stages/datasets/schema.py
      - stages/datasets/synthnight/camera.py
      - stages/datasets/synthnight/determinism.py
      - stages/datasets/synthnight/lidar.py
      - stages/datasets/synthnight/looks.py
      - stages/datasets/synthnight/manifest.json
      - stages/datasets/synthnight/raycast.py
      - stages/datasets/synthnight/render.py
      - stages/datasets/synthnight/sequence.py
      - stages/datasets/synthnight/shading.py
      - stages/datasets/synthnight/textures.py
      - stages/datasets/synthnight/world.py
      - stages/imaging.py
      - stages/io.py
      - stages/tooling/display.py
      - stages/tooling/layout.py
      - stages/tooling/pipeline.py
      - stages/tooling/stage_table.py
    params:
      - generate
    outs:
      - data/synthnight
      - artifacts/generate
      - artifacts/notebooks/generate.ipynb

  baselines:
    cmd: >-
      bin/run-notebook notebooks/baselines.ipynb artifacts/notebooks/baselines.ipynb
      -p params_path params.yaml -p data_dir ${data.dir} -p out_dir artifacts/baselines/${data.name}
      -p sie_checkpoint 'artifacts/pretrain_sie/seed{seed}/checkpoints/best.pt'
      -p headline_path metrics/enhancement_${data.name}.json
    deps:
      - bin/run-notebook
      - notebooks/baselines.ipynb
      - stages/config.py
      - stages/dag/baselines.py
      - stages/datasets/realism.py
      - stages/datasets/schema.py
      - stages/datasets/triplets.py
      - stages/depth
      - stages/enhance
      - stages/evaluation/metrics.py
      - stages/evaluation/scoring.py
      - stages/evaluation/statistics.py
      - stages/evaluation/tables_and_figures.py
      - stages/imaging.py
      - stages/io.py
      - stages/methods
      - stages/tooling/display.py
      - stages/tooling/layout.py
      - stages/tooling/pipeline.py
      - stages/tooling/stage_table.py
      - stages/training
      # the enhancement table scores every seed's SIE (rows `sie seed <s>`, their mean `sie`;
      # the figures are the first seed's): the folder holds pretrain_sie@<seed>'s outputs
      - artifacts/pretrain_sie
      - ${data.dir}
    params:
      - baselines
      - seeds
    outs:
      - artifacts/baselines/${data.name}/enhancement.png
      - artifacts/baselines/${data.name}/sie.png
      - artifacts/baselines/${data.name}/illumination.png
      - artifacts/baselines/${data.name}/enhancement.md
      - artifacts/baselines/${data.name}/enhancement.json
      - artifacts/notebooks/baselines.ipynb
    metrics:
      # PSNR / SSIM against the day views, dark lift, under-exposed share per enhancer
      - metrics/enhancement_${data.name}.json:
          cache: false

  # One day prior per seed: train_day@<seed>. The night runs of seed s start from day prior s,
  # so the spread over seeds covers the day prior's too (a seeded chain).
  train_day:
    matrix:
      seed: ${seeds}
    cmd: >-
      bin/run-notebook notebooks/train_day.ipynb artifacts/notebooks/train_day_seed${item.seed}.ipynb
      -p params_path params.yaml -p seed ${item.seed} -p data_dir ${data.dir}
      -p out_dir artifacts/train_day/seed${item.seed}
    deps:
      - bin/run-notebook
      - notebooks/train_day.ipynb
      - stages/config.py
      - stages/dag/train.py
      - stages/datasets/realism.py
      - stages/datasets/schema.py
      - stages/datasets/triplets.py
      - stages/depth
      - stages/enhance
      - stages/evaluation/metrics.py
      - stages/imaging.py
      - stages/io.py
      - stages/methods
      - stages/tooling/display_run.py
      - stages/tooling/layout.py
      - stages/tooling/pipeline.py
      - stages/tooling/stage_table.py
      - stages/training
      - ${data.dir}
    params:
      - train_common
      - train_day
    outs:
      - artifacts/train_day/seed${item.seed}/checkpoints
      - artifacts/train_day/seed${item.seed}/summary.json
      - artifacts/notebooks/train_day_seed${item.seed}.ipynb
    plots:
      - artifacts/train_day/seed${item.seed}/dvclive/plots/metrics:
          x: step
          cache: false

  # One pretrained SIE per seed: pretrain_sie@<seed>; the STEPS-family night runs of seed s
  # start from SIE s (sie_init: pretrained), like the day prior.
  pretrain_sie:
    matrix:
      seed: ${seeds}
    cmd: >-
      bin/run-notebook notebooks/pretrain_sie.ipynb artifacts/notebooks/pretrain_sie_seed${item.seed}.ipynb
      -p params_path params.yaml -p seed ${item.seed} -p data_dir ${data.dir}
      -p out_dir artifacts/pretrain_sie/seed${item.seed}
    deps:
      - bin/run-notebook
      - notebooks/pretrain_sie.ipynb
      - stages/config.py
      - stages/dag/train.py
      - stages/datasets/realism.py
      - stages/datasets/schema.py
      - stages/datasets/triplets.py
      - stages/depth
      - stages/enhance
      - stages/evaluation/metrics.py
      - stages/imaging.py
      - stages/io.py
      - stages/methods
      - stages/tooling/display_run.py
      - stages/tooling/layout.py
      - stages/tooling/pipeline.py
      - stages/tooling/stage_table.py
      - stages/training
      - ${data.dir}
    params:
      - train_common
      - pretrain_sie
    outs:
      - artifacts/pretrain_sie/seed${item.seed}/checkpoints
      - artifacts/pretrain_sie/seed${item.seed}/summary.json
      - artifacts/notebooks/pretrain_sie_seed${item.seed}.ipynb
    plots:
      - artifacts/pretrain_sie/seed${item.seed}/dvclive/plots/metrics:
          x: step
          cache: false

  # One stage per (variant, seed): train_night@<variant>-<seed>. The seed replaces engine.seed.
  train_night:
    matrix:
      variant: ${night_methods}
      seed: ${seeds}
    cmd: >-
      bin/run-notebook notebooks/train_night.ipynb artifacts/notebooks/train_night_${item.variant}_seed${item.seed}.ipynb
      -p params_path params.yaml -p variant ${item.variant} -p seed ${item.seed} -p data_dir ${data.dir}
      -p out_dir artifacts/train_night/${item.variant}/seed${item.seed}
      -p day_checkpoint artifacts/train_day/seed${item.seed}/checkpoints/best.pt
      -p sie_checkpoint artifacts/pretrain_sie/seed${item.seed}/checkpoints/best.pt
      -p denoiser_checkpoint ''
    deps:
      - bin/run-notebook
      - notebooks/train_night.ipynb
      - stages/config.py
      - stages/dag/train.py
      - stages/datasets/realism.py
      - stages/datasets/schema.py
      - stages/datasets/triplets.py
      - stages/depth
      - stages/enhance
      - stages/evaluation/metrics.py
      - stages/imaging.py
      - stages/io.py
      - stages/methods
      - stages/tooling/display_run.py
      - stages/tooling/layout.py
      - stages/tooling/pipeline.py
      - stages/tooling/stage_table.py
      - stages/training
      - ${data.dir}
      - artifacts/train_day/seed${item.seed}/checkpoints/best.pt
      - artifacts/pretrain_sie/seed${item.seed}/checkpoints/best.pt
    params:
      - train_common
      - train_night.${item.variant}
    outs:
      - artifacts/train_night/${item.variant}/seed${item.seed}/checkpoints
      - artifacts/train_night/${item.variant}/seed${item.seed}/summary.json
      - artifacts/notebooks/train_night_${item.variant}_seed${item.seed}.ipynb
    plots:
      - artifacts/train_night/${item.variant}/seed${item.seed}/dvclive/plots/metrics:
          x: step
          cache: false

  train_denoiser:
    cmd: >-
      bin/run-notebook notebooks/train_denoiser.ipynb artifacts/notebooks/train_denoiser.ipynb
      -p params_path params.yaml -p data_dir ${data.dir} -p out_dir artifacts/train_denoiser
    deps:
      - bin/run-notebook
      - notebooks/train_denoiser.ipynb
      - stages/config.py
      - stages/dag/train.py
      - stages/datasets/realism.py
      - stages/datasets/schema.py
      - stages/datasets/triplets.py
      - stages/depth
      - stages/enhance
      - stages/evaluation/metrics.py
      - stages/imaging.py
      - stages/io.py
      - stages/methods
      - stages/tooling/display_run.py
      - stages/tooling/layout.py
      - stages/tooling/pipeline.py
      - stages/tooling/stage_table.py
      - stages/training
      - ${data.dir}
    params:
      - train_common
      - train_denoiser
    outs:
      - artifacts/train_denoiser/checkpoints
      - artifacts/train_denoiser/summary.json
      - artifacts/notebooks/train_denoiser.ipynb
    plots:
      - artifacts/train_denoiser/dvclive/plots/metrics:
          x: step
          cache: false

  # The variants with `denoise: true` (none in the default profile): the same training as
  # train_night, on frames passed through the frozen train_denoiser model first.
  train_night_denoised:
    matrix:
      variant: ${denoised_night_methods}
      seed: ${seeds}
    cmd: >-
      bin/run-notebook notebooks/train_night.ipynb artifacts/notebooks/train_night_${item.variant}_seed${item.seed}.ipynb
      -p params_path params.yaml -p variant ${item.variant} -p seed ${item.seed} -p data_dir ${data.dir}
      -p out_dir artifacts/train_night/${item.variant}/seed${item.seed}
      -p day_checkpoint artifacts/train_day/seed${item.seed}/checkpoints/best.pt
      -p sie_checkpoint artifacts/pretrain_sie/seed${item.seed}/checkpoints/best.pt
      -p denoiser_checkpoint artifacts/train_denoiser/checkpoints/best.pt
    deps:
      - bin/run-notebook
      - notebooks/train_night.ipynb
      - stages/config.py
      - stages/dag/train.py
      - stages/datasets/realism.py
      - stages/datasets/schema.py
      - stages/datasets/triplets.py
      - stages/depth
      - stages/enhance
      - stages/evaluation/metrics.py
      - stages/imaging.py
      - stages/io.py
      - stages/methods
      - stages/tooling/display_run.py
      - stages/tooling/layout.py
      - stages/tooling/pipeline.py
      - stages/tooling/stage_table.py
      - stages/training
      - ${data.dir}
      - artifacts/train_day/seed${item.seed}/checkpoints/best.pt
      - artifacts/pretrain_sie/seed${item.seed}/checkpoints/best.pt
      - artifacts/train_denoiser/checkpoints/best.pt
    params:
      - train_common
      - train_night.${item.variant}
    outs:
      - artifacts/train_night/${item.variant}/seed${item.seed}/checkpoints
      - artifacts/train_night/${item.variant}/seed${item.seed}/summary.json
      - artifacts/notebooks/train_night_${item.variant}_seed${item.seed}.ipynb
    plots:
      - artifacts/train_night/${item.variant}/seed${item.seed}/dvclive/plots/metrics:
          x: step
          cache: false

  # One night run scored: its best.pt and the data, nothing else (no wall times, no logs).
  score:
    matrix:
      variant: ${night_methods}
      seed: ${seeds}
    cmd: >-
      bin/run-notebook notebooks/score.ipynb artifacts/notebooks/score_${item.variant}_seed${item.seed}.ipynb
      -p params_path params.yaml -p method ${item.variant} -p seed ${item.seed} -p data_dir ${data.dir}
      -p checkpoint artifacts/train_night/${item.variant}/seed${item.seed}/checkpoints/best.pt
      -p out_dir artifacts/scores/${data.name}/${item.variant}/seed${item.seed}
    deps:
      - bin/run-notebook
      - notebooks/score.ipynb
      - stages/config.py
      - stages/dag/evaluate.py
      - stages/datasets/realism.py
      - stages/datasets/schema.py
      - stages/datasets/triplets.py
      - stages/depth
      - stages/enhance
      - stages/evaluation/metrics.py
      - stages/evaluation/sanity.py
      - stages/evaluation/scoring.py
      - stages/evaluation/statistics.py
      - stages/imaging.py
      - stages/io.py
      - stages/methods
      - stages/tooling/layout.py
      - stages/tooling/pipeline.py
      - stages/tooling/stage_table.py
      - stages/training
      - ${data.dir}
      - artifacts/train_night/${item.variant}/seed${item.seed}/checkpoints/best.pt
    params:
      - evaluate
    outs:
      - artifacts/scores/${data.name}/${item.variant}/seed${item.seed}
      - artifacts/notebooks/score_${item.variant}_seed${item.seed}.ipynb

  score_denoised:
    matrix:
      variant: ${denoised_night_methods}
      seed: ${seeds}
    cmd: >-
      bin/run-notebook notebooks/score.ipynb artifacts/notebooks/score_${item.variant}_seed${item.seed}.ipynb
      -p params_path params.yaml -p method ${item.variant} -p seed ${item.seed} -p data_dir ${data.dir}
      -p checkpoint artifacts/train_night/${item.variant}/seed${item.seed}/checkpoints/best.pt
      -p out_dir artifacts/scores/${data.name}/${item.variant}/seed${item.seed}
    deps:
      - bin/run-notebook
      - notebooks/score.ipynb
      - stages/config.py
      - stages/dag/evaluate.py
      - stages/datasets/realism.py
      - stages/datasets/schema.py
      - stages/datasets/triplets.py
      - stages/depth
      - stages/enhance
      - stages/evaluation/metrics.py
      - stages/evaluation/sanity.py
      - stages/evaluation/scoring.py
      - stages/evaluation/statistics.py
      - stages/imaging.py
      - stages/io.py
      - stages/methods
      - stages/tooling/layout.py
      - stages/tooling/pipeline.py
      - stages/tooling/stage_table.py
      - stages/training
      - ${data.dir}
      - artifacts/train_night/${item.variant}/seed${item.seed}/checkpoints/best.pt
    params:
      - evaluate
    outs:
      - artifacts/scores/${data.name}/${item.variant}/seed${item.seed}
      - artifacts/notebooks/score_${item.variant}_seed${item.seed}.ipynb

  # The day prior of each seed, scored on the test frames (row day), on their matched day views
  # (row oracle_day_views: the ceiling of a night method of this budget) and on the test frames
  # with BatchNorm statistics re-estimated on the night training frames as md2's night run of
  # that seed does before each validation (row day_night_bn: the floor, no training).
  score_day:
    matrix:
      row: [day, oracle_day_views, day_night_bn]
      seed: ${seeds}
    cmd: >-
      bin/run-notebook notebooks/score.ipynb artifacts/notebooks/score_${item.row}_seed${item.seed}.ipynb
      -p params_path params.yaml -p method ${item.row} -p seed ${item.seed} -p data_dir ${data.dir}
      -p checkpoint artifacts/train_day/seed${item.seed}/checkpoints/best.pt
      -p out_dir artifacts/scores/${data.name}/${item.row}/seed${item.seed}
    deps:
      - bin/run-notebook
      - notebooks/score.ipynb
      - stages/config.py
      - stages/dag/evaluate.py
      - stages/datasets/realism.py
      - stages/datasets/schema.py
      - stages/datasets/triplets.py
      - stages/depth
      - stages/enhance
      - stages/evaluation/metrics.py
      - stages/evaluation/sanity.py
      - stages/evaluation/scoring.py
      - stages/evaluation/statistics.py
      - stages/imaging.py
      - stages/io.py
      - stages/methods
      - stages/tooling/layout.py
      - stages/tooling/pipeline.py
      - stages/tooling/stage_table.py
      - stages/training
      - ${data.dir}
      - artifacts/train_day/seed${item.seed}/checkpoints/best.pt
    params:
      - evaluate
      - train_common
      - train_night.md2
    outs:
      - artifacts/scores/${data.name}/${item.row}/seed${item.seed}
      - artifacts/notebooks/score_${item.row}_seed${item.seed}.ipynb

  # The sanity rows, then the day prior's and every variant's runs gathered (mean over seeds);
  # metrics/<dataset>.json is the small headline file git tracks (dvc exp show compares it).
  evaluate:
    cmd: >-
      bin/run-notebook notebooks/evaluate.ipynb artifacts/notebooks/evaluate.ipynb
      -p params_path params.yaml -p data_dir ${data.dir} -p metrics_dir artifacts/metrics/${data.name}
      -p predictions_dir artifacts/predictions/${data.name} -p scores_dir artifacts/scores/${data.name}
      -p headline_path metrics/${data.name}.json
    deps:
      - bin/run-notebook
      - notebooks/evaluate.ipynb
      - stages/config.py
      - stages/dag/evaluate.py
      - stages/datasets/realism.py
      - stages/datasets/schema.py
      - stages/datasets/triplets.py
      - stages/depth
      - stages/enhance
      - stages/evaluation/metrics.py
      - stages/evaluation/sanity.py
      - stages/evaluation/scoring.py
      - stages/evaluation/statistics.py
      - stages/imaging.py
      - stages/io.py
      - stages/methods
      - stages/tooling/layout.py
      - stages/tooling/pipeline.py
      - stages/tooling/stage_table.py
      - stages/training
      - ${data.dir}
      - artifacts/scores/${data.name}
    params:
      - evaluate
      - night_methods
      - denoised_night_methods
      - seeds
    outs:
      - artifacts/metrics/${data.name}
      - artifacts/predictions/${data.name}
      - artifacts/notebooks/evaluate.ipynb
    metrics:
      - metrics/${data.name}.json:
          cache: false

  report:
    cmd: >-
      bin/run-notebook notebooks/report.ipynb artifacts/notebooks/report.ipynb
      -p params_path params.yaml -p metrics_dir artifacts/metrics/${data.name}
      -p baselines_dir artifacts/baselines/${data.name} -p data_dir ${data.dir}
      -p out_dir artifacts/report -p predictions_dir artifacts/predictions/${data.name}
      -p runs_dir artifacts
    deps:
      - bin/run-notebook
      - notebooks/report.ipynb
      - stages/config.py
      - stages/dag/report.py
      - stages/datasets/schema.py
      - stages/evaluation/curves.py
      - stages/evaluation/metrics.py
      - stages/evaluation/scoring.py
      - stages/evaluation/statistics.py
      - stages/evaluation/tables_and_figures.py
      - stages/imaging.py
      - stages/io.py
      - stages/tooling/display.py
      - stages/tooling/layout.py
      - stages/tooling/pipeline.py
      - stages/tooling/stage_table.py
      - stages/training/__init__.py
      - stages/training/tracking.py
      - artifacts/metrics/${data.name}
      - artifacts/predictions/${data.name}
      - artifacts/baselines/${data.name}/enhancement.json
      # the learning curves (every seed's day prior and SIE); each night run's curves come
      # with its checkpoint, whose scores are in artifacts/metrics above
      - artifacts/train_day
      - artifacts/pretrain_sie
    params:
      - report
    outs:
      - artifacts/report
      - artifacts/notebooks/report.ipynb

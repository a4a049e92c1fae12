# The nightsteps pipeline. Every stage executes notebooks/<stage>.ipynb with papermill into
# artifacts/notebooks/ and calls a tested run(cfg) in stages/. Values in ${...} come from
# params.yaml (DVC templating): `data` picks the dataset every stage after it reads, `raw`
# says where the real datasets live on this machine.
#
#   make repro                      = dvc repro report   (main job on the current profile)
#   dvc repro prepare_nuscenes      (real data: see docs/datasets.md)
#   dvc exp run -S train_night.steps.loss.sie_weight=0.1
#   dvc exp run -S 'denoised_night_methods=[steps_dn]'   (adds train_denoiser + the denoised STEPS)
#
# The prepare_* stages read folders outside the repo (not hashed by DVC: they are the
# user's read-only copies of nuScenes, RobotCar, CARLA-EPE); they run only when `data.dir`
# points at their output or when named.
stages:
  generate:
    cmd: >-
      mkdir -p artifacts/notebooks && papermill --no-progress-bar notebooks/generate.ipynb artifacts/notebooks/generate.ipynb
      -p params_path params.yaml -p out_dir data/synthnight -p figures_dir artifacts/generate
    deps:
      - notebooks/generate.ipynb
      - stages/generate.py
      - stages/datasets/synthnight
      - stages/datasets/schema.py
      - stages/datasets/realism.py
      - stages/evaluation/regions.py
    params:
      - generate
    outs:
      - data/synthnight
      - artifacts/generate
      - artifacts/notebooks/generate.ipynb:
          cache: false

  prepare_nuscenes:
    cmd: >-
      mkdir -p artifacts/notebooks && papermill --no-progress-bar notebooks/prepare_nuscenes.ipynb artifacts/notebooks/prepare_nuscenes.ipynb
      -p params_path params.yaml -p src_dir ${raw.nuscenes} -p out_dir data/nuscenes
    deps:
      - notebooks/prepare_nuscenes.ipynb
      - stages/prepare_nuscenes.py
      - stages/datasets/nuscenes.py
      - stages/datasets/splits
    params:
      - prepare_nuscenes
      - raw.nuscenes
    outs:
      - data/nuscenes
      - artifacts/notebooks/prepare_nuscenes.ipynb:
          cache: false

  prepare_robotcar:
    cmd: >-
      mkdir -p artifacts/notebooks && papermill --no-progress-bar notebooks/prepare_robotcar.ipynb artifacts/notebooks/prepare_robotcar.ipynb
      -p params_path params.yaml -p src_dir ${raw.robotcar} -p out_dir data/robotcar
    deps:
      - notebooks/prepare_robotcar.ipynb
      - stages/prepare_robotcar.py
      - stages/datasets/robotcar.py
      - stages/datasets/splits
    params:
      - prepare_robotcar
      - raw.robotcar
    outs:
      - data/robotcar
      - artifacts/notebooks/prepare_robotcar.ipynb:
          cache: false

  prepare_carla_epe:
    cmd: >-
      mkdir -p artifacts/notebooks && papermill --no-progress-bar notebooks/prepare_carla_epe.ipynb artifacts/notebooks/prepare_carla_epe.ipynb
      -p params_path params.yaml -p src_dir ${raw.carla_epe} -p out_dir data/carla_epe
    deps:
      - notebooks/prepare_carla_epe.ipynb
      - stages/prepare_carla_epe.py
      - stages/datasets/carla_epe.py
    params:
      - prepare_carla_epe
      - raw.carla_epe
    outs:
      - data/carla_epe
      - artifacts/notebooks/prepare_carla_epe.ipynb:
          cache: false

  baselines:
    cmd: >-
      mkdir -p artifacts/notebooks && papermill --no-progress-bar notebooks/baselines.ipynb artifacts/notebooks/baselines.ipynb
      -p params_path params.yaml -p data_dir ${data.dir} -p out_dir artifacts/baselines/${data.name}
    deps:
      - notebooks/baselines.ipynb
      - stages/baselines.py
      - stages/enhance/classical.py
      - stages/enhance/masks.py
      - ${data.dir}
    params:
      - baselines
    outs:
      - artifacts/baselines/${data.name}/enhancement.png
      - artifacts/baselines/${data.name}/enhancement.md:
          cache: false
      - artifacts/notebooks/baselines.ipynb:
          cache: false
    metrics:
      - artifacts/baselines/${data.name}/enhancement.json:
          cache: false

  train_day:
    cmd: >-
      mkdir -p artifacts/notebooks && papermill --no-progress-bar notebooks/train_day.ipynb artifacts/notebooks/train_day.ipynb
      -p params_path params.yaml -p data_dir ${data.dir} -p out_dir artifacts/train_day
    deps:
      - notebooks/train_day.ipynb
      - stages/train.py
      - stages/methods
      - stages/depth
      - stages/training
      - ${data.dir}
    params:
      - train_common
      - train_day
    outs:
      - artifacts/train_day/checkpoints
      - artifacts/train_day/summary.json:
          cache: false
      - artifacts/notebooks/train_day.ipynb:
          cache: false
    plots:
      - artifacts/train_day/dvclive/plots/metrics:
          x: step
          cache: false

  pretrain_sie:
    cmd: >-
      mkdir -p artifacts/notebooks && papermill --no-progress-bar notebooks/pretrain_sie.ipynb artifacts/notebooks/pretrain_sie.ipynb
      -p params_path params.yaml -p data_dir ${data.dir} -p out_dir artifacts/pretrain_sie
    deps:
      - notebooks/pretrain_sie.ipynb
      - stages/train.py
      - stages/enhance/sie.py
      - stages/training
      - ${data.dir}
    params:
      - train_common
      - pretrain_sie
    outs:
      - artifacts/pretrain_sie/checkpoints
      - artifacts/pretrain_sie/summary.json:
          cache: false
      - artifacts/notebooks/pretrain_sie.ipynb:
          cache: false
    plots:
      - artifacts/pretrain_sie/dvclive/plots/metrics:
          x: step
          cache: false

  train_night:
    foreach: ${night_methods}
    do:
      cmd: >-
        mkdir -p artifacts/notebooks && papermill --no-progress-bar notebooks/train_night.ipynb artifacts/notebooks/train_night_${item}.ipynb
        -p params_path params.yaml -p variant ${item} -p data_dir ${data.dir}
        -p out_dir artifacts/train_night/${item}
        -p day_checkpoint artifacts/train_day/checkpoints/best.pt
        -p sie_checkpoint artifacts/pretrain_sie/checkpoints/best.pt
      deps:
        - notebooks/train_night.ipynb
        - stages/train.py
        - stages/methods
        - stages/depth
        - stages/enhance
        - stages/training
        - ${data.dir}
        - artifacts/train_day/checkpoints
        - artifacts/pretrain_sie/checkpoints
      params:
        - train_common
        - train_night.${item}
      outs:
        - artifacts/train_night/${item}/checkpoints
        - artifacts/train_night/${item}/summary.json:
            cache: false
        - artifacts/notebooks/train_night_${item}.ipynb:
            cache: false
      plots:
        - artifacts/train_night/${item}/dvclive/plots/metrics:
            x: step
            cache: false

  train_denoiser:
    cmd: >-
      mkdir -p artifacts/notebooks && papermill --no-progress-bar notebooks/train_denoiser.ipynb artifacts/notebooks/train_denoiser.ipynb
      -p params_path params.yaml -p data_dir ${data.dir} -p out_dir artifacts/train_denoiser
    deps:
      - notebooks/train_denoiser.ipynb
      - stages/train.py
      - stages/enhance/denoiser.py
      - stages/training
      - ${data.dir}
    params:
      - train_common
      - train_denoiser
    outs:
      - artifacts/train_denoiser/checkpoints
      - artifacts/train_denoiser/summary.json:
          cache: false
      - artifacts/notebooks/train_denoiser.ipynb:
          cache: false
    plots:
      - artifacts/train_denoiser/dvclive/plots/metrics:
          x: step
          cache: false

  # The variants with `denoise: true` (none in the default profile): the same training as
  # train_night, on frames passed through the frozen train_denoiser model first.
  train_night_denoised:
    foreach: ${denoised_night_methods}
    do:
      cmd: >-
        mkdir -p artifacts/notebooks && papermill --no-progress-bar notebooks/train_night.ipynb artifacts/notebooks/train_night_${item}.ipynb
        -p params_path params.yaml -p variant ${item} -p data_dir ${data.dir}
        -p out_dir artifacts/train_night/${item}
        -p day_checkpoint artifacts/train_day/checkpoints/best.pt
        -p sie_checkpoint artifacts/pretrain_sie/checkpoints/best.pt
        -p denoiser_checkpoint artifacts/train_denoiser/checkpoints/best.pt
      deps:
        - notebooks/train_night.ipynb
        - stages/train.py
        - stages/methods
        - stages/depth
        - stages/enhance
        - stages/training
        - ${data.dir}
        - artifacts/train_day/checkpoints
        - artifacts/pretrain_sie/checkpoints
        - artifacts/train_denoiser/checkpoints
      params:
        - train_common
        - train_night.${item}
      outs:
        - artifacts/train_night/${item}/checkpoints
        - artifacts/train_night/${item}/summary.json:
            cache: false
        - artifacts/notebooks/train_night_${item}.ipynb:
            cache: false
      plots:
        - artifacts/train_night/${item}/dvclive/plots/metrics:
            x: step
            cache: false

  evaluate:
    cmd: >-
      mkdir -p artifacts/notebooks && papermill --no-progress-bar notebooks/evaluate.ipynb artifacts/notebooks/evaluate.ipynb
      -p params_path params.yaml -p data_dir ${data.dir}
      -p metrics_dir artifacts/metrics/${data.name} -p predictions_dir artifacts/predictions/${data.name}
      -p checkpoints_root artifacts
    deps:
      - notebooks/evaluate.ipynb
      - stages/evaluate.py
      - stages/evaluation
      - stages/methods
      - stages/pipeline.py
      - ${data.dir}
      - artifacts/train_day/checkpoints
      - artifacts/train_night
    params:
      - evaluate
      - night_methods
      - denoised_night_methods
    outs:
      - artifacts/predictions/${data.name}
      - artifacts/notebooks/evaluate.ipynb:
          cache: false
    metrics:
      - artifacts/metrics/${data.name}:
          cache: false

  report:
    cmd: >-
      mkdir -p artifacts/notebooks && papermill --no-progress-bar notebooks/report.ipynb artifacts/notebooks/report.ipynb
      -p params_path params.yaml -p data_dir ${data.dir}
      -p metrics_dir artifacts/metrics/${data.name} -p predictions_dir artifacts/predictions/${data.name}
      -p baselines_dir artifacts/baselines/${data.name} -p out_dir artifacts/report
    deps:
      - notebooks/report.ipynb
      - stages/report.py
      - stages/evaluation/report.py
      - artifacts/metrics/${data.name}
      - artifacts/predictions/${data.name}
      - artifacts/baselines/${data.name}/enhancement.json
    params:
      - report
    outs:
      - artifacts/report
      - artifacts/notebooks/report.ipynb:
          cache: false

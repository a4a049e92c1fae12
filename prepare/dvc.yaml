# Real-dataset preparation, apart from the main DAG: `dvc repro` and `dvc exp run` read the
# top-level dvc.yaml, so they never reach these stages (the raw folders exist only on machines
# that hold a copy of nuScenes / RobotCar / CARLA-EPE). Run one by naming it, from the
# repository root (docs/datasets.md):
#
#   .venv/bin/dvc repro prepare/dvc.yaml:prepare_nuscenes
#
# Each writes data/<dataset>/ in the project's schema; with `data.dir` pointing there the main
# DAG reads it like SynthNight. The raw folders (`raw.*` in params.yaml) lie outside the
# repository and are not hashed by DVC: they are the user's read-only copies. Stages run in the
# repository root (wdir: ..) and read its params.yaml.
#
# Written by `python -m stages.tooling.dvc_yaml` from stages/tooling/stage_table.py: edit the
# table, not this file (`make check` fails when they differ). The code deps of each stage are
# the stages/ files its notebook and entry point import, transitively.
vars:
  - ../params.yaml
stages:
  prepare_nuscenes:
    wdir: ..
    cmd: >-
      bin/run-notebook notebooks/prepare_nuscenes.ipynb artifacts/notebooks/prepare_nuscenes.ipynb
      -p params_path params.yaml -p src_dir ${raw.nuscenes} -p out_dir data/nuscenes
    deps:
      - bin/run-notebook
      - notebooks/prepare_nuscenes.ipynb
      - stages/config.py
      - stages/dag/prepare_nuscenes.py
      - stages/datasets/nuscenes.py
      - stages/datasets/prepared.py
      - stages/datasets/schema.py
      - stages/datasets/splits
      - stages/io.py
      - stages/tooling/layout.py
      - stages/tooling/pipeline.py
      - stages/tooling/stage_table.py
    params:
      - params.yaml:
          - prepare_nuscenes
          - raw.nuscenes
    outs:
      - data/nuscenes
      - artifacts/notebooks/prepare_nuscenes.ipynb

  prepare_robotcar:
    wdir: ..
    cmd: >-
      bin/run-notebook notebooks/prepare_robotcar.ipynb artifacts/notebooks/prepare_robotcar.ipynb
      -p params_path params.yaml -p src_dir ${raw.robotcar} -p out_dir data/robotcar
    deps:
      - bin/run-notebook
      - notebooks/prepare_robotcar.ipynb
      - stages/config.py
      - stages/dag/prepare_robotcar.py
      - stages/datasets/prepared.py
      - stages/datasets/robotcar.py
      - stages/datasets/robotcar_raw.py
      - stages/datasets/schema.py
      - stages/datasets/splits
      - stages/io.py
      - stages/tooling/layout.py
      - stages/tooling/pipeline.py
      - stages/tooling/stage_table.py
    params:
      - params.yaml:
          - prepare_robotcar
          - raw.robotcar
    outs:
      - data/robotcar
      - artifacts/notebooks/prepare_robotcar.ipynb

  prepare_carla_epe:
    wdir: ..
    cmd: >-
      bin/run-notebook notebooks/prepare_carla_epe.ipynb artifacts/notebooks/prepare_carla_epe.ipynb
      -p params_path params.yaml -p src_dir ${raw.carla_epe} -p out_dir data/carla_epe
    deps:
      - bin/run-notebook
      - notebooks/prepare_carla_epe.ipynb
      - stages/config.py
      - stages/dag/prepare_carla_epe.py
      - stages/datasets/carla_epe.py
      - stages/datasets/prepared.py
      - stages/datasets/schema.py
      - stages/datasets/splits
      - stages/io.py
      - stages/tooling/layout.py
      - stages/tooling/pipeline.py
      - stages/tooling/stage_table.py
    params:
      - params.yaml:
          - prepare_carla_epe
          - raw.carla_epe
    outs:
      - data/carla_epe
      - artifacts/notebooks/prepare_carla_epe.ipynb

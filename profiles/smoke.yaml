# Smoke profile (overlay on default.yaml): every stage in seconds; what the tests use.
generate: {height: 48, width: 160, day_train_sequences: 2, night_train_sequences: 2, night_val_sequences: 2, night_test_sequences: 2,
  day_test_sequences: 2, train_frames: 6, eval_frames: 6, workers: 1, contact_rows: 2, realism_stride: 1}
train_common:
  init: day
  model: {encoder_layers: 18, encoder_width: 0.125, pose_layers: 18, pose_width: 0.125, num_scales: 2, disc_width: 0.125,
    pool_size: 4}
  data: {height: 64, width: 96, max_val_images: 2, augment: false}
  sie: {calibration_channels: 4}
  denoiser: {width: 4, num_blocks: 1}
  engine: {batch_size: 2, max_steps: 2, val_every: 0, ckpt_every: 1, log_every: 1, device: cpu}
train_day:
  engine: {max_steps: 3}
pretrain_sie:
  engine: {max_steps: 2}
train_denoiser:
  engine: {max_steps: 2}
train_night:
  md2:
    engine: {max_steps: 2}
  md2_aa:
    engine: {max_steps: 2}
  oracle_md2:
    engine: {max_steps: 2}
  he:
    engine: {max_steps: 2}
  rnw:
    engine: {max_steps: 2}
  steps:
    engine: {max_steps: 2}
  steps_nomask:
    engine: {max_steps: 2}
  steps_mh:
    engine: {max_steps: 2}
  steps_separate:
    engine: {max_steps: 2}
  steps_denoise:
    engine: {max_steps: 2}
# one seed and three night methods keep the smoke DAG short (he is md2 on HE inputs: its
# preprocessing is unit-tested, and the DAG adds nothing for it)
seeds: [1024]
night_methods: [md2, rnw, steps, oracle_md2]
# the smoke DAG runs the denoised branch too (train_denoiser, train_night_denoised)
denoised_night_methods: [steps_denoise]
baselines: {figure_frames: 1}
evaluate: {max_images: 3, save_predictions: 1}
report: {figure_frames: 1}

# Train sections of the default profile (`dvc repro` on a 2-core laptop CPU, whole DAG within
# 30 minutes). Budget: train_day ~4-5 min, pretrain_sie ~1 min, each train_night variant
# ~3 min, from bench/bench_train.py step times (see the stages/train.py report figures).
# Every night variant trains the same number of steps from the same start (init: day).
train_common:
  init: day
  model:
    encoder_layers: 18
    encoder_width: 0.5
    pose_layers: 18
    pose_width: 0.5
    num_scales: 4
    min_depth: 0.1
    max_depth: 100.0
    # from scratch the pose net otherwise settles on sideways motion within the budget
    pose_init_translation: [0.0, 0.0, -0.1]
    disc_width: 0.5
    pool_size: 50
  loss: {ssim_alpha: 0.85, smoothness: 1.0e-3, gan_weight: 4.0e-4, sie_weight: 0.15,
         mask_a: 0.1, mask_b: 0.9, mask_p: 5.0, mask_q: 5.0, static_quantile: 0.2, static_momentum: 0.98}
  data: {height: 64, width: 192, frame_ids: [0, -1, 1], augment: false, max_val_images: 24}
  sie: {stages: 3, lr: 1.0e-4, weight_decay: 3.0e-4}
  denoiser: {width: 16, num_blocks: 2}
  unit: steps
  engine: {seed: 1024, batch_size: 4, num_workers: 0, lr: 2.0e-4, schedule: constant, max_steps: 400,
           device: auto, deterministic: true, ckpt_every: 100, val_every: 100, log_every: 10}
train_day:
  method: md2
  init: scratch
  # no day validation split in the schema: the day prior is selected on day_test
  data: {train_split: day_train, val_split: day_test, day_split: ""}
  engine: {lr: 5.0e-4, max_steps: 900, schedule: step, step_at: [700], gamma: 0.5}
pretrain_sie:
  method: sie
  data: {train_split: night_train, val_split: night_val}
  engine: {batch_size: 8, max_steps: 300}
train_denoiser:
  method: denoiser
  data: {train_split: night_train, val_split: night_val}
  engine: {batch_size: 4, max_steps: 200, val_every: 100}
train_night:
  md2: {method: md2}
  he: {method: md2, input_enhancement: he}
  rnw: {method: rnw, input_enhancement: mcie, loss: {static_mask: true}}
  steps: {method: steps, mask: muc, joint: true, sie_init: pretrained, loss: {static_mask: true}}
  steps_nomask: {method: steps, mask: none, joint: true, sie_init: pretrained, loss: {static_mask: true}}
  steps_mh: {method: steps, mask: mh, joint: true, sie_init: pretrained, loss: {static_mask: true}}
  steps_separate: {method: steps, mask: none, joint: false, sie_init: pretrained, loss: {static_mask: true}}

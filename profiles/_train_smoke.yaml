# Train sections of the smoke profile (tests: seconds per stage). Overlay on the default
# profile's train sections: tiny nets, 2 steps, 64x96 network input (SynthNight smoke renders
# 48x160; inputs must be multiples of 32 and >= 64).
train_common:
  init: day
  model: {encoder_layers: 18, encoder_width: 0.125, pose_layers: 18, pose_width: 0.125, num_scales: 2,
          disc_width: 0.125, pool_size: 4}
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
  md2: {engine: {max_steps: 2}}
  he: {engine: {max_steps: 2}}
  rnw: {engine: {max_steps: 2}}
  steps: {engine: {max_steps: 2}}
  steps_nomask: {engine: {max_steps: 2}}
  steps_mh: {engine: {max_steps: 2}}
  steps_separate: {engine: {max_steps: 2}}

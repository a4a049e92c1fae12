train_common:
  model: {encoder_layers: 18, encoder_width: 0.5, pose_layers: 18, pose_width: 0.5, num_scales: 4, disc_width: 0.5}
  data: {height: 64, width: 192, max_val_images: 24}
  engine: {seed: 1024, batch_size: 8, lr: 2.0e-4, max_steps: 300, device: auto, ckpt_every: 100, val_every: 100, log_every: 10}
train_night:
  md2: {method: md2}
  he: {method: md2, input_enhancement: he}
  rnw: {method: rnw, input_enhancement: mcie, loss: {static_mask: true}}
  steps: {method: steps, mask: muc, loss: {static_mask: true}}

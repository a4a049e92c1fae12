# Paper profile for nuscenes (overlay on default.yaml): the release's nuScenes config (GPU), line
# by line in docs/release_configs.md (each difference there is a stated choice).
# Prepare the data first: see docs/datasets.md.
data: {name: nuscenes, dir: data/nuscenes}
# the paper's nuScenes STEPS row uses denoised frames (AbsRel 0.292; 0.303 without)
denoised_night_methods: [steps_denoise]
train_common:
  init: day
  model: {encoder_layers: 50, encoder_width: 1.0, pose_layers: 18, pose_width: 1.0, num_scales: 5, min_depth: 0.1,
    max_depth: 100.0, disc_width: 1.0, pool_size: 50, imagenet_weights: '', pose_imagenet_weights: '',
    pose_init_translation: [0.0, 0.0, 0.0], init_depth: null}
  loss: {ssim_alpha: 0.85, smoothness: 0.001, automask: true, photometric_resolution: full,
    gan_weight: 0.0004, sie_weight: 0.15, mask_a: 0.1,
    mask_b: 0.9, mask_p: 5.0, mask_q: 5.0, mask_lb_floor: 0.92, static_quantile: 0.2, static_momentum: 0.98}
  data:
    height: 384
    width: 768
    frame_ids: [0, -1, 1]
    augment: true
    max_val_images: 200
  # train_frames target: the SIE's loss on frame 0 only, as released (the release runs the SIE
  # per frame and per scale and keeps frame 0's loss averaged over 5 scales; we run it at full
  # resolution: docs/release_configs.md)
  sie: {stages: 3, lr: 0.0001, weight_decay: 0.0003, smooth_sigma: 10.0, train_frames: target,
    init_offset: 0.5, smooth_value_scale: 1.0,
    illumination_channels: 1}
  unit: epochs
  engine:
    seed: 1024
    batch_size: 1
    num_workers: 4
    optimizer: adam
    lr: 0.0001
    weight_decay: 0.0
    schedule: step
    step_at: [15]
    gamma: 0.5
    max_steps: 30
    device: cuda
    amp: false
    ckpt_every: 2000
    val_every: 2000
    log_every: 50
train_day:
  method: md2
  init: scratch
  data: {train_split: day_train, val_split: day_test, day_split: ''}
  engine:
    max_steps: 20
    step_at: [15]
    gamma: 0.5
pretrain_sie:
  method: sie
  data: {train_split: night_train, val_split: night_val}
  engine:
    max_steps: 5
    step_at: [4]
    gamma: 0.5
    batch_size: 8
train_denoiser:
  method: denoiser
  data: {train_split: night_train, val_split: night_val}
  denoiser: {width: 128, num_blocks: 9, train_stride: 5, test_stride: 2, refine_steps: 8, crop_size: 160, lr: 0.0001}
  engine:
    max_steps: 10
    step_at: [8]
    gamma: 0.5
    batch_size: 8
train_night:
  md2: {method: md2}
  he: {method: md2, input_enhancement: he}
  rnw:
    method: rnw
    input_enhancement: mcie
    loss: {static_mask: true}
  # M_uc on (the paper; the authors say use_illu_mask should be true, the 04dfbbd config ships
  # False: mask: none is that)
  steps:
    method: steps
    mask: muc
    joint: true
    sie_init: scratch
    loss: {static_mask: true}
  steps_nomask:
    method: steps
    mask: none
    joint: true
    sie_init: scratch
    loss: {static_mask: true}
  steps_mh:
    method: steps
    mask: mh
    joint: true
    sie_init: scratch
    loss: {static_mask: true}
  steps_separate:
    method: steps
    mask: none
    joint: false
    sie_init: pretrained
    loss: {static_mask: true}
  steps_denoise:
    method: steps
    mask: muc
    joint: true
    sie_init: scratch
    denoise: true
    loss: {static_mask: true}
evaluate:
  cap_m: 60.0
  splits: [night_test, day_test]
  # md4all's protocol beside the paper's: its splits at 0.1-80 m, with and without median
  # scaling (docs/datasets.md)
  protocols: both
  md4all_cap_m: 80.0
# real footage has no matched day renderings of its night frames: no oracle_md2 row (it trains on
# them), and the headroom table names the day prior on the day views, which it lacks as well
night_methods: [md2, he, rnw, steps]
report: {night_ceiling: oracle_day_views}

# The default profile: `make repro` on a laptop CPU (2 cores), the whole DAG with three seeds
# per night method in about an hour (README). Complete: every other profile is an overlay on this file.
data: {name: synthnight, dir: data/synthnight}
raw: {nuscenes: /datasets/nuscenes, robotcar: /datasets/robotcar, carla_epe: /datasets/carla_epe}
# oracle_md2 is not a method but the ceiling: md2's recipe on the day renderings of the same frames
night_methods: [md2, he, rnw, steps, oracle_md2]
# variants with denoise: true (stage train_night_denoised, after train_denoiser); none by default
denoised_night_methods: []
# every night variant is trained once per seed (dvc.yaml's matrix: train_night@<variant>-<seed>);
# the report averages over them
seeds: [1024, 1, 2]  # three seeds per night method (make repro then takes about an hour on 2 cores); -S "seeds=[1024]" for one
generate:
  seed: 0
  height: 96
  width: 320
  fps: 10.0
  speed_mps: [6.0, 11.0]
  day_train_sequences: 8
  night_train_sequences: 8
  night_val_sequences: 2
  night_test_sequences: 4
  day_test_sequences: 2
  train_frames: 80
  eval_frames: 50
  robotcar_share: 0.5
  curvature_max: 0.006666666666666667
  max_depth_m: 250.0
  depth_cap_m: 40.0
  lidar_beams: 32
  lidar_azimuth_step_deg: 0.3
  workers: 2
  contact_rows: 4
  realism_stride: 5
prepare_nuscenes:
  version: v1.0-trainval
  name: nuscenes
  camera: CAM_FRONT
  selection: release
  splits_dir: ''
  frames: all
  width: 768
  height: 384
  resize_width: 768
  resize_height: 432
  crop_left: 0
  crop_top: 48
  night_val_count: 4
  night_val_scenes: []
  heldout_test_scenes: 1
  max_scenes: 0
  max_frames_per_scene: 0
  max_test_images: 0
  test_context: 0
  lidar_for: eval
  min_depth_m: 1.0
  max_lidar_dt_s: 0.05
  depth_cap_m: 60.0
  allow_missing: false
  md4all_splits: true
  md4all_overlap: drop_from_md4all
  md4all_max_scenes: 0
prepare_robotcar:
  name: robotcar
  source: exported
  sdk_models_dir: ''
  sdk_extrinsics_dir: ''
  lidar_dir: lms_front
  gt_pose_source: ins
  gt_window_before_s: 4.0
  gt_window_after_s: 4.0
  gt_min_depth_m: 0.1
  gt_max_depth_m: 100.0
  gt_sdk_interpolation: false
  day_session: 2014-12-09-13-21-02
  night_session: 2014-12-16-18-44-24
  image_dir: stereo/left
  depth_dir: depth
  depth_format: auto
  splits_dir: ''
  fx: 983.044006
  fy: 983.044006
  cx: 643.646973
  cy: 493.378998
  intrinsics_file: ''
  crop_width: 1152
  crop_height: 640
  width: 576
  height: 320
  night_val_count: 1
  night_val_chunks: []
  val_stride: 5
  max_chunks: 0
  max_frames_per_chunk: 0
  max_test_images: 0
  test_gap_s: 0.2
  fps: 16.0
  depth_cap_m: 60.0
  allow_missing: false
prepare_carla_epe:
  name: carla_epe
  rgb_dir: rgb
  depth_dir: depth
  depth_format: auto
  fov_deg: 90.0
  resize_width: 960
  resize_height: 540
  width: 768
  height: 384
  block_frames: 0
  day_sequences: []
  val_sequences: []
  test_sequences: []
  val_fraction: 0.1
  test_fraction: 0.1
  eval_stride: 1
  max_sequences: 0
  max_frames_per_sequence: 0
  fps: 10.0
  depth_cap_m: 40.0
baselines:
  methods: [none, he, clahe, mcie, nlm, nlm+clahe]
  split: night_test
  he_mode: luma
  clahe_clip_limit: 2.0
  clahe_grid: 8
  mcie_clip: 0.004
  nlm_strength: 10.0
  mh_low: 20.0
  mh_high: 200.0
  under_max: 0.05
  over_min: 0.9
  max_images: 0
  figure_frames: 3
train_common:
  # every key a trained stage reads is set here or in the stage's own section (tests/test_config.py
  # checks it), so no dataclass default decides a DAG run unseen; the sections below override
  method: md2
  init: day
  input_enhancement: none
  mask: none
  joint: true
  sie_init: pretrained
  denoise: false
  model:
    encoder_layers: 18
    encoder_width: 0.5
    pose_layers: 18
    pose_width: 0.5
    num_scales: 4
    min_depth: 0.1
    max_depth: 100.0
    pose_init_translation: [0.0, 0.0, -0.1]
    imagenet_weights: ''
    pose_imagenet_weights: ''
    # the untrained depth net's prediction, consistent with that initial motion: SynthNight's
    # median depth is ~13 m for ~0.85 m of motion per frame (ratio ~15), so 0.1 m <-> 1.5 m. The
    # released sigmoid(0) start (0.2 m) collapses to the far end of the range (docs/findings.md#the-day-prior-and-its-bounds)
    init_depth: 1.5
    disc_width: 0.5
    pool_size: 50
  # smoothness_order 2 (second-order smoothness, 0 on planes) and mask_out_of_view (warped samples outside
  # the source lose the minimum) did not pass section 7's rule on three day-prior seeds (section 19).
  # photometric_resolution per_scale_sfm: each scale's loss on the frames area-downsampled to its
  # disparity, K divided by 2^s (SfMLearner's and Monodepth's convention), not Monodepth2's
  # full-size upsampling; 0.8x the step time. Three seeds of train_day against `full`: day_test
  # AbsRel 0.322 -> 0.266 [-0.081, -0.033], the day views of night_test and night_val not
  # significantly changed; the pixel-centre K (per_scale) and the stride-grid frames
  # (per_scale_grid) did not pass (docs/findings.md#the-day-prior-and-its-bounds). The paper profiles keep `full`.
  # feature_metric > 0 adds FeatDepth's feature-metric term (stages/depth/feature_metric.py; a
  # feature net trained beside the depth net, or a feature_net run's used frozen through
  # feature_net_weights). At 0.01 (chosen over 0.1 on night_val's day views) neither form passed
  # section 7's rule on three day-prior seeds (day_test +0.023 n.s., frozen +0.030 [+0.006,
  # +0.059]; docs/findings.md#the-day-prior-and-its-bounds), so it is off.
  loss: {ssim_alpha: 0.85, smoothness: 0.001, gan_weight: 0.0004, sie_weight: 0.15, mask_a: 0.1, mask_b: 0.9, mask_p: 5.0,
    mask_q: 5.0, static_quantile: 0.2, static_momentum: 0.98, automask: true, photometric_resolution: per_scale_sfm,
    mask_lb_floor: 0.92, mh_low: 20.0, mh_high: 200.0, static_mask: false, smoothness_order: 1,
    mask_out_of_view: false, feature_metric: 0.0, feature_dis: 0.001, feature_cvt: 0.001,
    feature_net_weights: ''}
  data:
    height: 64
    width: 192
    # two more sources (-2, +2) made the day prior worse on three seeds (docs/findings.md#the-day-prior-and-its-bounds)
    frame_ids: [0, -1, 1]
    # augment (flip + colour jitter) for the day prior: -0.021 [-0.040, +0.004] on day_test over six
    # seeds, not significant; the protocol of its next test is in docs/findings.md#the-day-prior-and-its-bounds
    augment: false
    # 0 = every night_val frame (100): best.pt of a night run is picked on all of them, not on 24,
    # whose noise was as large as the differences between methods (docs/findings.md#the-sie)
    max_val_images: 0
    train_split: night_train
    train_views: frames
    val_split: night_val
    day_split: day_train
    val_gt: auto
    val_views: frames
  enhancement: {he_mode: luma, clahe_clip_limit: 2.0, clahe_grid: 8, mcie_clip_ratio: 0.004}
  # train_frames target: stages 2-3 and the SIE loss on frame 0 only. init_offset and
  # smooth_value_scale: the SIE starts near its input and its smoothness follows the image's edges,
  # so that its illumination tracks the input instead of saturating at 1 (docs/findings.md#the-sie;
  # the paper profiles keep the released 0.5 and 1). illumination_channels 3 (SCI's width; the
  # released grayscale SIE has 1): Phi_E's one first-layer ReLU closed on all but 0.4-8% of the
  # pixels in 3 of 8 pretraining seeds, leaving x = I + const (section 26; the paper profiles keep 1)
  sie: {stages: 3, lr: 0.0001, weight_decay: 0.0003, train_frames: target, init_offset: 0.12, smooth_value_scale: 255.0,
    illumination_channels: 3, calibration_channels: 16, calibration_blocks: 3, fidelity_weight: 0.5, smooth_weight: 1.0,
    smooth_sigma: 10.0, crop_size: 0}
  denoiser: {width: 16, num_blocks: 2, channels: 3, train_stride: 5, test_stride: 2, refine_steps: 0, refine_prob: 0.16,
    crop_size: 0, lr: 0.001, weight_decay: 0.0, init_weights: '', init_weights_key: ''}
  unit: steps
  # every trained stage ends with a tenfold lr decay (Monodepth2's schedule shape: x0.1 for the last
  # quarter) holding at least two validations, so that its last validations measure a settled net
  # rather than one noisy iterate: at a constant lr the night runs' validation AbsRel moved by 2-23%
  # (median 7%) between checkpoints 40 steps apart (docs/findings.md#the-night-penalty). Night runs: 160
  # steps, x0.1 at 120; the day prior x0.1 at 400 of 500 (its first 400 steps as before).
  # ema_decay 0: an average of the weights (0.99) left the day prior where it was (section 19) and
  # made RNW's night runs worse on night_test while flattening their curves (section 20).
  # bn_recalibration_batches 16: every validation (and so best.pt and every score) uses BatchNorm
  # statistics averaged over 16 fixed training batches with the current weights (precise BN), not
  # the momentum-0.1 running averages, which alone moved night_val AbsRel by 0.008 between two
  # validations of an annealed run (section 23). Training itself is unchanged.
  engine: {seed: 1024, batch_size: 4, num_workers: 0, lr: 0.0002, schedule: step, max_steps: 160, device: auto,
    deterministic: true, ckpt_every: 40, val_every: 20, log_every: 10, optimizer: adam, weight_decay: 0.0,
    betas: [0.9, 0.999], step_at: [120], gamma: 0.1, warmup_steps: 0, min_lr_ratio: 0.0, grad_clip: 0.0, val_batch_size: 0,
    amp: false, max_bad_steps: 5, ema_decay: 0.0, bn_recalibration_batches: 16, redraw_stream: ''}
train_day:
  method: md2
  init: scratch
  # selected on the matched *day* renderings of night_val: a day model chosen on day views;
  # on all 100 of them (not 24): its curve is noisy, and the night runs of its seed start
  # from the step it selects (docs/findings.md#seeds-and-intervals)
  data: {train_split: day_train, val_split: night_val, val_views: day_matched, day_split: '', max_val_images: 0}
  engine:
    lr: 0.0005
    max_steps: 500
    schedule: step
    step_at: [400]
    gamma: 0.1
    val_every: 50
    ckpt_every: 100
pretrain_sie:
  method: sie
  data: {train_split: night_train, val_split: night_val}
  sie: {lr: 0.001}  # the SIE's own group; 1e-4 (as released) barely moves it in a CPU budget
  # 800 steps: the validation loss flattens by step 650-800, and was still falling at 200
  # (docs/findings.md#the-day-prior-and-its-bounds); x0.1 from step 600 (the common schedule shape above)
  engine: {batch_size: 8, max_steps: 800, val_every: 50, ckpt_every: 50, schedule: step, step_at: [600], gamma: 0.1}
train_denoiser:
  method: denoiser
  data: {train_split: night_train, val_split: night_val}
  engine: {batch_size: 4, max_steps: 200, val_every: 50, step_at: [150]}
train_night:
  md2: {method: md2}
  # the oracle row (docs/findings.md#the-night-penalty): md2's night run (same day-prior start, steps,
  # schedule and seed) on the matched day renderings of the night training frames, validated and
  # scored on the day renderings of night_val / night_test: the same budget, the night taken away
  oracle_md2:
    method: md2
    data: {train_views: day_matched, val_views: day_matched}
  he: {method: md2, input_enhancement: he}
  # the A/A row (docs/benchmark_design.md): md2 a second time per seed chain, its batch order
  # drawn from another seed, every other stream shared; md2 - md2_aa is the noise floor
  md2_aa:
    method: md2
    engine: {redraw_stream: order}
  rnw:
    method: rnw
    input_enhancement: mcie
    loss: {static_mask: true}
  steps:
    method: steps
    mask: muc
    joint: true
    sie_init: pretrained
    loss: {static_mask: true}
  steps_nomask:
    method: steps
    mask: none
    joint: true
    sie_init: pretrained
    loss: {static_mask: true}
  steps_mh:
    method: steps
    mask: mh
    joint: true
    sie_init: pretrained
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
    sie_init: pretrained
    denoise: true
    loss: {static_mask: true}
  # the pretrained SIE frozen in front of Monodepth2 (no GAN, no mask): how much of STEPS is the
  # enhancer alone (not in night_methods: add it there to train and score it)
  sie_md2: {method: sie_md2}
evaluate:
  cap_m: null
  min_depth_m: 1.0e-05
  median_scaling: true
  resize: nearest
  crop: null
  clip: true
  region_min_pixels: 1
  under_max: 0.05
  over_min: 0.9
  camera_height_m: 1.5
  ground_far_m: null
  constant_depth_m: 10.0
  noise_sigma: 0.1
  noise_seed: 0
  splits: [night_test, day_test]
  gt_kinds: [dense, sparse]
  max_images: 0
  save_predictions: 4
  protocols: steps
  md4all_splits: [md4all_night_val, md4all_day_val, md4all_rain_val, md4all_night_test, md4all_day_test]
  md4all_cap_m: null
  md4all_min_depth_m: 0.1
  md4all_crop: null
  # the chain statistic of these pairs (and of Table II's steps and every A/A row) goes to
  # metrics/<dataset>.json as "differences" (docs/benchmark_design.md)
  differences: [[steps, rnw], [rnw, md2], [steps, md2], [he, md2], [md2, oracle_md2], [day_night_bn, day],
    [md2, day_night_bn]]
  ablation_steps: [rnw, steps_separate, steps_nomask, steps_mh, steps, steps_denoise]
report:
  title: nightsteps results
  split: night_test
  gt_kind: dense
  extra_splits: [day_test]
  method_order: [day, day_night_bn, oracle_day_views, oracle_md2, md2, he, rnw, steps]
  figure_frames: 3
  colormap: magma
  error_max: 0.5
  # md2 - oracle_md2: the night penalty, with its interval; day_night_bn - day: what the night
  # frames' BatchNorm statistics alone buy; md2 - day_night_bn: what night training adds to them
  comparisons: [[steps, rnw], [rnw, md2], [steps, md2], [he, md2], [md2, oracle_md2], [day_night_bn, day],
    [md2, day_night_bn]]
  ablation: [[RNW, rnw], [separate SIE, steps_separate], [joint SIE, steps_nomask], [joint + M_h, steps_mh],
    [joint + M_uc, steps], [joint + M_uc + denoise, steps_denoise]]
  night_floor: md2
  night_ceiling: oracle_md2
  # per-region intervals (the paper's Fig. 5): RNW, joint SIE, joint + M_uc
  region_comparisons: [[rnw, md2], [steps_nomask, rnw], [steps, steps_nomask], [steps, rnw]]

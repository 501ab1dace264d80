model:
  grid:
    x_range:
    - -70.4
    - 70.4
    y_range:
    - -40.0
    - 40.0
    z_range:
    - -3.0
    - 1.0
    cell: 0.4
    stride: 2
  split: extractor
  extractor_channels: 64
  extractor_layers: 1
  absolute_xy: true
  point_axes: sensor
  max_points_per_pillar: 32
  pfn_channels: 32
  block1_channels: 64
  block1_layers: 2
  block2_channels: 128
  block2_layers: 2
  up_channels: 64
  channels: 128
  bn_momentum: 0.1
  occupancy_dilation: 3
  anchor_size:
  - 3.9
  - 1.6
  - 1.56
  anchor_z: -1.0
  anchor_rotations:
  - 0.0
  - 1.5707963267948966
  pos_iou: 0.6
  neg_iou: 0.45
  focal_alpha: 0.25
  focal_gamma: 2.0
  smooth_l1_beta: 0.1111111111111111
  cls_weight: 1.0
  reg_weight: 2.0
  dir_weight: 0.2
  dir_offset: 0.7853981633974483
  name: pillars
train:
  batch_size: 2
  epochs: 20
  steps: 1200
  lr: 0.001
  weight_decay: 0.01
  schedule: onecycle
  pct_start: 0.1
  grad_clip: 10.0
  seed: 0
  augment: true
  min_points: 1
  sender_only_weight: 1.0
  max_senders: null
  val_every: 150
  val_frames: 108
  ckpt_every: 50
  ckpt_minutes: 5.0
  log_every: 10
  num_workers: 0
  point_drop: 0.15
  intensity_jitter: 0.2
  gt_sampling: 6
  gt_bank_frames: 200
  sender_rotation_deg: 0.0
  rotation_deg: 180.0
  cache_gb: 5.0
  freeze: []
  codec_pca_frames: 16
  precision: bf16
  init: ego (coff/weights/ego at commit 39afcd3, 4,100 steps)
  total_steps: 5300
fusion:
  s_mode: relative
  t1: 0.15
  t2: 0.4851
  c1: 1.2
  c2: 1.2
  x_max: 1.5
  y: 2.5
  x_scope: sender
  x_window: 9
  align: features
  resample: bilinear
  max_senders: 3
  comm_range_m: null
  nms_iou: 0.15
  max_boxes: 100
method: ego
weights_sha256: e6f94a49275af5324abb814cd17a7a975d3357e9020236e270b5bb2f7a72eafa

# split block1 (coff.model.backbone.ExtractorBlock1): the 360-degree retrain's network cut one block later,
# the RPN's first block run on each agent's own map before fusion (a 64-channel map exchanged, its own
# 64 -> 32 wire codec from PCA), trained from the shipped fcooper weights; everything else is
# retrain_360.yaml, so an F-Cooper run from the same start with the same steps is its A/B
# (scripts/train_360.sh, METHODS=fcooper CONFIG=coff/configs/retrain_360_block1.yaml).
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
  split: block1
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
  wire_channels: 32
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
  steps: null
  lr: 0.001
  weight_decay: 0.01
  schedule: onecycle
  pct_start: 0.1
  grad_clip: 10.0
  seed: 0
  augment: true
  min_points: 1
  max_senders: null
  val_every: 75
  val_frames: 108
  ckpt_every: 50
  ckpt_minutes: 5.0
  log_every: 10
  num_workers: 0
  point_drop: 0.15
  intensity_jitter: 0.2
  gt_sampling: 6
  rotation_deg: 180.0
  gt_bank_frames: 200
  cache_gb: 5.0
  freeze: []
  codec_pca_frames: 16
fusion:
  s_mode: relative
  align: features

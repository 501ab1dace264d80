# The 360-degree retrain (docs/training.md): every method from its broadcast weights of the front grid
# (ego_3500, early_3500, <method>_c32), on a grid centred on the sensor, x in [-70.4, 70.4] m, with the
# rotation augmentation over the whole ring; the whole network learns (the wire codec in the loop).
# model.point_axes: sensor, the A/B winner (polar lost: docs/training.md; scripts/train_360.sh POINT_AXES=polar).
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
  val_every: 150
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

# Default detector + training config (coff train --config coff/configs/default.yaml).
# Every key is a field of coff.model.config.ModelConfig / TrainConfig; unknown keys are errors.
model:
  grid:
    x_range: [-70.4, 70.4]
    y_range: [-40.0, 40.0]
    z_range: [-3.0, 1.0]
    cell: 0.4
    stride: 2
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
  anchor_size: [3.9, 1.6, 1.56]
  anchor_z: -1.0
  anchor_rotations: [0.0, 1.5707963267948966]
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
  lr: 0.002
  weight_decay: 0.01
  schedule: onecycle
  pct_start: 0.4
  grad_clip: 10.0
  seed: 0
  augment: true
  min_points: 1
  max_senders: null
  val_every: 500
  val_frames: 50
  ckpt_every: 200
  log_every: 10
  num_workers: 0

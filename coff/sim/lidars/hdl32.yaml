# Velodyne HDL-32E: 32 beams from +10.67 to -30.67 deg (1.33 deg spacing), ~0.16 deg azimuth step.
name: hdl32
elevation_blocks:
  - [10.67, -30.67, 32]
azimuth_step_deg: 0.16
max_range: 100.0
min_range: 0.9
mount_height: 1.8
range_noise: 0.02
dropout: 0.07
intensity_noise: 0.03

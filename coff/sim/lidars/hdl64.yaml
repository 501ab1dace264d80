# Velodyne HDL-64E: upper block 32 lasers +2 .. -8.33 deg, lower block 32 lasers -8.83 .. -24.8 deg.
# Azimuth step 0.17 deg (the 10 Hz figure is 0.08..0.17 depending on the spin rate; 0.17 keeps a
# 2-agent frame under 3 s on two CPU cores). 360/0.17 is not whole: 2118 columns of 0.16997 deg.
name: hdl64
elevation_blocks:
  - [2.0, -8.33, 32]
  - [-8.83, -24.8, 32]
azimuth_step_deg: 0.17
max_range: 120.0
min_range: 0.9
mount_height: 1.8
range_noise: 0.02
dropout: 0.07
intensity_noise: 0.03

# Velodyne HDL-64E S2 (the KITTI sensor), figures from its datasheet (docs/simulator.md): upper block
# 32 lasers +2 .. -8.33 deg, lower block 32 lasers -8.83 .. -24.8 deg; range 50 m for pavement
# (reflectivity ~0.10) and 120 m for cars and foliage (~0.80); accuracy < 2 cm (1 sigma); beam
# divergence ~2 mrad.  Azimuth step 0.17 deg (the 10 Hz figure is 0.08..0.17 depending on the spin
# rate; 0.17 keeps a 2-agent frame under 3 s on two CPU cores). 360/0.17 is not whole: 2118 columns.
# The lasers sit in four columns on the head, so each fires a few degrees off the head's azimuth;
# every unit's calibration file gives its own values, the pattern below is of that size.
name: hdl64
elevation_blocks:
  - [2.0, -8.33, 32]
  - [-8.83, -24.8, 32]
azimuth_step_deg: 0.17
max_range: 120.0
min_range: 0.9
mount_height: 1.73       # KITTI's mount height
range_noise: 0.02
dropout: 0.02
intensity_noise: 0.15
beam_divergence_mrad: 2.0
detect_reflectivity: 0.10
detect_range: 50.0
detect_softness: 0.6
incidence_exponent: 0.5
rotation_hz: 10.0
sweep_sectors: 8
azimuth_offsets_deg: [-4.5, -1.5, 1.5, 4.5]

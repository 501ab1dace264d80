# Velodyne HDL-32E, figures from its datasheet (docs/simulator.md): 32 beams from +10.67 to -30.67 deg
# (1.33 deg spacing), ~0.16 deg azimuth step at 10 Hz, range 80-100 m, accuracy < 2 cm.
name: hdl32
elevation_blocks:
  - [10.67, -30.67, 32]
azimuth_step_deg: 0.16
max_range: 100.0
min_range: 1.0
mount_height: 1.8
range_noise: 0.02
dropout: 0.02
intensity_noise: 0.15
beam_divergence_mrad: 3.0
detect_reflectivity: 0.10
detect_range: 40.0
detect_softness: 0.6
incidence_exponent: 0.5
rotation_hz: 10.0
sweep_sectors: 8
azimuth_offsets_deg: []

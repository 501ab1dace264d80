# Velodyne VLP-16 (Puck), figures from its datasheet / user manual (docs/simulator.md):
# 16 beams from -15 to +15 deg every 2 deg, 0.2 deg azimuth step at 10 Hz, range up to 100 m,
# range accuracy +-3 cm (typical), beam divergence 3.0 mrad horizontal (1.5 vertical).
name: vlp16
elevation_blocks:        # [top_deg, bottom_deg, count], evenly spaced inclusive
  - [15.0, -15.0, 16]
azimuth_step_deg: 0.2
max_range: 100.0
min_range: 1.0           # returns nearer than ~1 m are not reported
mount_height: 1.8        # metres above the ground; the sensor frame origin is the LiDAR
range_noise: 0.03        # metres, gaussian sigma along the ray (datasheet: +-3 cm typical)
dropout: 0.02            # share of returns lost at random, on top of the signal model
intensity_noise: 0.15    # sigma of the log-normal intensity noise
beam_divergence_mrad: 3.0
detect_reflectivity: 0.10  # a 10 % target (asphalt) at normal incidence is detected half the time ...
detect_range: 45.0         # ... at 45 m; white paint (0.7) then reaches ~100 m, the datasheet range
detect_softness: 0.6
incidence_exponent: 0.5
rotation_hz: 10.0
sweep_sectors: 8
azimuth_offsets_deg: []  # the 16 lasers fire 2.3 us apart: < 0.01 deg, negligible

# Velodyne VLP-16 (Puck): 16 beams from -15 to +15 deg every 2 deg, 0.2 deg azimuth step (10 Hz).
name: vlp16
elevation_blocks:        # [top_deg, bottom_deg, count], evenly spaced inclusive
  - [15.0, -15.0, 16]
azimuth_step_deg: 0.2
max_range: 100.0
min_range: 0.9
mount_height: 1.8        # metres above the ground; the sensor frame origin is the LiDAR
range_noise: 0.02        # metres, gaussian sigma along the ray
dropout: 0.07            # share of returns lost at random
intensity_noise: 0.03

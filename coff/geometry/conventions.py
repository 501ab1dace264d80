"""The one place where coff's frame, angle and unit conventions are written down.

Every other module imports from here; docs/conventions.md repeats it for humans.

* Units: metres, seconds, degrees only in OPV2V pose/angle fields on disk; radians everywhere
  in memory.
* Sensor frame (a LiDAR's own frame): x forward, y left, z up, right-handed, origin at the
  LiDAR's optical centre.  Points are float32 ``(x, y, z, intensity)``.
* World frame: the frame of the OPV2V ``lidar_pose`` / ``true_ego_pos`` fields, same axes
  convention (z up).  OPV2V files are CARLA-derived; coff uses OpenCOOD's ``x_to_world``
  matrix exactly, so real OPV2V / V2XSet data is read with the same maths OpenCOOD applies.
* Pose on disk (OPV2V): ``[x, y, z, roll, yaw, pitch]`` in metres / degrees, meaning the
  sensor->world transform built by :func:`coff.geometry.transforms.pose_to_matrix`.
  V2V4Real stores the same sensor->world transform directly as a 4x4 matrix.
* Pose in memory: a 4x4 float64 sensor->world matrix ``T_world_sensor``.
* Box: ``(x, y, z, l, w, h, yaw)``; ``(x, y, z)`` is the geometric centre of the box (not its
  bottom), ``l`` runs along the heading, ``w`` across it, ``h`` along z; ``yaw`` is in radians,
  counter-clockwise about +z from +x (x towards y), wrapped to ``[-pi, pi)``.
* BEV grid: rows index y, columns index x; cell (row i, col j) has its centre at
  ``x = x_min + (j + 0.5) * cell``, ``y = y_min + (i + 0.5) * cell``.  A feature map is
  ``(C, H, W)`` with ``H`` rows along y and ``W`` columns along x.
"""
from __future__ import annotations

import math

BOX_DIM = 7
BOX_FIELDS = ("x", "y", "z", "l", "w", "h", "yaw")
POINT_FIELDS = ("x", "y", "z", "intensity")
POSE_FIELDS_OPV2V = ("x", "y", "z", "roll", "yaw", "pitch")  # degrees for the angles
NEAR_FAR_SPLIT_M = 20.0  # the paper's near/far boundary, distance from the receiver
FRAME_RATE_HZ = 10.0


def wrap_angle(angle):
    """Wrap radians to [-pi, pi); works on floats, numpy arrays and torch tensors."""
    return (angle + math.pi) % (2 * math.pi) - math.pi

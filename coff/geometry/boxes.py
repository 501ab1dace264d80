"""7-DoF boxes ``(x, y, z, l, w, h, yaw)`` (see :mod:`coff.geometry.conventions`)."""
from __future__ import annotations

import numpy as np

from coff.geometry.conventions import BOX_DIM, wrap_angle
from coff.geometry.transforms import invert, yaw_of

# Corner order: bottom face counter-clockwise from (+l/2, +w/2), then the top face.
_CORNER_SIGNS = np.array(
    [[1, 1, -1], [-1, 1, -1], [-1, -1, -1], [1, -1, -1],
     [1, 1, 1], [-1, 1, 1], [-1, -1, 1], [1, -1, 1]], dtype=np.float64) * 0.5


def check_boxes(boxes: np.ndarray) -> np.ndarray:
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != BOX_DIM:
        raise ValueError(f"boxes must have shape (N, 7), got {boxes.shape}")
    return boxes


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) -> (N, 8, 3) corners."""
    boxes = check_boxes(boxes)
    local = _CORNER_SIGNS[None] * boxes[:, None, 3:6]
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    x = local[..., 0] * c[:, None] - local[..., 1] * s[:, None]
    y = local[..., 0] * s[:, None] + local[..., 1] * c[:, None]
    return np.stack([x, y, local[..., 2]], axis=-1) + boxes[:, None, :3]


def bev_corners(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) -> (N, 4, 2) counter-clockwise BEV footprint."""
    return box_corners(boxes)[:, :4, :2]


def points_in_boxes(points: np.ndarray, boxes: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(P, >=3) points, (N, 7) boxes -> (N, P) bool; ``margin`` grows every side (metres)."""
    boxes = check_boxes(boxes)
    if len(boxes) == 0 or len(points) == 0:
        return np.zeros((len(boxes), len(points)), dtype=bool)
    d = points[None, :, :3].astype(np.float64) - boxes[:, None, :3]
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    along = d[..., 0] * c + d[..., 1] * s
    across = -d[..., 0] * s + d[..., 1] * c
    half = boxes[:, None, 3:6] / 2 + margin
    return (np.abs(along) <= half[..., 0]) & (np.abs(across) <= half[..., 1]) & (np.abs(d[..., 2]) <= half[..., 2])


def transform_boxes(boxes: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Move boxes by a 4x4 transform; only the transform's heading is applied to yaw."""
    boxes = check_boxes(boxes).copy()
    boxes[:, :3] = boxes[:, :3] @ T[:3, :3].T + T[:3, 3]
    boxes[:, 6] = wrap_angle(boxes[:, 6] + yaw_of(T))
    return boxes


def opv2v_to_world_box(location, center, extent, angle) -> np.ndarray:
    """One OPV2V ``vehicles`` entry -> world-frame 7-DoF box.

    As in OpenCOOD: centre = location + center (both world), extent are half sizes,
    angle = [roll, yaw, pitch] in degrees (roll and pitch are dropped: boxes stay upright).
    """
    loc, ctr, ext = (np.asarray(v, dtype=np.float64) for v in (location, center, extent))
    yaw = np.radians(float(angle[1]))
    return np.array([*(loc + ctr), *(2 * ext), wrap_angle(yaw)])


def world_box_to_opv2v(box: np.ndarray, center_offset=(0.0, 0.0, None)) -> dict:
    """World-frame 7-DoF box -> OPV2V ``location/center/extent/angle`` (location at the bottom)."""
    x, y, z, l, w, h, yaw = (float(v) for v in box)
    cz = h / 2 if center_offset[2] is None else center_offset[2]
    return {
        "location": [x - center_offset[0], y - center_offset[1], z - cz],
        "center": [center_offset[0], center_offset[1], cz],
        "extent": [l / 2, w / 2, h / 2],
        "angle": [0.0, float(np.degrees(yaw)), 0.0],
    }


def world_to_sensor_boxes(world_boxes: np.ndarray, T_world_sensor: np.ndarray) -> np.ndarray:
    """World-frame boxes -> boxes in a sensor frame given that sensor's 4x4 pose."""
    return transform_boxes(world_boxes, invert(T_world_sensor))

"""7-DoF boxes: corners, points-in-box (shapely oracle), transforms and the OPV2V box format."""
import math

import numpy as np
import pytest
from shapely import contains_xy
from shapely.geometry import Polygon

from coff.geometry.boxes import (
    bev_corners, box_corners, opv2v_to_world_box, points_in_boxes, transform_boxes, world_box_to_opv2v,
    world_to_sensor_boxes,
)
from coff.geometry.transforms import invert, pose_to_matrix


def test_box_corners_known_case():
    # 4 x 2 x 1 box at (10, 5, 1) facing +y: its front (+l/2) points along +y
    c = box_corners(np.array([[10, 5, 1, 4, 2, 1, math.pi / 2]]))[0]
    expected = [[9, 7, 0.5], [9, 3, 0.5], [11, 3, 0.5], [11, 7, 0.5],
                [9, 7, 1.5], [9, 3, 1.5], [11, 3, 1.5], [11, 7, 1.5]]
    np.testing.assert_allclose(c, expected, atol=1e-12)
    footprint = bev_corners(np.array([[0, 0, 0, 4, 2, 1, 0.3]]))[0]
    assert Polygon(footprint).exterior.is_ccw  # counter-clockwise, as the IoU code assumes
    assert Polygon(footprint).area == pytest.approx(8.0, abs=1e-12)


def test_points_in_boxes_against_shapely():
    rng = np.random.default_rng(1)
    boxes = np.column_stack([rng.uniform(-5, 5, 12), rng.uniform(-5, 5, 12), rng.uniform(-0.5, 0.5, 12),
                             rng.uniform(1, 5, 12), rng.uniform(1, 3, 12), rng.uniform(0.5, 2, 12),
                             rng.uniform(-math.pi, math.pi, 12)])
    points = np.column_stack([rng.uniform(-8, 8, (4000, 2)), rng.uniform(-1.5, 1.5, 4000), np.zeros(4000)]).astype(np.float32)
    mask = points_in_boxes(points, boxes)
    corners = bev_corners(boxes)
    for k, box in enumerate(boxes):
        in_bev = contains_xy(Polygon(corners[k]), points[:, 0].astype(np.float64), points[:, 1].astype(np.float64))
        in_z = np.abs(points[:, 2] - box[2]) <= box[5] / 2
        np.testing.assert_array_equal(mask[k], in_bev & in_z)
    assert mask.any(axis=1).all()  # every box actually holds points
    grown = points_in_boxes(points, boxes, margin=0.3)
    assert (grown >= mask).all() and grown.sum() > mask.sum()


def test_transform_boxes_round_trip_and_heading():
    rng = np.random.default_rng(2)
    boxes = np.column_stack([rng.uniform(-30, 30, (20, 3)), rng.uniform(1, 5, (20, 3)), rng.uniform(-math.pi, math.pi, 20)])
    T = pose_to_matrix([12, -7, 1.8, 0, 135, 0])
    back = transform_boxes(transform_boxes(boxes, T), invert(T))
    np.testing.assert_allclose(back[:, :6], boxes[:, :6], atol=1e-9)
    np.testing.assert_allclose(np.cos(back[:, 6] - boxes[:, 6]), 1.0, atol=1e-12)
    moved = transform_boxes(np.array([[1, 0, 0, 4, 2, 1, 0]]), T)[0]
    np.testing.assert_allclose(moved[:3], [12 - math.sqrt(0.5), -7 + math.sqrt(0.5), 1.8], atol=1e-12)
    assert moved[6] == pytest.approx(math.radians(135), abs=1e-12)
    sensor = world_to_sensor_boxes(transform_boxes(boxes, T), T)
    np.testing.assert_allclose(sensor[:, :6], boxes[:, :6], atol=1e-9)


def test_opv2v_box_round_trip():
    location, center, extent, angle = [100.0, -20.0, 0.2], [0.1, -0.05, 0.75], [2.3, 1.0, 0.75], [0.0, 200.0, 0.0]
    box = opv2v_to_world_box(location, center, extent, angle)
    np.testing.assert_allclose(box, [100.1, -20.05, 0.95, 4.6, 2.0, 1.5, math.radians(200 - 360)], atol=1e-12)
    entry = world_box_to_opv2v(box)
    np.testing.assert_allclose(entry["extent"], extent)
    np.testing.assert_allclose(entry["location"][2] + entry["center"][2], box[2])
    np.testing.assert_allclose(opv2v_to_world_box(**entry), box, atol=1e-12)
    offset = world_box_to_opv2v(box, center_offset=(0.1, -0.05, 0.75))
    np.testing.assert_allclose(offset["location"], location, atol=1e-12)
    np.testing.assert_allclose(opv2v_to_world_box(**offset), box, atol=1e-12)

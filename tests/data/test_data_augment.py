"""Augmentation keeps points-in-boxes and sender->receiver geometry consistent for every agent."""
from __future__ import annotations

import math

import numpy as np
import pytest

from coff.data.augment import augment_frame, flip_frame, rotate_frame, rotate_senders, scale_frame
from coff.data.types import AgentObservation, CoopFrame, GroundTruth
from coff.geometry.boxes import points_in_boxes, transform_boxes
from coff.geometry.transforms import pose_to_matrix, sender_to_receiver, transform_points


def _frame(seed: int = 0) -> CoopFrame:
    """Three agents; each sees points well inside every world box plus clutter well outside."""
    rng = np.random.default_rng(seed)
    n = 5
    boxes = np.column_stack([rng.uniform(-30, 30, (n, 2)) + np.arange(n)[:, None] * 15, rng.uniform(-1, 1, n),
                             rng.uniform(3, 5, n), rng.uniform(1.5, 2, n), rng.uniform(1.4, 2, n),
                             rng.uniform(-np.pi, np.pi, n)])
    world_inside = []
    for box in boxes:  # points in the inner 80% of each box
        local = rng.uniform(-0.4, 0.4, (40, 3)) * box[3:6]
        world_inside.append(transform_boxes(np.column_stack([local, np.ones((40, 3)), np.zeros(40)]),
                                            pose_to_matrix([*box[:3], 0, math.degrees(box[6]), 0]))[:, :3])
    clutter = rng.uniform(-100, 100, (400, 3))
    far = ~points_in_boxes(clutter, boxes, margin=0.3).any(axis=0)
    world = np.concatenate([*world_inside, clutter[far]])
    agents = []
    for cav_id in (3, 1, 8):
        pose = pose_to_matrix([*rng.uniform(-40, 40, 2), 1.8, rng.uniform(-2, 2), rng.uniform(-180, 180),
                               rng.uniform(-2, 2)])
        sensor = transform_points(world, np.linalg.inv(pose))
        points = np.column_stack([sensor, rng.uniform(0, 1, len(sensor))]).astype(np.float32)
        agents.append(AgentObservation(cav_id=cav_id, pose=pose, points=points, true_pose=pose.copy()))
    gt = GroundTruth(boxes=boxes, ids=np.arange(n), visibility={1: np.arange(n)})
    return CoopFrame("s", "000001", agents, gt)


def _membership(frame: CoopFrame) -> list[np.ndarray]:
    return [points_in_boxes(a.points, frame.gt.in_sensor_frame(a.pose)) for a in frame.agents]


def _senders_in_receiver(frame: CoopFrame) -> list[np.ndarray]:
    r = frame.receiver.pose
    return [transform_points(a.points, sender_to_receiver(a.pose, r))[:, :3].astype(np.float64)
            for a in frame.agents]


@pytest.mark.parametrize("make", [
    lambda f: rotate_frame(f, 0.9), flip_frame, lambda f: scale_frame(f, 1.07),
    lambda f: augment_frame(f, np.random.default_rng(4), flip_prob=1.0),
    lambda f: augment_frame(f, np.random.default_rng(5), flip_prob=0.0)])
def test_points_stay_in_their_boxes(make):
    frame = _frame()
    before = _membership(frame)
    assert all(m.any(axis=1).all() for m in before)  # every box holds points for every agent
    after = _membership(make(frame))
    for b, a in zip(before, after):
        assert np.array_equal(a, b)


def test_receiver_frame_geometry_moves_by_A():
    frame = _frame(1)
    theta, s = 0.6, 0.96
    out = scale_frame(rotate_frame(flip_frame(frame), theta), s)
    c, si = math.cos(theta), math.sin(theta)
    A = s * np.array([[c, -si, 0], [si, c, 0], [0, 0, 1]]) @ np.diag([1, -1, 1])
    for before, after in zip(_senders_in_receiver(frame), _senders_in_receiver(out)):
        np.testing.assert_allclose(after, before @ A.T, atol=2e-4)  # float32 points at ~100 m
    # receiver-frame GT moves by the same A (centres) and yaw flips then turns by theta
    gt_before, gt_after = frame.gt_in_receiver_frame(), out.gt_in_receiver_frame()
    np.testing.assert_allclose(gt_after[:, :3], gt_before[:, :3] @ A.T, atol=1e-9)
    np.testing.assert_allclose(gt_after[:, 3:6], s * gt_before[:, 3:6], atol=1e-12)
    yaw_expected = -gt_before[:, 6] + theta
    assert np.allclose(np.cos(gt_after[:, 6] - yaw_expected), 1.0)


def test_world_rules_and_input_untouched():
    frame = _frame(2)
    points0 = frame.agents[0].points.copy()
    rotated = rotate_frame(frame, 0.3)
    assert np.array_equal(rotated.gt.boxes, frame.gt.boxes)  # world unchanged by rotation
    world_before = transform_points(frame.agents[0].points, frame.agents[0].pose)
    world_after = transform_points(rotated.agents[0].points, rotated.agents[0].pose)
    np.testing.assert_allclose(world_after[:, :3], world_before[:, :3], atol=1e-4)
    flipped = flip_frame(frame)
    np.testing.assert_allclose(flipped.gt.boxes[:, 1], -frame.gt.boxes[:, 1])
    assert np.allclose(np.cos(flipped.gt.boxes[:, 6] + frame.gt.boxes[:, 6]), 1.0)
    assert np.allclose(np.linalg.det(flipped.agents[0].pose[:3, :3]), 1.0)
    scaled = scale_frame(frame, 1.05)
    np.testing.assert_allclose(scaled.gt.boxes[:, :6], 1.05 * frame.gt.boxes[:, :6])
    np.testing.assert_allclose(scaled.agents[2].true_pose[:3, 3], 1.05 * frame.agents[2].true_pose[:3, 3])
    assert np.array_equal(frame.agents[0].points, points0)
    assert np.array_equal(scaled.agents[0].points[:, 3], points0[:, 3])
    assert scaled.gt.visibility[1].tolist() == list(range(5))


def test_rotate_senders_turns_each_sender_frame_alone_and_keeps_the_world():
    frame = _frame(3)
    out = rotate_senders(frame, np.random.default_rng(0), 90.0)
    assert out.receiver is frame.receiver and np.array_equal(out.gt.boxes, frame.gt.boxes)
    # every sender point lands where it was, in the world and so in the receiver frame (what the warp uses)
    for before, after in zip(_senders_in_receiver(frame), _senders_in_receiver(out)):
        np.testing.assert_allclose(after, before, atol=2e-4)
    angles = []
    for old, new in zip(frame.senders, out.senders):
        turn = np.linalg.inv(old.pose) @ new.pose  # R^-1: a pure turn about z, by at most 90 degrees
        np.testing.assert_allclose(turn[:3, 3], 0, atol=1e-9)
        np.testing.assert_allclose(turn[2, :3], [0, 0, 1], atol=1e-12)
        angles.append(math.degrees(math.atan2(turn[1, 0], turn[0, 0])))
        np.testing.assert_allclose(np.linalg.inv(old.true_pose) @ new.true_pose, turn, atol=1e-12)
        # in its own frame the sender's points did turn (so its map is encoded at another heading)
        assert not np.allclose(new.points[:, :2], old.points[:, :2], atol=1e-3)
    assert all(0 < abs(a) <= 90 for a in angles) and len(set(np.round(angles, 6))) == len(angles)
    for before, after in zip(_membership(frame), _membership(out)):  # every point keeps its box
        assert np.array_equal(after, before)

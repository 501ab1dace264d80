"""The evaluation region (the receiver's 360° grid or the paper's front crop) and the coverage of the
cars only a sender sees, on hand-built known-answer frames."""
from __future__ import annotations

import numpy as np
import pytest

from coff.data.types import AgentObservation, CoopFrame, Detections, GroundTruth
from coff.eval.camera_filter import camera_filtered
from coff.eval.ground_truth import counted_gt, in_sender_maps, sender_map_coverage
from coff.eval.records import EvalConfig, FrameRecord
from coff.geometry.grid import EVAL_REGIONS, BEVGrid, region_mask

AROUND = BEVGrid()  # the default: x [-70.4, 70.4], y [-40, 40]
AHEAD = [20.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.0]
BEHIND = [-20.0, 5.0, -1.0, 4.0, 1.8, 1.5, 0.0]
FAR_BEHIND = [-65.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.0]


def _pose(x: float, yaw: float = 0.0) -> np.ndarray:
    T = np.identity(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3] = x
    return T


def _frame(boxes, receiver_points, sender_points, sender_pose=None) -> CoopFrame:
    agents = [AgentObservation(1, np.identity(4), np.zeros((1, 4))),
              AgentObservation(2, _pose(0.0) if sender_pose is None else sender_pose, np.zeros((1, 4)))]
    vis = {1: np.array(receiver_points), 2: np.array(sender_points)}
    return CoopFrame("parking_0_000", "000000", agents, GroundTruth(np.array(boxes, float), np.arange(len(boxes)), vis))


def test_default_grid_is_centred_on_the_sensor():
    assert AROUND.x_range == (-70.4, 70.4) and AROUND.y_range == (-40.0, 40.0)
    assert AROUND.map_shape == (100, 176)


def test_paper_region_keeps_only_the_front_crop():
    frame = _frame([AHEAD, BEHIND], [30, 30], [0, 0])
    everywhere, _ = counted_gt(frame, AROUND, EvalConfig())
    front, stats = counted_gt(frame, AROUND, EvalConfig(region="paper"))
    np.testing.assert_allclose(everywhere, [AHEAD, BEHIND])
    np.testing.assert_allclose(front, [AHEAD])
    assert stats["in_range"] == 1
    dets = Detections(np.array([AHEAD, BEHIND]), np.array([0.9, 0.8]))
    assert len(camera_filtered(frame, dets, EvalConfig())[0]) == 2
    kept, _ = camera_filtered(frame, dets, EvalConfig(region="paper"))
    np.testing.assert_allclose(kept.scores, [0.9])


def test_region_bounds_are_half_open_like_the_grid():
    xy = np.array([[0.0, 0.0], [70.4, 0.0], [-0.01, 0.0], [10.0, -40.0], [10.0, 40.0]])
    assert region_mask(xy, "paper").tolist() == [True, False, False, True, False]
    assert region_mask(xy, "grid").all()
    assert set(EVAL_REGIONS) == {"grid", "paper"}


def test_unknown_region_is_refused():
    with pytest.raises(ValueError, match="region"):
        EvalConfig(region="kitti")
    with pytest.raises(ValueError, match="region"):
        region_mask(np.zeros((1, 2)), "front")


def test_sender_map_coverage_counts_cars_inside_the_seeing_senders_grid():
    # The sender sits 40 m ahead, facing back: BEHIND is 60 m from it, FAR_BEHIND 105 m, outside its grid.
    sender = _pose(40.0, np.pi)
    frame = _frame([AHEAD, BEHIND, FAR_BEHIND], [20, 0, 0], [5, 7, 3], sender_pose=sender)
    covered = in_sender_maps(frame, AROUND, EvalConfig(), senders=[1])
    assert covered.tolist() == [True, True, False]
    assert in_sender_maps(frame, AROUND, EvalConfig(), senders=[]).tolist() == [False, False, False]
    boxes, stats = counted_gt(frame, AROUND, EvalConfig())
    record = FrameRecord(frame.scenario, "parking", "", "0", 1, boxes, stats,
                         gt_receiver_points=np.array([20, 0, 0]), gt_in_sender_map=covered)
    # two cars only the sender sees, one of them inside its map; AHEAD the receiver sees itself
    assert sender_map_coverage([record]) == {"sender_only": 2, "in_sender_map": 1, "share": 0.5}


def test_a_front_grid_sender_misses_the_cars_behind_it():
    front = BEVGrid(x_range=(0.0, 70.4))
    car = [5.0, 2.0, -1.0, 4.0, 1.8, 1.5, 0.0]  # in the receiver's front grid, 10 m behind the sender
    frame = _frame([car], [0], [9], sender_pose=_pose(15.0))
    assert in_sender_maps(frame, front, EvalConfig(), senders=[1]).tolist() == [False]
    assert in_sender_maps(frame, AROUND, EvalConfig(), senders=[1]).tolist() == [True]

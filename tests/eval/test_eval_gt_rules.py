"""Which GT counts (coff's rule vs OpenCOOD's), the camera filter of KITTI frames, and OpenCOOD's
frame-order AP, each on hand-built known-answer cases."""
from __future__ import annotations

import math

import numpy as np
import pytest

from coff.data.types import AgentObservation, CoopFrame, Detections, GroundTruth
from coff.eval import metrics
from coff.eval.camera_filter import camera_filtered
from coff.eval.ground_truth import counted_gt
from coff.eval.records import EvalConfig, FrameRecord, evaluate_records
from coff.geometry.camera import CameraView
from coff.geometry.grid import BEVGrid

GRID = BEVGrid(x_range=(0.0, 70.4))  # x [0, 70.4], y [-40, 40], z [-3, 1]
# KITTI-like camera looking along LiDAR +x: u = 621 - 700 y / x, v = 187.5 - 700 z / x, depth = x.
PROJECTION = np.array([[621.0, -700.0, 0.0, 0.0], [187.5, 0.0, -700.0, 0.0], [1.0, 0.0, 0.0, 0.0]])


def _frame(boxes, points_on_each, camera=None) -> CoopFrame:
    receiver = AgentObservation(1, np.identity(4), np.zeros((1, 4)))
    gt = GroundTruth(np.array(boxes, dtype=float), np.arange(len(boxes)), {1: np.array(points_on_each)})
    return CoopFrame("intersection_0_000", "000000", [receiver], gt, camera=camera)


CAR = [20.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.0]
TALL_TRUCK = [30.0, 5.0, 0.0, 8.0, 2.5, 3.5, 0.0]  # top at 1.75 m, above the z range
UNSEEN_CAR = [40.0, -5.0, -1.0, 4.0, 1.8, 1.5, 0.0]
AT_THE_EDGE = [0.5, 10.0, -1.0, 4.0, 1.8, 1.5, 0.0]  # centre in range, rear corners at x = -1.5


@pytest.mark.parametrize("rule, expected", [("coff", [0, 1, 3]), ("opencood", [0, 2])])
def test_gt_rules(rule, expected):
    frame = _frame([CAR, TALL_TRUCK, UNSEEN_CAR, AT_THE_EDGE], [50, 80, 0, 10])
    boxes, stats = counted_gt(frame, GRID, EvalConfig(gt_rule=rule))
    np.testing.assert_allclose(boxes, np.array([CAR, TALL_TRUCK, UNSEEN_CAR, AT_THE_EDGE])[expected])
    assert stats["counted"] == len(expected)


def test_unknown_gt_rule_is_refused():
    with pytest.raises(ValueError, match="gt_rule"):
        EvalConfig(gt_rule="kitti")


def _camera(dontcare=()) -> CameraView:
    return CameraView(PROJECTION, (1242, 375), np.array(dontcare, dtype=float).reshape(-1, 4))


def test_camera_frames_count_only_gt_in_the_image():
    behind = [-15.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.0]  # the LiDAR sees it, the camera does not
    frame = _frame([CAR, behind], [50, 50], camera=_camera())
    boxes, _ = counted_gt(frame, BEVGrid(x_range=(-40.0, 40.0)), EvalConfig())
    np.testing.assert_allclose(boxes, [CAR])


def test_detections_outside_the_image_are_dropped_and_dontcare_ones_flagged():
    # A car 20 m ahead at y = 0 spans about u 540..700, v 170..230: DontCare covers it entirely.
    dets = Detections(np.array([CAR, [20.0, -6.0, -1.0, 4.0, 1.8, 1.5, 0.0], [-20.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.0]]),
                      np.array([0.9, 0.8, 0.7]))
    frame = _frame([], [], camera=_camera([[500.0, 100.0, 750.0, 300.0]]))
    kept, ignored = camera_filtered(frame, dets, EvalConfig())
    np.testing.assert_allclose(kept.scores, [0.9, 0.8])  # the one behind the camera is gone
    assert ignored.tolist() == [True, False]


def test_an_unmatched_dontcare_detection_is_neither_tp_nor_fp():
    gt_car = [25.0, -6.0, -1.0, 4.0, 1.8, 1.5, 0.0]
    dets = Detections(np.array([CAR, gt_car]), np.array([0.9, 0.8]))  # CAR is not in the GT: an FP ...
    frame = _frame([gt_car], [40], camera=_camera([[500.0, 100.0, 750.0, 300.0]]))  # ... inside DontCare
    gt_boxes, gt_stats = counted_gt(frame, GRID, EvalConfig())
    record = FrameRecord(frame.scenario, "intersection", "", "0", 0, gt_boxes, gt_stats)
    record.detections["ego"], record.ignored["ego"] = camera_filtered(frame, dets, EvalConfig())
    block = evaluate_records([record], "ego", EvalConfig())["all"]
    assert (block["tp"], block["fp"], block["precision"], block["ap"]) == (1, 0, 1.0, 1.0)
    record.ignored.clear()  # without the DontCare rule the same detection is a false positive
    block = evaluate_records([record], "ego", EvalConfig())["all"]
    assert (block["tp"], block["fp"], block["precision"]) == (1, 1, 0.5)


def test_frame_order_ap_is_opencoods_and_differs_from_the_global_ap():
    car = np.array([CAR])
    frames = [metrics.FrameEval(car + [0, 9, 0, 0, 0, 0, 0], [0.3], np.zeros((0, 7))),  # a low-score FP
              metrics.FrameEval(car, [0.9], car)]  # a high-score TP in the next frame
    assert metrics.evaluate(frames)["all"]["ap"] == pytest.approx(1.0)
    # frame order: FP (precision 0, recall 0) then TP (precision 1/2, recall 1) -> AP = 1/2
    assert metrics.frame_order_ap(frames) == pytest.approx(0.5)
    assert metrics.frame_order_ap(frames[::-1]) == pytest.approx(1.0)  # it depends on the frame order
    assert math.isnan(metrics.frame_order_ap([metrics.FrameEval(car, [0.5], np.zeros((0, 7)))]))

"""coff reproduce's report: pair lookup in either order, the targets' verdicts, the receiver-visible GT filter."""
import json

import numpy as np
import pytest

from coff.data.types import Detections
from coff.eval.ground_truth import receiver_visible, sender_only
from coff.eval.records import FrameRecord
from coff.eval.reproduce import difference, targets, write_reproduce_report


def _block(ap, lo, hi):
    return {"precision": 0.9, "recall": ap, "recall_ci95": [lo, hi], "ap": ap, "ap_ci95": [lo, hi],
            "tp": 1, "fp": 0, "gt": 1}


def _summary():
    methods = {}
    for m, ap in {"ego": 0.3, "late": 0.6, "early": 0.7, "fcooper": 0.65}.items():
        methods[m] = {s: {b: _block(ap, ap - 0.02, ap + 0.04) for b in ("near", "far", "all")}
                      for s in ("multilane", "intersection", "parking", "all")}
    sig = {s: {"fcooper - late": {"diff_ap": 0.05, "diff_ap_ci95": [0.01, 0.09], "significant": True},
               "fcooper - early": {"diff_ap": -0.05, "diff_ap_ci95": [-0.08, -0.02], "significant": True}}
           for s in ("multilane", "intersection", "parking", "all")}
    counts = {k: {"frames": 2, "lidar": ["vlp16"], "counted": 3} for k in ("multilane", "intersection", "parking")}
    counts["all"] = {"frames": 6, "counted": 9}
    return {"methods": methods, "significance": sig, "counts": counts,
            "ego_receiver_visible": {"multilane": {"near": {"ap": 0.9}}},
            "config": {"weights": {"fcooper": {"source": "x", "align": "points", "split": "backbone"}}}}


def test_difference_flips_a_pair_stored_the_other_way():
    d = difference(_summary(), "all", "early", "fcooper")
    assert np.isclose(d["diff_ap"], 0.05) and np.allclose(d["diff_ap_ci95"], [0.02, 0.08]) and d["significant"]
    assert difference(_summary(), "all", "coff", "ego") is None


def test_targets_verdicts(tmp_path):
    found = targets(_summary())
    assert found["fcooper >= late (all)"]["met"] and found["early >= fcooper (parking)"]["met"]
    assert found["ego near AP, multilane, >= 5 receiver points"]["met"]
    assert np.isclose(found["CI half-width, late"]["half_width"], 0.03) and found["CI half-width, late"]["met"]
    path = write_reproduce_report({"per-method": _summary()}, tmp_path)
    assert "fcooper − late" in path.read_text()
    assert json.loads((tmp_path / "targets.json").read_text())["per-method"]["fcooper >= late (all)"]["met"]


def test_receiver_visible_keeps_seen_cars_and_ignores_detections_of_the_others():
    car = lambda x: [x, 0.0, -1.0, 4.0, 1.8, 1.5, 0.0]
    gt = np.array([car(10), car(30)])
    record = FrameRecord("multilane_0_000", "multilane", "hdl64", "000000", 1, gt, {},
                            gt_receiver_points=np.array([12, 2]))
    record.detections["ego"] = Detections(np.array([car(10.1), car(30.1), car(50)]), np.array([0.9, 0.8, 0.7]))
    (kept,) = receiver_visible([record], min_points=5)
    assert np.array_equal(kept.gt_boxes, gt[:1])
    # the detection of the 2-point car is neither a TP nor an FP; the one at 50 m stays an FP
    np.testing.assert_allclose(kept.detections["ego"].boxes[:, 0], [10.1, 50.0])
    assert receiver_visible([FrameRecord("s", "multilane", "", "0", 0, gt, {})]) == []


def test_sender_only_keeps_the_cars_the_receiver_has_no_point_on_and_the_report_splits_by_them():
    from coff.eval.records import EvalConfig
    from coff.eval.summaries import visibility_split

    car = lambda x, y=0.0: [x, y, -1.0, 4.0, 1.8, 1.5, 0.0]
    gt = np.array([car(10), car(30), car(45)])
    record = FrameRecord("intersection_0_000", "intersection", "vlp16", "000000", 1, gt, {},
                         gt_receiver_points=np.array([12, 0, 0]), sender_yaw_deg=[90.0])
    # ego finds only the car it sees; late also finds one of the two sender-only cars
    record.detections["ego"] = Detections(np.array([car(10.1)]), np.array([0.9]))
    record.detections["late"] = Detections(np.array([car(10.1), car(30.1)]), np.array([0.9, 0.8]))
    (only,) = sender_only([record])
    np.testing.assert_array_equal(only.gt_boxes, gt[1:])
    np.testing.assert_allclose(only.detections["late"].boxes[:, 0], [30.1])  # the seen car's box is ignored
    split = visibility_split([record], ["ego", "late"], EvalConfig())
    assert split["receiver_sees"]["ego"]["all"]["ap"] == pytest.approx(1.0)
    assert split["sender_only"]["ego"]["all"]["gt"] == 2 and split["sender_only"]["ego"]["all"]["ap"] == 0.0
    assert split["sender_only"]["late"]["all"]["recall"] == pytest.approx(0.5)
    at_right_angles = [b for b in split["sender_only"]["late"]["by_relative_heading"] if b["label"] == "60-120"]
    assert at_right_angles[0]["frames"] == 1 and at_right_angles[0]["recall"] == pytest.approx(0.5)

"""AP / recall by relative sender heading: folding, max over senders, bin edges, exclusions."""
from __future__ import annotations

import numpy as np
import pytest

from coff.data.types import Detections
from coff.eval.records import EvalConfig, FrameRecord
from coff.eval.heading import ap_by_relative_heading, fold_heading_deg, frame_heading_deg, heading_bin

CAR = [10.0, 0.0, -1.0, 3.9, 1.6, 1.56, 0.0]
CFG = EvalConfig(sensitivity=False, senders_study=False)


def record(yaws: list[float], hit: bool, variant: str = "coff") -> FrameRecord:
    """One GT car; the variant detects it exactly (score 0.9) when ``hit``, else detects nothing."""
    r = FrameRecord("parking_0_000", "parking", "hdl64", "000068", len(yaws), np.asarray([CAR]), {},
                    sender_yaw_deg=list(yaws))
    boxes, scores = (np.asarray([CAR]), np.asarray([0.9])) if hit else (np.zeros((0, 7)), np.zeros(0))
    r.detections[variant] = Detections(boxes, scores)
    return r


@pytest.mark.parametrize("yaw, folded", [(0, 0), (10, 10), (-25, 25), (-170, 170), (190, 170), (350, 10),
                                         (180, 180), (-180, 180), (540, 180), (-90, 90)])
def test_fold_heading(yaw, folded):
    assert fold_heading_deg(yaw) == pytest.approx(folded)


def test_frame_heading_is_the_largest_folded_sender_heading():
    assert frame_heading_deg(record([5.0, -130.0], True)) == pytest.approx(130.0)
    assert frame_heading_deg(record([350.0, 20.0], True)) == pytest.approx(20.0)
    assert frame_heading_deg(record([], True)) is None


def test_bin_edges_are_half_open_with_a_closed_last_bin():
    edges = (0, 30, 60, 120, 150, 180)
    assert [heading_bin(h, edges) for h in (0, 29.99, 30, 59.9, 60, 119.9, 120, 150, 179.9, 180)] == \
        [0, 0, 1, 1, 2, 2, 3, 4, 4, 4]
    assert heading_bin(95.0, (0, 90)) is None and heading_bin(90.0, (0, 90)) == 0


def test_ap_by_relative_heading_bins_frames():
    records = [
        record([10.0], True),           # 0-30
        record([-25.0, 5.0], True),     # max 25 -> 0-30
        record([350.0], False),         # folds to 10 -> 0-30, missed
        record([40.0], True),           # 30-60
        record([20.0, -59.9], True),    # 59.9 -> 30-60
        record([60.0], True),           # lower edge -> 60-120
        record([90.0], False),          # 60-120, missed
        record([-170.0], True),         # 170 -> 150-180
        record([180.0], True),          # upper edge of the last bin -> 150-180
        record([-180.0], False),        # 180 -> 150-180, missed
        record([], True),               # no sender: left out
        record([45.0], True, variant="fcooper"),  # no coff detections: left out
    ]
    bins = ap_by_relative_heading(records, "coff", CFG)
    assert [b["label"] for b in bins] == ["0-30", "30-60", "60-120", "120-150", "150-180"]
    assert [b["frames"] for b in bins] == [3, 2, 2, 0, 3]
    assert [b["gt"] for b in bins] == [3, 2, 2, 0, 3]
    # Every hit is an exact box at one score, so AP = recall = hits / GT in each bin.
    for b, expected in zip(bins, [2 / 3, 1.0, 0.5, None, 2 / 3]):
        if expected is None:
            assert b["ap"] is None and b["recall"] is None
        else:
            assert b["ap"] == pytest.approx(expected) and b["recall"] == pytest.approx(expected)
    assert (bins[0]["lo"], bins[0]["hi"]) == (0.0, 30.0)


def test_custom_edges_drop_headings_outside_them():
    records = [record([10.0], True), record([100.0], True), record([170.0], False)]
    bins = ap_by_relative_heading(records, "coff", CFG, edges_deg=(0, 90))
    assert len(bins) == 1 and bins[0]["frames"] == 1 and bins[0]["ap"] == pytest.approx(1.0)


@pytest.mark.parametrize("edges", [(), (30,), (0, 30, 30), (60, 30), (0, float("nan"))])
def test_bad_edges_are_rejected(edges):
    with pytest.raises(ValueError):
        ap_by_relative_heading([], "coff", CFG, edges_deg=edges)

"""The compiled greedy pass of rotated NMS keeps exactly what a greedy pass over the full vectorised
IoU matrix keeps (issue #27).

The oracle ranks the boxes the same way, computes every pair's IoU with coff.geometry.iou.bev_iou
(batched Sutherland-Hodgman in numpy, an implementation apart from the compiled single-pair one),
and suppresses greedily.  Inputs are random piles of boxes as a detector's candidates are (many
per object, ties in score, a few zero-area footprints), in float32 (decode) and float64.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from coff.geometry.iou import bev_iou
from coff.geometry.nms import rotated_nms, rotated_nms_torch


def _oracle_nms(boxes, scores, thr, max_out=None):
    boxes, scores = np.asarray(boxes, dtype=np.float64), np.asarray(scores, dtype=np.float64)
    order = np.argsort(-scores, kind="stable")
    iou = bev_iou(boxes[order], boxes[order])
    suppressed = np.zeros(len(order), dtype=bool)
    kept = []
    for i in range(len(order)):
        if suppressed[i]:
            continue
        kept.append(i)
        if max_out is not None and len(kept) == max_out:
            break
        suppressed[i + 1:] |= iou[i, i + 1:] > thr
    return order[np.asarray(kept, dtype=np.int64)]


def candidate_pile(rng, n, objects=40, spread=0.5, zero_area=0):
    """Boxes clustered on ``objects`` cars, as a detector's candidates above a score threshold."""
    centres = rng.uniform(-60, 60, (objects, 2))[rng.integers(0, objects, n)] + rng.normal(0, spread, (n, 2))
    boxes = np.column_stack([centres, rng.normal(-1, 0.1, n), rng.uniform(3.5, 5, n), rng.uniform(1.6, 2.2, n),
                             np.full(n, 1.5), rng.uniform(-math.pi, math.pi, n)])
    boxes[:zero_area, 3] = 0.0  # degenerate footprints touch nothing
    scores = np.round(rng.uniform(0.1, 1, n), 3)  # rounding creates ties
    return boxes, scores


@pytest.mark.parametrize("seed", range(4))
def test_same_kept_set_as_the_vectorised_greedy(seed):
    rng = np.random.default_rng(seed)
    boxes, scores = candidate_pile(rng, (1000, 300, 57, 1)[seed], zero_area=3 if seed == 1 else 0)
    for thr, max_out in ((0.15, 100), (0.15, None), (0.5, 20), (0.01, None)):
        expected = _oracle_nms(boxes, scores, thr, max_out)
        np.testing.assert_array_equal(rotated_nms(boxes, scores, thr, max_out), expected)
        b64, s64 = torch.from_numpy(boxes), torch.from_numpy(scores)
        assert rotated_nms_torch(b64, s64, thr, max_out).tolist() == expected.tolist()
        # float32 boxes: the same rank order, IoU in float64 of the float32 values
        b32, s32 = b64.float(), s64.float()
        expected32 = _oracle_nms(b32.double().numpy(), s32.double().numpy(), thr, max_out)
        assert rotated_nms_torch(b32, s32, thr, max_out).tolist() == expected32.tolist()


def test_boxes_exactly_touching_and_identical_pairs():
    base = np.array([0.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0])
    touching = base + np.array([4.0, 0, 0, 0, 0, 0, 0])  # shares an edge: IoU 0, kept at any threshold
    identical, rotated = base.copy(), base + np.array([0, 0, 0, 0, 0, 0, math.pi])  # the same footprint
    boxes = np.stack([base, touching, identical, rotated])
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    assert rotated_nms(boxes, scores, 0.0).tolist() == [0, 1]
    assert rotated_nms(boxes, scores, 0.999).tolist() == [0, 1]  # IoU 1 > 0.999
    assert rotated_nms(boxes, scores, 1.0).tolist() == [0, 1, 2, 3]  # nothing exceeds IoU 1


def test_empty_inputs():
    assert len(rotated_nms(np.zeros((0, 7)), np.zeros(0), 0.1)) == 0
    assert len(rotated_nms_torch(torch.zeros(0, 7), torch.zeros(0), 0.1)) == 0
    one = torch.tensor([[0, 0, 0, 4, 2, 1.5, 0.3]])
    assert rotated_nms_torch(one, torch.tensor([0.5]), 0.1).tolist() == [0]

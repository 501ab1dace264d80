"""Rotated NMS: a hand case and a slow pure-python reference, numpy and torch."""
import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from coff.geometry.boxes import bev_corners
from coff.geometry.nms import rotated_nms, rotated_nms_torch


def reference_nms(boxes, scores, iou_threshold, max_out=None):
    """Textbook greedy NMS with shapely IoU, one pair at a time."""
    polys = [Polygon(c) for c in bev_corners(boxes)]
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    kept = []
    for i in order:
        if max_out is not None and len(kept) >= max_out:
            break
        ious = [polys[i].intersection(polys[k]).area / polys[i].union(polys[k]).area for k in kept]
        if all(v <= iou_threshold for v in ious):
            kept.append(i)
    return kept


def both(boxes, scores, thr, max_out=None):
    a = rotated_nms(boxes, scores, thr, max_out)
    b = rotated_nms_torch(torch.from_numpy(boxes), torch.from_numpy(scores), thr, max_out)
    assert a.dtype == np.int64 and b.dtype == torch.int64
    np.testing.assert_array_equal(a, b.numpy())
    return a.tolist()


def test_hand_case():
    boxes = np.array([[0, 0, 0, 4, 2, 1.5, 0], [0.5, 0, 0, 4, 2, 1.5, 0.1], [10, 0, 0, 4, 2, 1.5, 0]], dtype=np.float64)
    scores = np.array([0.7, 0.9, 0.8])
    assert both(boxes, scores, 0.5) == [1, 2]  # box 0 overlaps the better box 1
    assert both(boxes, scores, 0.95) == [1, 2, 0]  # threshold above their IoU: all kept, by score
    assert both(boxes, scores, 0.5, max_out=1) == [1]
    assert both(np.zeros((0, 7)), np.zeros(0), 0.5) == []


def test_equal_scores_keep_the_first():
    boxes = np.array([[0, 0, 0, 4, 2, 1.5, 0]] * 3, dtype=np.float64)
    assert both(boxes, np.array([0.5, 0.5, 0.5]), 0.1) == [0]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_reference(seed):
    rng = np.random.default_rng(seed)
    centres = np.repeat(rng.uniform(-15, 15, (12, 2)), 8, axis=0) + rng.normal(0, 0.6, (96, 2))
    n = len(centres)
    boxes = np.column_stack([centres, np.zeros(n), rng.uniform(3.5, 5, n), rng.uniform(1.6, 2.2, n),
                             np.full(n, 1.5), rng.uniform(-math.pi, math.pi, n)])
    scores = np.round(rng.uniform(0, 1, n), 2)  # rounding creates ties
    for thr in (0.1, 0.3, 0.6):
        assert both(boxes, scores, thr) == reference_nms(boxes, scores, thr)
    assert both(boxes, scores, 0.2, max_out=5) == reference_nms(boxes, scores, 0.2, max_out=5)


def test_torch_float32_and_bad_input():
    boxes = torch.tensor([[0, 0, 0, 4, 2, 1.5, 0], [0.2, 0, 0, 4, 2, 1.5, 0]], dtype=torch.float32)
    assert rotated_nms_torch(boxes, torch.tensor([0.2, 0.9]), 0.5).tolist() == [1]
    with pytest.raises(ValueError):
        rotated_nms(np.zeros((2, 7)), np.zeros(3), 0.5)
    with pytest.raises(ValueError):
        rotated_nms_torch(boxes, torch.zeros(3), 0.5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_nms_matches_cpu():
    rng = np.random.default_rng(9)
    boxes = np.column_stack([rng.uniform(-10, 10, (300, 2)), np.zeros(300), rng.uniform(3, 5, 300),
                             rng.uniform(1.5, 2.5, 300), np.full(300, 1.5), rng.uniform(-3, 3, 300)])
    scores = rng.uniform(0, 1, 300)
    kept = rotated_nms_torch(torch.from_numpy(boxes).cuda(), torch.from_numpy(scores).cuda(), 0.2)
    assert kept.is_cuda
    np.testing.assert_array_equal(kept.cpu().numpy(), rotated_nms(boxes, scores, 0.2))

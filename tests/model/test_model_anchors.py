"""Anchors, SECOND box encoding, direction bins and target assignment."""
import math

import numpy as np
import pytest
import torch

from coff.geometry.conventions import wrap_angle
from coff.geometry.grid import BEVGrid
from coff.model.anchors import (aligned_iou, apply_direction, assign_targets, decode_boxes, direction_bin,
                                encode_boxes, make_anchors, nearest_bev)

GRID = BEVGrid((0.0, 8.0), (-4.0, 4.0), (-3.0, 1.0), 0.4, 2)  # map 5 x 5 cells of 0.8 m


def test_anchor_count_order_and_positions():
    anchors = make_anchors(GRID, (3.9, 1.6, 1.56), -1.0, (0.0, math.pi / 2))
    H, W = GRID.map_shape
    assert anchors.shape == (2 * H * W, 7)
    # rotation-major, then rows (y), then columns (x): entry (a, i, j) = a*H*W + i*W + j
    a, i, j = 1, 3, 2
    k = a * H * W + i * W + j
    assert anchors[k].tolist() == pytest.approx([0.0 + (j + 0.5) * 0.8, -4.0 + (i + 0.5) * 0.8, -1.0,
                                                 3.9, 1.6, 1.56, math.pi / 2], abs=1e-6)
    assert torch.all(anchors[: H * W, 6] == 0)


def test_box_encoding_round_trip_with_yaw_wrap():
    rng = np.random.default_rng(0)
    n = 500
    anchors = torch.tensor(np.column_stack([rng.uniform(0, 70, n), rng.uniform(-40, 40, n), np.full(n, -1.0),
                                            np.full(n, 3.9), np.full(n, 1.6), np.full(n, 1.56),
                                            rng.choice([0, math.pi / 2], n)]), dtype=torch.float64)
    boxes = anchors.clone()
    boxes[:, :3] += torch.tensor(rng.normal(0, 1.5, (n, 3)))
    boxes[:, 3:6] *= torch.tensor(rng.uniform(0.7, 1.6, (n, 3)))
    boxes[:, 6] = torch.tensor(rng.uniform(-math.pi, math.pi, n))
    boxes[0, 6] = math.pi - 1e-9  # residual to a 90-degree anchor crosses the wrap
    decoded = decode_boxes(encode_boxes(boxes, anchors), anchors)
    assert torch.allclose(decoded[:, :6], boxes[:, :6], atol=1e-9)
    yaw_error = wrap_angle(decoded[:, 6] - boxes[:, 6]).abs()
    assert yaw_error.max() < 1e-9
    assert decoded[:, 6].min() >= -math.pi and decoded[:, 6].max() < math.pi


def test_direction_classifier_resolves_half_turn():
    yaw = torch.linspace(-math.pi, math.pi - 1e-3, 721, dtype=torch.float64)
    offset = math.pi / 4
    bins = direction_bin(yaw, offset)
    for ambiguous in (yaw + math.pi, yaw - math.pi, yaw):  # what a sin-difference regression may give
        resolved = apply_direction(ambiguous, bins, offset)
        assert wrap_angle(resolved - yaw).abs().max() < 1e-9
    # hand cases: bin 0 = headings in [offset, offset + pi), bin 1 = the other half-turn
    assert direction_bin(torch.tensor([math.pi / 2, -math.pi / 2, 0.0, math.pi]), offset).tolist() == [0, 1, 1, 0]


def test_nearest_bev_and_aligned_iou_hand_cases():
    box = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, math.pi / 2 + 0.1]])
    assert nearest_bev(box)[0].tolist() == pytest.approx([-1.0, -2.0, 1.0, 2.0])
    a = torch.tensor([[0.0, 0.0, 2.0, 2.0]])
    b = torch.tensor([[1.0, 0.0, 3.0, 2.0], [5.0, 5.0, 6.0, 6.0]])
    assert aligned_iou(a, b)[0].tolist() == pytest.approx([2 / 6, 0.0])


def test_assignment_positive_negative_and_forced_best():
    anchors = make_anchors(GRID, (3.9, 1.6, 1.56), -1.0, (0.0, math.pi / 2))
    gt = torch.tensor([[0.4 + 2 * 0.8, -4.0 + 0.4 + 2 * 0.8, -1.0, 3.9, 1.6, 1.56, 0.05],  # on an anchor
                       [6.0, 3.0, -1.0, 1.0, 1.0, 1.0, 0.0]])  # small: IoU < 0.6 everywhere
    t = assign_targets(anchors, nearest_bev(anchors), gt, 0.6, 0.45, math.pi / 4)
    H, W = GRID.map_shape
    exact = 0 * H * W + 2 * W + 2
    assert t.labels[exact] == 1
    assert torch.allclose(t.reg[exact], encode_boxes(gt[:1], anchors[exact:exact + 1])[0])
    iou = aligned_iou(nearest_bev(anchors), nearest_bev(gt))
    best_small = int(iou[:, 1].argmax())
    assert iou[best_small, 1] < 0.6 and t.labels[best_small] == 1  # forced positive
    negatives = iou.max(dim=1).values < 0.45
    negatives[best_small] = False
    assert torch.all(t.labels[negatives] == 0)
    ignored = (iou.max(dim=1).values >= 0.45) & (iou.max(dim=1).values < 0.6)
    ignored[best_small] = False
    assert torch.all(t.labels[ignored] == -1)
    assert assign_targets(anchors, nearest_bev(anchors), torch.zeros(0, 7), 0.6, 0.45, 0.0).labels.sum() == 0

"""The lazy touching test of rotated NMS keeps exactly what the full (N, N) mask kept (issue #27).

``_reference_*`` is the implementation before the change (the whole (N, N, 2) bounding-box test up
front, then the same greedy blocks), kept here as the oracle; inputs are random piles of boxes as a
detector's candidates are (many per object, ties in score), in float32 (decode) and float64.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import coff.geometry.nms as nms_module
from coff.geometry.iou import (_half_extents_numpy, _half_extents_torch, _has_area_torch, bev_iou_paired,
                               bev_iou_paired_torch, bev_may_overlap, bev_may_overlap_torch)
from coff.geometry.nms import rotated_nms, rotated_nms_torch


def _reference_may_overlap_torch(a, b):
    reach = _half_extents_torch(a)[:, None] + _half_extents_torch(b)[None]
    gap = (a[:, None, :2] - b[None, :, :2]).abs()
    return (gap <= reach).all(dim=-1) & _has_area_torch(a)[:, None] & _has_area_torch(b)[None, :]


def _reference_greedy(touching, overlaps, max_out):
    n = touching.shape[0]
    suppressed = np.zeros(n, dtype=bool)
    kept = []
    for start in range(0, n, nms_module.BLOCK):
        stop = min(start + nms_module.BLOCK, n)
        alive = np.nonzero(~suppressed[start:stop])[0] + start
        ii, jj = np.nonzero(np.triu(touching[np.ix_(alive, alive)], k=1))
        local = np.zeros((len(alive), len(alive)), dtype=bool)
        if len(ii):
            local[ii, jj] = overlaps(alive[ii], alive[jj])
        dropped = np.zeros(len(alive), dtype=bool)
        block_kept = []
        for k in range(len(alive)):
            if dropped[k]:
                continue
            block_kept.append(alive[k])
            if max_out is not None and len(kept) + len(block_kept) >= max_out:
                return np.asarray(kept + block_kept, dtype=np.int64)
            dropped |= local[k]
        kept.extend(block_kept)
        later = np.nonzero(~suppressed[stop:])[0] + stop
        ki, lj = np.nonzero(touching[np.ix_(block_kept, later)])
        if len(ki):
            hit = overlaps(np.asarray(block_kept)[ki], later[lj])
            suppressed[later[lj[hit]]] = True
    return np.asarray(kept, dtype=np.int64)


def _reference_nms(boxes, scores, thr, max_out=None):
    boxes, scores = np.asarray(boxes, dtype=np.float64), np.asarray(scores, dtype=np.float64)
    if len(boxes) == 0 or max_out == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-scores, kind="stable")
    ranked = boxes[order]
    return order[_reference_greedy(bev_may_overlap(ranked, ranked),
                                   lambda i, j: bev_iou_paired(ranked[i], ranked[j]) > thr, max_out)]


def _reference_nms_torch(boxes, scores, thr, max_out=None):
    if len(boxes) == 0 or max_out == 0:
        return torch.zeros(0, dtype=torch.long)
    order = torch.sort(scores, descending=True, stable=True).indices
    ranked = boxes[order]

    def overlaps(i, j):
        return (bev_iou_paired_torch(ranked[torch.from_numpy(i)], ranked[torch.from_numpy(j)]) > thr).numpy()

    return order[torch.from_numpy(_reference_greedy(_reference_may_overlap_torch(ranked, ranked).numpy(),
                                                    overlaps, max_out))]


def candidate_pile(rng, n, objects=40, spread=0.5, zero_area=0):
    """Boxes clustered on ``objects`` cars, as a detector's candidates above a score threshold."""
    centres = rng.uniform(-60, 60, (objects, 2))[rng.integers(0, objects, n)] + rng.normal(0, spread, (n, 2))
    boxes = np.column_stack([centres, rng.normal(-1, 0.1, n), rng.uniform(3.5, 5, n), rng.uniform(1.6, 2.2, n),
                             np.full(n, 1.5), rng.uniform(-math.pi, math.pi, n)])
    boxes[:zero_area, 3] = 0.0  # degenerate footprints touch nothing
    scores = np.round(rng.uniform(0.1, 1, n), 3)  # rounding creates ties
    return boxes, scores


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("block", [256, 17])
def test_same_kept_set_as_the_full_mask(seed, block, monkeypatch):
    monkeypatch.setattr(nms_module, "BLOCK", block)
    rng = np.random.default_rng(seed)
    boxes, scores = candidate_pile(rng, (1000, 300, 57, 1)[seed], zero_area=3 if seed == 1 else 0)
    for thr, max_out in ((0.15, 100), (0.15, None), (0.5, 20), (0.01, None)):
        np.testing.assert_array_equal(rotated_nms(boxes, scores, thr, max_out),
                                      _reference_nms(boxes, scores, thr, max_out))
        b32, s32 = torch.from_numpy(boxes).float(), torch.from_numpy(scores).float()
        assert torch.equal(rotated_nms_torch(b32, s32, thr, max_out), _reference_nms_torch(b32, s32, thr, max_out))
        b64, s64 = torch.from_numpy(boxes), torch.from_numpy(scores)
        assert torch.equal(rotated_nms_torch(b64, s64, thr, max_out), _reference_nms_torch(b64, s64, thr, max_out))


def test_split_touching_test_equals_the_stacked_one():
    rng = np.random.default_rng(5)
    boxes, _ = candidate_pile(rng, 400, objects=20, spread=1.5, zero_area=4)
    # boxes exactly at the touching distance: the <= must give the same answer both ways
    boxes[10] = boxes[11] + np.array([boxes[11, 3], 0, 0, 0, 0, 0, 0])
    boxes[10, 6] = boxes[11, 6] = 0.0
    for dtype in (torch.float32, torch.float64):
        t = torch.from_numpy(boxes).to(dtype)
        assert torch.equal(bev_may_overlap_torch(t, t[:123]), _reference_may_overlap_torch(t, t[:123]))
        lazy = nms_module._touch_fn(t[:, :2].numpy(), _half_extents_torch(t).numpy(), _has_area_torch(t).numpy())
        rows, cols = rng.permutation(400)[:50], rng.permutation(400)[:70]
        assert np.array_equal(lazy(rows, cols), _reference_may_overlap_torch(t, t).numpy()[np.ix_(rows, cols)])
    lazy = nms_module._touch_fn(boxes[:, :2], _half_extents_numpy(boxes), boxes[:, 3] * boxes[:, 4] > 0)
    assert np.array_equal(lazy(np.arange(400), np.arange(400)), bev_may_overlap(boxes, boxes))


def test_empty_inputs():
    assert len(rotated_nms(np.zeros((0, 7)), np.zeros(0), 0.1)) == 0
    assert len(rotated_nms_torch(torch.zeros(0, 7), torch.zeros(0), 0.1)) == 0
    one = torch.tensor([[0, 0, 0, 4, 2, 1.5, 0.3]])
    assert rotated_nms_torch(one, torch.tensor([0.5]), 0.1).tolist() == [0]

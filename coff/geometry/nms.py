"""Rotated non-maximum suppression on BEV IoU (numpy and torch).

Boxes are ranked by score (stable: equal scores keep their input order) and a box is kept if no
already-kept box overlaps it with BEV IoU > ``iou_threshold``.  The greedy pass runs on the CPU
over blocks of ``BLOCK`` ranked boxes: IoU is computed only for pairs whose footprints can touch
(see :mod:`coff.geometry.iou`), first inside the block, then between the block's kept boxes and
the later boxes not yet suppressed.  A dense pile of boxes on one object therefore costs about
(kept x N) IoUs instead of N^2, and a sparse scene a handful of vectorised calls.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from coff.geometry.boxes import check_boxes
from coff.geometry.iou import (_half_extents_numpy, _half_extents_torch, _has_area_torch, bev_iou_paired,
                               bev_iou_paired_torch)

BLOCK = 1024  # per block, one IoU call inside it and one against the rest: fewer, larger calls (a 360° parking
# lot sends ~2,500 candidates: 256 took 56 ms there, 1024 31 ms, 2048 58 ms on one thread)
# (first indices, second indices) of ranked boxes -> bool "the pair overlaps above the threshold"
OverlapFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
# (rows, cols) ranked positions -> (len(rows), len(cols)) bool "the footprints' bounding boxes touch"
TouchFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _touch_fn(xy: np.ndarray, half: np.ndarray, has_area: np.ndarray) -> TouchFn:
    """The touching test of :func:`coff.geometry.iou.bev_may_overlap` on the rows and columns asked for.

    ``xy`` and ``half`` (N, 2) are the ranked centres and half extents, ``has_area`` (N,): the same
    elementary operations (difference, abs, sum, compare) in the same dtype as the full (N, N) mask, so
    each entry is the same; the greedy pass reads only the block x block and kept x later parts of it.
    """
    def touching(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        out = np.abs(xy[i, None, 0] - xy[None, j, 0]) <= half[i, None, 0] + half[None, j, 0]
        out &= np.abs(xy[i, None, 1] - xy[None, j, 1]) <= half[i, None, 1] + half[None, j, 1]
        return out & has_area[i, None] & has_area[None, j]

    return touching


def _greedy_blocks(n: int, touching: TouchFn, overlaps: OverlapFn, max_out: int | None) -> np.ndarray:
    """Greedy NMS over ``n`` ranked boxes given their touching test -> kept ranked positions."""
    suppressed = np.zeros(n, dtype=bool)
    kept: list[int] = []
    for start in range(0, n, BLOCK):
        stop = min(start + BLOCK, n)
        alive = np.nonzero(~suppressed[start:stop])[0] + start
        # inside the block: which alive pairs (higher rank first) overlap
        ii, jj = np.nonzero(np.triu(touching(alive, alive), k=1))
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
        # the block's kept boxes suppress later boxes
        later = np.nonzero(~suppressed[stop:])[0] + stop
        ki, lj = np.nonzero(touching(np.asarray(block_kept, dtype=np.int64), later)) if len(later) else ((), ())
        if len(ki):
            hit = overlaps(np.asarray(block_kept)[ki], later[lj])
            suppressed[later[lj[hit]]] = True
    return np.asarray(kept, dtype=np.int64)


def rotated_nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float,
                max_out: int | None = None) -> np.ndarray:
    """(N, 7) boxes, (N,) scores -> int64 indices of kept boxes, highest score first."""
    boxes = check_boxes(boxes)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(scores) != len(boxes):
        raise ValueError(f"rotated_nms: {len(scores)} scores for {len(boxes)} boxes")
    if len(boxes) == 0 or max_out == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-scores, kind="stable")
    ranked = boxes[order]

    def overlaps(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        return bev_iou_paired(ranked[i], ranked[j]) > iou_threshold

    touching = _touch_fn(ranked[:, :2], _half_extents_numpy(ranked), ranked[:, 3] * ranked[:, 4] > 0)
    return order[_greedy_blocks(len(ranked), touching, overlaps, max_out)]


def rotated_nms_torch(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float,
                      max_out: int | None = None) -> torch.Tensor:
    """(N, 7), (N,) tensors -> int64 tensor of kept indices (same device), highest score first."""
    if boxes.ndim != 2 or boxes.shape[1] != 7 or scores.shape != (boxes.shape[0],):
        raise ValueError(f"rotated_nms_torch: need (N, 7) boxes and (N,) scores, got "
                         f"{tuple(boxes.shape)} and {tuple(scores.shape)}")
    if len(boxes) == 0 or max_out == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    order = torch.sort(scores, descending=True, stable=True).indices
    ranked = boxes[order] if boxes.is_floating_point() else boxes[order].double()

    def overlaps(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        i_t, j_t = torch.from_numpy(i).to(boxes.device), torch.from_numpy(j).to(boxes.device)
        return (bev_iou_paired_torch(ranked[i_t], ranked[j_t]) > iou_threshold).cpu().numpy()

    # IoUs run on the tensors' device; the sequential greedy bookkeeping stays on the CPU
    # the touching test as bev_may_overlap_torch computes it, on CPU copies of its per-box inputs
    touching = _touch_fn(ranked[:, :2].cpu().numpy(), _half_extents_torch(ranked).cpu().numpy(),
                         _has_area_torch(ranked).cpu().numpy())
    kept = _greedy_blocks(len(ranked), touching, overlaps, max_out)
    return order[torch.from_numpy(kept).to(boxes.device)]

"""Rotated non-maximum suppression on BEV IoU (numpy and torch).

Boxes are ranked by score (stable: equal scores keep their input order) and a box is kept if no
already-kept box overlaps it with BEV IoU > ``iou_threshold``.

The greedy pass is one compiled loop (numba): each kept box is tested against the later boxes
not yet suppressed, first by their footprints' bounding boxes, then, where those touch, by the
exact rotated IoU of one pair (the Sutherland-Hodgman clipping of :mod:`coff.geometry.iou`, written
for a single pair).  A crowded 360° parking lot sends ~2,500 candidates; the vectorised greedy
blocks this replaces spent ~30 ms there on one thread, in ~50 calls of batched clipping that also
clipped pairs of boxes already suppressed (docs/benchmarks.md, "Receiver real time (360°)").
IoU is computed in float64 whatever the input dtype.
"""
from __future__ import annotations

import numpy as np
import torch
from numba import njit

from coff.geometry.boxes import bev_corners, check_boxes
from coff.geometry.iou import _TOLERANCE_M, MAX_VERTICES, _half_extents_numpy

_BUFFER = 2 * MAX_VERTICES  # room for the clipped polygon's vertices, with margin for rounding


@njit(cache=True, nogil=True)
def _clip_area(subject: np.ndarray, clip: np.ndarray) -> float:
    """Area of the (4, 2) CCW quad ``subject`` clipped by the (4, 2) CCW quad ``clip``."""
    xs, ys = np.empty(_BUFFER), np.empty(_BUFFER)
    nx, ny = np.empty(_BUFFER), np.empty(_BUFFER)
    for m in range(4):
        xs[m], ys[m] = subject[m, 0], subject[m, 1]
    count = 4
    for k in range(4):
        sx, sy = clip[k, 0], clip[k, 1]
        ex, ey = clip[(k + 1) % 4, 0] - sx, clip[(k + 1) % 4, 1] - sy
        norm = max(np.hypot(ex, ey), 1e-30)
        ex, ey = ex / norm, ey / norm
        out = 0
        for m in range(count):
            n = (m + 1) % count
            d, d_next = ex * (ys[m] - sy) - ey * (xs[m] - sx), ex * (ys[n] - sy) - ey * (xs[n] - sx)
            inside, inside_next = d >= -_TOLERANCE_M, d_next >= -_TOLERANCE_M
            if inside and out < _BUFFER:
                nx[out], ny[out] = xs[m], ys[m]
                out += 1
            if inside != inside_next and out < _BUFFER:
                t = min(max(d / (d - d_next), 0.0), 1.0)
                nx[out], ny[out] = xs[m] + t * (xs[n] - xs[m]), ys[m] + t * (ys[n] - ys[m])
                out += 1
        xs, nx, ys, ny, count = nx, xs, ny, ys, out
        if count < 3:
            return 0.0
    twice = 0.0
    for m in range(count):
        n = (m + 1) % count
        twice += xs[m] * ys[n] - ys[m] * xs[n]
    return abs(twice) * 0.5


@njit(cache=True, nogil=True)
def _greedy(corners: np.ndarray, xy: np.ndarray, half: np.ndarray, area: np.ndarray,
            iou_threshold: float, max_out: int) -> np.ndarray:
    """Greedy NMS over ranked boxes (corners centred per pair on the kept box) -> kept ranked positions."""
    n = len(area)
    suppressed = np.zeros(n, dtype=np.bool_)
    kept = np.empty(n, dtype=np.int64)
    count = 0
    subject, clip = np.empty((4, 2)), np.empty((4, 2))
    for i in range(n):
        if suppressed[i]:
            continue
        kept[count] = i
        count += 1
        if count == max_out:
            break
        if area[i] <= 0:  # a zero-area footprint has no half-planes to clip by: it overlaps nothing
            continue
        for j in range(i + 1, n):
            if suppressed[j] or area[j] <= 0:
                continue
            dx, dy = xy[j, 0] - xy[i, 0], xy[j, 1] - xy[i, 1]
            if abs(dx) > half[i, 0] + half[j, 0] or abs(dy) > half[i, 1] + half[j, 1]:
                continue
            # both footprints in a frame centred on box i (as coff.geometry.iou does)
            for m in range(4):
                subject[m, 0], subject[m, 1] = corners[i, m, 0] - xy[i, 0], corners[i, m, 1] - xy[i, 1]
                clip[m, 0], clip[m, 1] = corners[j, m, 0] - xy[i, 0], corners[j, m, 1] - xy[i, 1]
            inter = _clip_area(subject, clip)
            union = area[i] + area[j] - inter
            if union > 0 and inter / union > iou_threshold:
                suppressed[j] = True
    return kept[:count]


def _nms_ranked(ranked: np.ndarray, iou_threshold: float, max_out: int | None) -> np.ndarray:
    """(N, 7) float64 boxes in rank order -> kept ranked positions."""
    ranked = np.ascontiguousarray(ranked, dtype=np.float64)
    return _greedy(np.ascontiguousarray(bev_corners(ranked)), np.ascontiguousarray(ranked[:, :2]),
                   np.ascontiguousarray(_half_extents_numpy(ranked)), ranked[:, 3] * ranked[:, 4],
                   float(iou_threshold), -1 if max_out is None else int(max_out))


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
    return order[_nms_ranked(boxes[order], iou_threshold, max_out)]


def rotated_nms_torch(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float,
                      max_out: int | None = None) -> torch.Tensor:
    """(N, 7), (N,) tensors -> int64 tensor of kept indices (same device), highest score first.

    The greedy pass runs on the CPU whatever the device: a few thousand boxes cross the bus, not the maps.
    """
    if boxes.ndim != 2 or boxes.shape[1] != 7 or scores.shape != (boxes.shape[0],):
        raise ValueError(f"rotated_nms_torch: need (N, 7) boxes and (N,) scores, got "
                         f"{tuple(boxes.shape)} and {tuple(scores.shape)}")
    if len(boxes) == 0 or max_out == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    order = torch.sort(scores, descending=True, stable=True).indices
    kept = _nms_ranked(boxes[order].detach().cpu().double().numpy(), iou_threshold, max_out)
    return order[torch.from_numpy(kept).to(boxes.device)]

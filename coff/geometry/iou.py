"""Rotated BEV IoU and 3D IoU of 7-DoF boxes, vectorised over all N x M pairs (numpy and torch).

Algorithm (identical in both back-ends):

1. Each pair is moved into a frame centred on box ``a`` (keeps float32 exact enough far from
   the origin).
2. ``a``'s footprint is clipped by the 4 half-planes of ``b``'s counter-clockwise footprint
   (Sutherland-Hodgman).  The polygon lives in a fixed buffer of 8 vertices with a vertex
   count per pair: the intersection of two convex quadrilaterals has at most 8 vertices.
3. The clipped polygon's area comes from the shoelace formula.
4. 3D intersection = BEV intersection area x overlap of the z intervals (boxes stay upright).

Pairs whose footprints' axis-aligned bounding boxes do not touch are skipped (their IoU is
exactly 0), so sparse scenes cost little; the remaining pairs are processed in chunks of
``chunk_pairs`` to bound memory.  ``bev_iou_paired*`` compute row-aligned pairs only.
"""
from __future__ import annotations

import numpy as np
import torch

from coff.geometry.boxes import bev_corners, check_boxes

MAX_VERTICES = 8
CHUNK_PAIRS = 1 << 16
# A vertex this close (metres) outside a clipping edge counts as inside: it moves the decision
# away from 0, where shared edges and identical boxes put vertices, so rounding noise cannot
# create extra sign changes (and extra vertices); cut points are clamped onto their segment.
# numpy always works in float64.
_TOLERANCE_M = 1e-9
_TOLERANCE_M_TORCH = {torch.float64: 1e-9, torch.float32: 1e-5, torch.float16: 1e-2, torch.bfloat16: 1e-2}


# ----------------------------------------------------------------------------------- numpy


def _clip_area_numpy(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Area of (P, 4, 2) convex CCW quads ``subject`` clipped by (P, 4, 2) CCW quads ``clip``."""
    P, K = subject.shape[0], MAX_VERTICES
    slots = np.arange(K)[None]  # (1, 8)
    # x and y in separate (P, 8) buffers, plus a dump column for slots past the 8th
    xs, ys = np.zeros((P, K + 1)), np.zeros((P, K + 1))
    xs[:, :4], ys[:, :4] = subject[..., 0], subject[..., 1]
    count = np.full((P, 1), 4)
    flat_row = np.arange(P)[:, None] * (K + 1)
    for k in range(4):
        start, end = clip[:, k], clip[:, (k + 1) % 4]  # (P, 2)
        edge = end - start
        edge /= np.maximum(np.hypot(edge[:, 0], edge[:, 1]), 1e-30)[:, None]
        x, y = xs[:, :K], ys[:, :K]
        # signed distance of each vertex to the edge line, > 0 inside (left of a CCW edge)
        dist = edge[:, :1] * (y - start[:, 1:]) - edge[:, 1:] * (x - start[:, :1])  # (P, 8)
        last = slots == count - 1  # the successor of the last valid vertex is vertex 0
        x_next = np.where(last, x[:, :1], np.roll(x, -1, axis=1))
        y_next = np.where(last, y[:, :1], np.roll(y, -1, axis=1))
        dist_next = np.where(last, dist[:, :1], np.roll(dist, -1, axis=1))
        valid = slots < count
        inside, inside_next = dist >= -_TOLERANCE_M, dist_next >= -_TOLERANCE_M
        keep = valid & inside
        crossing = valid & (inside != inside_next)
        # the cut is where the edge line crosses; clamping keeps it on the segment when a vertex
        # within the tolerance band was called inside (else near-parallel edges extrapolate far)
        t = np.clip(dist / np.where(crossing, dist - dist_next, 1.0), 0.0, 1.0)
        # each edge emits [its start vertex if inside, its crossing point if it crosses]
        cand_x = np.stack([x, x + t * (x_next - x)], axis=2).reshape(P, 2 * K)
        cand_y = np.stack([y, y + t * (y_next - y)], axis=2).reshape(P, 2 * K)
        cand_mask = np.stack([keep, crossing], axis=2).reshape(P, 2 * K)
        pos = np.cumsum(cand_mask, axis=1) - 1
        pos = np.where(cand_mask & (pos < K), pos, K) + flat_row
        xs, ys = np.zeros((P, K + 1)), np.zeros((P, K + 1))
        xs.ravel()[pos.ravel()] = cand_x.ravel()
        ys.ravel()[pos.ravel()] = cand_y.ravel()
        count = np.minimum(cand_mask.sum(axis=1, keepdims=True), K)
    return _shoelace_numpy(xs[:, :K], ys[:, :K], count)


def _shoelace_numpy(x: np.ndarray, y: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Area of (P, 8) polygons with ``count`` (P, 1) valid leading vertices (0 if fewer than 3)."""
    slots = np.arange(x.shape[1])[None]
    last = slots == count - 1
    x_next = np.where(last, x[:, :1], np.roll(x, -1, axis=1))
    y_next = np.where(last, y[:, :1], np.roll(y, -1, axis=1))
    cross = np.where(slots < count, x * y_next - y * x_next, 0.0)
    return np.abs(cross.sum(axis=1)) * 0.5


def _half_extents_numpy(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) -> (N, 2) half sizes along x and y of each footprint's axis-aligned bounding box."""
    c, s = np.abs(np.cos(boxes[:, 6])), np.abs(np.sin(boxes[:, 6]))
    half_l, half_w = boxes[:, 3] / 2, boxes[:, 4] / 2
    return np.stack([half_l * c + half_w * s, half_l * s + half_w * c], axis=1)


def bev_may_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) mask of pairs whose footprints' bounding boxes touch; all other pairs have IoU 0."""
    reach = _half_extents_numpy(a)[:, None] + _half_extents_numpy(b)[None]  # (N, M, 2)
    gap = np.abs(a[:, None, :2] - b[None, :, :2])
    # a zero-area footprint has no half-planes to clip by: its intersection is 0
    has_area = (a[:, 3] * a[:, 4] > 0)[:, None] & (b[:, 3] * b[:, 4] > 0)[None, :]
    return (gap <= reach).all(axis=-1) & has_area


def _paired_area_numpy(a: np.ndarray, b: np.ndarray, chunk_pairs: int = CHUNK_PAIRS) -> np.ndarray:
    """Row-aligned (P, 7), (P, 7) boxes -> (P,) BEV intersection areas, in chunks."""
    out = np.zeros(len(a))
    for s in range(0, len(a), chunk_pairs):
        pa, pb = a[s:s + chunk_pairs], b[s:s + chunk_pairs]
        # both footprints in a frame centred on box a
        centred_a = np.concatenate([np.zeros((len(pa), 3)), pa[:, 3:]], axis=1)
        centred_b = np.concatenate([pb[:, :2] - pa[:, :2], np.zeros((len(pb), 1)), pb[:, 3:]], axis=1)
        out[s:s + chunk_pairs] = _clip_area_numpy(bev_corners(centred_a), bev_corners(centred_b))
    return out


def bev_intersection_area(a: np.ndarray, b: np.ndarray, chunk_pairs: int = CHUNK_PAIRS) -> np.ndarray:
    """(N, 7), (M, 7) boxes -> (N, M) area (m^2) of the intersection of their BEV footprints."""
    a, b = check_boxes(a), check_boxes(b)
    out = np.zeros((len(a), len(b)))
    if len(a) and len(b):
        ii, jj = np.nonzero(bev_may_overlap(a, b))
        out[ii, jj] = _paired_area_numpy(a[ii], b[jj], chunk_pairs)
    return out


def _paired_intersection_numpy(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-aligned (P, 7), (P, 7) boxes -> (P,) BEV intersection, skipping pairs that cannot touch."""
    if a.shape != b.shape:
        raise ValueError(f"paired IoU: shapes differ, {a.shape} vs {b.shape}")
    inter = np.zeros(len(a))
    reach = _half_extents_numpy(a) + _half_extents_numpy(b)
    touching = (np.abs(a[:, :2] - b[:, :2]) <= reach).all(axis=1) & (a[:, 3] * a[:, 4] > 0) & (b[:, 3] * b[:, 4] > 0)
    inter[touching] = _paired_area_numpy(a[touching], b[touching])
    return inter


def bev_iou_paired(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-aligned (P, 7), (P, 7) boxes -> (P,) BEV IoU of a[k] with b[k] (no N x M matrix)."""
    a, b = check_boxes(a), check_boxes(b)
    inter = _paired_intersection_numpy(a, b)
    return _safe_ratio_numpy(inter, a[:, 3] * a[:, 4] + b[:, 3] * b[:, 4] - inter)


def iou_3d_paired(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-aligned (P, 7), (P, 7) boxes -> (P,) 3D IoU of a[k] with b[k]."""
    a, b = check_boxes(a), check_boxes(b)
    inter = _paired_intersection_numpy(a, b) * _z_overlap_numpy(a, b, paired=True)
    return _safe_ratio_numpy(inter, a[:, 3] * a[:, 4] * a[:, 5] + b[:, 3] * b[:, 4] * b[:, 5] - inter)


def _z_overlap_numpy(a: np.ndarray, b: np.ndarray, paired: bool = False) -> np.ndarray:
    """(N, M) overlap of the z intervals, or (P,) for row-aligned pairs."""
    za, zb = (a[:, 2], b[:, 2]) if paired else (a[:, None, 2], b[None, :, 2])
    ha, hb = (a[:, 5], b[:, 5]) if paired else (a[:, None, 5], b[None, :, 5])
    return np.maximum(np.minimum(za + ha / 2, zb + hb / 2) - np.maximum(za - ha / 2, zb - hb / 2), 0.0)


def _safe_ratio_numpy(inter: np.ndarray, union: np.ndarray) -> np.ndarray:
    # zero-size boxes have zero union: call their IoU 0 rather than NaN
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def bev_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 7), (M, 7) boxes -> (N, M) rotated bird's-eye-view IoU."""
    a, b = check_boxes(a), check_boxes(b)
    inter = bev_intersection_area(a, b)
    area_a, area_b = a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]
    return _safe_ratio_numpy(inter, area_a[:, None] + area_b[None, :] - inter)


def iou_3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 7), (M, 7) boxes -> (N, M) 3D IoU of upright rotated boxes."""
    a, b = check_boxes(a), check_boxes(b)
    inter = bev_intersection_area(a, b) * _z_overlap_numpy(a, b)
    vol_a, vol_b = a[:, 3] * a[:, 4] * a[:, 5], b[:, 3] * b[:, 4] * b[:, 5]
    return _safe_ratio_numpy(inter, vol_a[:, None] + vol_b[None, :] - inter)


# ----------------------------------------------------------------------------------- torch

_CORNER_SIGNS_BEV = ((0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5), (0.5, -0.5))  # same order as boxes.py


def bev_corners_torch(boxes: torch.Tensor, centred: bool = False) -> torch.Tensor:
    """(N, 7) tensor -> (N, 4, 2) CCW footprint (same corner order as ``boxes.bev_corners``)."""
    signs = torch.tensor(_CORNER_SIGNS_BEV, dtype=boxes.dtype, device=boxes.device)
    local = signs[None] * boxes[:, None, 3:5]  # (N, 4, 2)
    c, s = torch.cos(boxes[:, 6])[:, None], torch.sin(boxes[:, 6])[:, None]
    x = local[..., 0] * c - local[..., 1] * s
    y = local[..., 0] * s + local[..., 1] * c
    corners = torch.stack([x, y], dim=-1)
    return corners if centred else corners + boxes[:, None, :2]


def _check_boxes_torch(boxes: torch.Tensor) -> torch.Tensor:
    if boxes.ndim != 2 or boxes.shape[1] != 7:
        raise ValueError(f"boxes must have shape (N, 7), got {tuple(boxes.shape)}")
    return boxes if boxes.is_floating_point() else boxes.double()


def _next_vertex(v: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
    """(P, 8) per-vertex values -> the value at each vertex's cyclic successor."""
    return torch.where(last, v[:, :1], torch.roll(v, -1, dims=1))


def _clip_area_torch(subject: torch.Tensor, clip: torch.Tensor) -> torch.Tensor:
    """Area of (P, 4, 2) convex CCW quads ``subject`` clipped by (P, 4, 2) CCW quads ``clip``."""
    P, K, dev, dt = subject.shape[0], MAX_VERTICES, subject.device, subject.dtype
    tol = _TOLERANCE_M_TORCH.get(dt, 1e-5)
    slots = torch.arange(K, device=dev)[None]  # (1, 8)
    # x and y in separate (P, 8) buffers, plus a dump column for slots past the 8th
    xs = torch.zeros(P, K + 1, dtype=dt, device=dev)
    ys = torch.zeros(P, K + 1, dtype=dt, device=dev)
    xs[:, :4], ys[:, :4] = subject[..., 0], subject[..., 1]
    count = torch.full((P, 1), 4, device=dev)
    for k in range(4):
        start, end = clip[:, k], clip[:, (k + 1) % 4]  # (P, 2)
        edge = end - start
        edge = edge / torch.clamp(torch.hypot(edge[:, 0], edge[:, 1]), min=1e-30)[:, None]
        x, y = xs[:, :K], ys[:, :K]
        dist = edge[:, :1] * (y - start[:, 1:]) - edge[:, 1:] * (x - start[:, :1])  # (P, 8)
        last = slots == count - 1
        x_next, y_next, dist_next = _next_vertex(x, last), _next_vertex(y, last), _next_vertex(dist, last)
        valid = slots < count
        inside, inside_next = dist >= -tol, dist_next >= -tol
        keep = valid & inside
        crossing = valid & (inside != inside_next)
        t = torch.clamp(dist / torch.where(crossing, dist - dist_next, torch.ones_like(dist)), 0.0, 1.0)
        cand_x = torch.stack([x, x + t * (x_next - x)], dim=2).reshape(P, 2 * K)
        cand_y = torch.stack([y, y + t * (y_next - y)], dim=2).reshape(P, 2 * K)
        cand_mask = torch.stack([keep, crossing], dim=2).reshape(P, 2 * K)
        pos = torch.cumsum(cand_mask, dim=1) - 1
        pos = torch.where(cand_mask & (pos < K), pos, torch.full_like(pos, K))
        xs = torch.zeros_like(xs).scatter_(1, pos, cand_x)
        ys = torch.zeros_like(ys).scatter_(1, pos, cand_y)
        count = torch.clamp(cand_mask.sum(dim=1, keepdim=True), max=K)
    x, y = xs[:, :K], ys[:, :K]
    last = slots == count - 1
    cross = x * _next_vertex(y, last) - y * _next_vertex(x, last)
    cross = torch.where(slots < count, cross, torch.zeros_like(cross))
    return cross.sum(dim=1).abs() * 0.5


def _half_extents_torch(boxes: torch.Tensor) -> torch.Tensor:
    """(N, 7) -> (N, 2) half sizes along x and y of each footprint's axis-aligned bounding box."""
    c, s = torch.cos(boxes[:, 6]).abs(), torch.sin(boxes[:, 6]).abs()
    half_l, half_w = boxes[:, 3] / 2, boxes[:, 4] / 2
    return torch.stack([half_l * c + half_w * s, half_l * s + half_w * c], dim=1)


def _has_area_torch(boxes: torch.Tensor) -> torch.Tensor:
    return boxes[:, 3] * boxes[:, 4] > 0


def bev_may_overlap_torch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(N, M) mask of pairs whose footprints' bounding boxes touch; all other pairs have IoU 0."""
    half_a, half_b = _half_extents_torch(a), _half_extents_torch(b)  # (N, 2), (M, 2)
    # x and y compared as two (N, M) planes: the same comparisons as one (N, M, 2) test, without the
    # slow reduction over a last axis of 2 (most of a 1000-candidate NMS on a CPU)
    touching = (a[:, None, 0] - b[None, :, 0]).abs() <= half_a[:, None, 0] + half_b[None, :, 0]
    touching &= (a[:, None, 1] - b[None, :, 1]).abs() <= half_a[:, None, 1] + half_b[None, :, 1]
    return touching & _has_area_torch(a)[:, None] & _has_area_torch(b)[None, :]


def _paired_area_torch(a: torch.Tensor, b: torch.Tensor, chunk_pairs: int = CHUNK_PAIRS) -> torch.Tensor:
    """Row-aligned (P, 7), (P, 7) tensors -> (P,) BEV intersection areas, in chunks."""
    out = torch.zeros(len(a), dtype=a.dtype, device=a.device)
    for s in range(0, len(a), chunk_pairs):
        pa, pb = a[s:s + chunk_pairs], b[s:s + chunk_pairs]
        # both footprints in a frame centred on box a
        offset = (pb[:, :2] - pa[:, :2])[:, None]  # (P, 1, 2)
        out[s:s + chunk_pairs] = _clip_area_torch(bev_corners_torch(pa, centred=True),
                                                  bev_corners_torch(pb, centred=True) + offset)
    return out


def bev_intersection_area_torch(a: torch.Tensor, b: torch.Tensor, chunk_pairs: int = CHUNK_PAIRS) -> torch.Tensor:
    """(N, 7), (M, 7) tensors -> (N, M) BEV intersection area, on the tensors' device."""
    a, b = _check_boxes_torch(a), _check_boxes_torch(b).to(a.dtype)
    out = torch.zeros(len(a), len(b), dtype=a.dtype, device=a.device)
    if len(a) and len(b):
        ii, jj = torch.nonzero(bev_may_overlap_torch(a, b), as_tuple=True)
        out[ii, jj] = _paired_area_torch(a[ii], b[jj], chunk_pairs)
    return out


def _paired_intersection_torch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-aligned (P, 7), (P, 7) tensors -> (P,) BEV intersection, skipping pairs that cannot touch."""
    if a.shape != b.shape:
        raise ValueError(f"paired IoU: shapes differ, {tuple(a.shape)} vs {tuple(b.shape)}")
    inter = torch.zeros(len(a), dtype=a.dtype, device=a.device)
    reach = _half_extents_torch(a) + _half_extents_torch(b)
    touching = ((a[:, :2] - b[:, :2]).abs() <= reach).all(dim=1) & _has_area_torch(a) & _has_area_torch(b)
    inter[touching] = _paired_area_torch(a[touching], b[touching])
    return inter


def bev_iou_paired_torch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-aligned (P, 7), (P, 7) tensors -> (P,) BEV IoU of a[k] with b[k]."""
    a, b = _check_boxes_torch(a), _check_boxes_torch(b).to(a.dtype)
    inter = _paired_intersection_torch(a, b)
    return _safe_ratio_torch(inter, a[:, 3] * a[:, 4] + b[:, 3] * b[:, 4] - inter)


def iou_3d_paired_torch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-aligned (P, 7), (P, 7) tensors -> (P,) 3D IoU of a[k] with b[k]."""
    a, b = _check_boxes_torch(a), _check_boxes_torch(b).to(a.dtype)
    inter = _paired_intersection_torch(a, b) * _z_overlap_torch(a, b, paired=True)
    return _safe_ratio_torch(inter, a[:, 3] * a[:, 4] * a[:, 5] + b[:, 3] * b[:, 4] * b[:, 5] - inter)


def _z_overlap_torch(a: torch.Tensor, b: torch.Tensor, paired: bool = False) -> torch.Tensor:
    """(N, M) overlap of the z intervals, or (P,) for row-aligned pairs."""
    za, zb = (a[:, 2], b[:, 2]) if paired else (a[:, None, 2], b[None, :, 2])
    ha, hb = (a[:, 5], b[:, 5]) if paired else (a[:, None, 5], b[None, :, 5])
    return torch.clamp(torch.minimum(za + ha / 2, zb + hb / 2) - torch.maximum(za - ha / 2, zb - hb / 2), min=0.0)


def _safe_ratio_torch(inter: torch.Tensor, union: torch.Tensor) -> torch.Tensor:
    positive = union > 0
    return torch.where(positive, inter / torch.where(positive, union, torch.ones_like(union)), torch.zeros_like(inter))


def bev_iou_torch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(N, 7), (M, 7) tensors -> (N, M) rotated BEV IoU (CPU or CUDA; not differentiable-tested)."""
    a, b = _check_boxes_torch(a), _check_boxes_torch(b).to(a.dtype)
    inter = bev_intersection_area_torch(a, b)
    area_a, area_b = a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]
    return _safe_ratio_torch(inter, area_a[:, None] + area_b[None, :] - inter)


def iou_3d_torch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(N, 7), (M, 7) tensors -> (N, M) 3D IoU of upright rotated boxes."""
    a, b = _check_boxes_torch(a), _check_boxes_torch(b).to(a.dtype)
    inter = bev_intersection_area_torch(a, b) * _z_overlap_torch(a, b)
    vol_a, vol_b = a[:, 3] * a[:, 4] * a[:, 5], b[:, 3] * b[:, 4] * b[:, 5]
    return _safe_ratio_torch(inter, vol_a[:, None] + vol_b[None, :] - inter)

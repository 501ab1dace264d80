"""Anchors, SECOND box encoding and axis-aligned target assignment."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from coff.geometry.conventions import wrap_angle
from coff.geometry.grid import BEVGrid


def make_anchors(grid: BEVGrid, size: tuple[float, float, float], z: float,
                 rotations: tuple[float, ...]) -> Tensor:
    """(A * H * W, 7) anchors, ordered rotation-major then row (y) then column (x).

    The order matches a head map ``(B, A, H, W)`` flattened, so anchor k is map entry k.
    """
    H, W = grid.map_shape
    xs = grid.x_range[0] + (torch.arange(W, dtype=torch.float32) + 0.5) * grid.map_cell
    ys = grid.y_range[0] + (torch.arange(H, dtype=torch.float32) + 0.5) * grid.map_cell
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")  # (H, W)
    per_rotation = []
    for yaw in rotations:
        a = torch.empty(H, W, 7)
        a[..., 0], a[..., 1], a[..., 2] = xx, yy, z
        a[..., 3], a[..., 4], a[..., 5] = size
        a[..., 6] = yaw
        per_rotation.append(a.reshape(-1, 7))
    return torch.cat(per_rotation)  # (A*H*W, 7)


def encode_boxes(boxes: Tensor, anchors: Tensor) -> Tensor:
    """SECOND residuals of boxes w.r.t. anchors (both (K, 7)); yaw residual is raw gt - anchor."""
    diag = torch.sqrt(anchors[:, 3] ** 2 + anchors[:, 4] ** 2)
    return torch.stack([
        (boxes[:, 0] - anchors[:, 0]) / diag,
        (boxes[:, 1] - anchors[:, 1]) / diag,
        (boxes[:, 2] - anchors[:, 2]) / anchors[:, 5],
        torch.log(boxes[:, 3] / anchors[:, 3]),
        torch.log(boxes[:, 4] / anchors[:, 4]),
        torch.log(boxes[:, 5] / anchors[:, 5]),
        boxes[:, 6] - anchors[:, 6],
    ], dim=1)


def decode_boxes(residuals: Tensor, anchors: Tensor) -> Tensor:
    """Inverse of :func:`encode_boxes`; yaw wrapped to [-pi, pi). Works on (..., 7)."""
    diag = torch.sqrt(anchors[..., 3] ** 2 + anchors[..., 4] ** 2)
    return torch.stack([
        residuals[..., 0] * diag + anchors[..., 0],
        residuals[..., 1] * diag + anchors[..., 1],
        residuals[..., 2] * anchors[..., 5] + anchors[..., 2],
        torch.exp(residuals[..., 3]) * anchors[..., 3],
        torch.exp(residuals[..., 4]) * anchors[..., 4],
        torch.exp(residuals[..., 5]) * anchors[..., 5],
        wrap_angle(residuals[..., 6] + anchors[..., 6]),
    ], dim=-1)


def direction_bin(yaw: Tensor, offset: float) -> Tensor:
    """0/1: which half-turn (starting at ``offset``) the heading points into."""
    return (torch.remainder(yaw - offset, 2 * torch.pi) >= torch.pi).long()


def apply_direction(yaw: Tensor, bins: Tensor, offset: float) -> Tensor:
    """Resolve the yaw +-pi ambiguity of the sin-difference loss with the direction bin."""
    half_turn = torch.remainder(yaw - offset, torch.pi)  # in [0, pi)
    return wrap_angle(half_turn + offset + torch.pi * bins.to(yaw.dtype))


def nearest_bev(boxes: Tensor) -> Tensor:
    """(K, 7) -> (K, 4) axis-aligned [x1, y1, x2, y2] of the box turned to the nearest 0/90 deg."""
    swap = torch.abs(torch.sin(boxes[:, 6])) > torch.abs(torch.cos(boxes[:, 6]))
    half_x = torch.where(swap, boxes[:, 4], boxes[:, 3]) / 2
    half_y = torch.where(swap, boxes[:, 3], boxes[:, 4]) / 2
    return torch.stack([boxes[:, 0] - half_x, boxes[:, 1] - half_y,
                        boxes[:, 0] + half_x, boxes[:, 1] + half_y], dim=1)


def aligned_iou(a: Tensor, b: Tensor) -> Tensor:
    """IoU of axis-aligned (K, 4) and (M, 4) rectangles -> (K, M)."""
    lt = torch.maximum(a[:, None, :2], b[None, :, :2])
    rb = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(dim=2)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / (area_a[:, None] + area_b[None, :] - inter).clamp(min=1e-6)


@dataclass
class AnchorTargets:
    """Per-anchor training targets of one sample."""

    labels: Tensor  # (K,) 1 positive, 0 negative, -1 ignored
    reg: Tensor  # (K, 7) SECOND residuals (valid where labels == 1)
    direction: Tensor  # (K,) direction bin (valid where labels == 1)
    matched: Tensor | None = None  # (K,) the GT box each anchor learns (valid where labels == 1)


def assign_targets(anchors: Tensor, anchors_bev: Tensor, gt: Tensor, pos_iou: float, neg_iou: float,
                   dir_offset: float) -> AnchorTargets:
    """SECOND assignment by nearest-standard BEV IoU; each GT's best anchor is also positive."""
    K = len(anchors)
    labels = torch.zeros(K, dtype=torch.long, device=anchors.device)
    reg = torch.zeros(K, 7, device=anchors.device)
    direction = torch.zeros(K, dtype=torch.long, device=anchors.device)
    if len(gt) == 0:
        return AnchorTargets(labels, reg, direction, torch.zeros(K, dtype=torch.long, device=anchors.device))
    iou = aligned_iou(anchors_bev, nearest_bev(gt))  # (K, M)
    best_iou, matched = iou.max(dim=1)  # per anchor
    labels[(best_iou >= neg_iou)] = -1
    labels[best_iou >= pos_iou] = 1
    best_anchor_iou, best_anchor = iou.max(dim=0)  # per GT
    forced = best_anchor[best_anchor_iou > 0]
    labels[forced] = 1
    matched[best_anchor[best_anchor_iou > 0]] = torch.nonzero(best_anchor_iou > 0).squeeze(1)
    pos = labels == 1
    reg[pos] = encode_boxes(gt[matched[pos]], anchors[pos])
    direction[pos] = direction_bin(gt[matched[pos], 6], dir_offset)
    return AnchorTargets(labels, reg, direction, matched)

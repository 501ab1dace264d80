"""Anchor head on the fused map: class logits, SECOND residuals and direction bins.

Loss math (targets, focal, smooth-L1, direction) and decoding (+ rotated NMS) live here, so the
training loop and the evaluation call one implementation.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from coff.data.types import Detections
from coff.geometry.nms import rotated_nms_torch
from coff.model.anchors import (apply_direction, assign_targets, decode_boxes, make_anchors,
                                nearest_bev)
from coff.model.config import ModelConfig
from coff.model.losses import sigmoid_focal_loss, sin_difference, smooth_l1

BOX_CODE = 7
DIR_BINS = 2
# Decoding keeps the top PRE_NMS anchors above the score threshold and at most MAX_BOXES boxes after NMS
# (OpenPCDet's test defaults, 4096 / 500).  The 360-degree grid holds up to ~250 counted cars in a parking
# lot and ~2,500 anchors above 0.1: the front grid's 1000 / 100 cut every frame's list, and AP with it.
PRE_NMS = 4096
MAX_BOXES = 500


@dataclass
class HeadOutput:
    """Raw head maps for a batch."""

    cls: Tensor  # (B, A, H, W) logits, A = anchors per cell
    reg: Tensor  # (B, A*7, H, W)
    dir: Tensor  # (B, A*2, H, W)

    def flat(self) -> tuple[Tensor, Tensor, Tensor]:
        """Per-anchor views in anchor order: (B, K), (B, K, 7), (B, K, 2) with K = A*H*W."""
        B, A, H, W = self.cls.shape
        cls = self.cls.reshape(B, A * H * W)
        reg = self.reg.view(B, A, BOX_CODE, H, W).permute(0, 1, 3, 4, 2).reshape(B, A * H * W, BOX_CODE)
        direction = self.dir.view(B, A, DIR_BINS, H, W).permute(0, 1, 3, 4, 2).reshape(B, A * H * W, DIR_BINS)
        return cls, reg, direction


class AnchorHead(nn.Module):
    """1x1 convolutions on the fused map; anchors are a (non-persistent) buffer."""

    def __init__(self, in_channels: int, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        A = cfg.num_anchors_per_cell
        self.conv_cls = nn.Conv2d(in_channels, A, 1)
        self.conv_reg = nn.Conv2d(in_channels, A * BOX_CODE, 1)
        self.conv_dir = nn.Conv2d(in_channels, A * DIR_BINS, 1)
        # Start at a 1% foreground prior so the focal loss does not explode on step one.
        nn.init.constant_(self.conv_cls.bias, -math.log((1 - 0.01) / 0.01))
        nn.init.normal_(self.conv_reg.weight, std=0.001)
        nn.init.zeros_(self.conv_reg.bias)
        anchors = make_anchors(cfg.grid, cfg.anchor_size, cfg.anchor_z, cfg.anchor_rotations)
        self.register_buffer("anchors", anchors, persistent=False)  # (K, 7)
        self.register_buffer("anchors_bev", nearest_bev(anchors), persistent=False)  # (K, 4)

    def forward(self, fused: Tensor) -> HeadOutput:
        """fused (B, C, H, W) -> HeadOutput."""
        return HeadOutput(self.conv_cls(fused), self.conv_reg(fused), self.conv_dir(fused))

    def loss(self, out: HeadOutput, gt_boxes: list[Tensor], gt_weights: list[Tensor] | None = None
             ) -> dict[str, Tensor]:
        """Focal + smooth-L1 (sin-difference) + direction CE, each normalised by the positives.

        ``gt_weights``: per-sample (M,) weights of the GT boxes (None: all 1); an anchor that learns a box
        counts with that box's weight in every term (``train.sender_only_weight``), negatives with 1.
        """
        cfg = self.cfg
        cls, reg, direction = out.flat()  # (B, K), (B, K, 7), (B, K, 2)
        targets = [assign_targets(self.anchors, self.anchors_bev, gt.to(cls.device, torch.float32).reshape(-1, 7),
                                  cfg.pos_iou, cfg.neg_iou, cfg.dir_offset) for gt in gt_boxes]
        labels = torch.stack([t.labels for t in targets])  # (B, K)
        reg_targets = torch.stack([t.reg for t in targets])  # (B, K, 7)
        dir_targets = torch.stack([t.direction for t in targets])  # (B, K)
        pos, cared = labels == 1, labels >= 0
        num_pos = pos.sum().clamp(min=1).to(cls.dtype)
        weight = self._anchor_weights(targets, gt_weights, pos, cls.dtype)  # (B, K)

        focal = sigmoid_focal_loss(cls, pos.to(cls.dtype), cfg.focal_alpha, cfg.focal_gamma)
        cls_loss = (focal * cared * weight).sum() / num_pos
        pred, target = sin_difference(reg[pos], reg_targets[pos])  # (P, 7) each
        reg_loss = (smooth_l1(pred, target, cfg.smooth_l1_beta).sum(dim=1) * weight[pos]).sum() / num_pos
        dir_loss = (F.cross_entropy(direction[pos], dir_targets[pos], reduction="none") * weight[pos]).sum() / num_pos
        total = cfg.cls_weight * cls_loss + cfg.reg_weight * reg_loss + cfg.dir_weight * dir_loss
        return {"total": total, "cls": cls_loss.detach(), "reg": reg_loss.detach(), "dir": dir_loss.detach()}

    @staticmethod
    def _anchor_weights(targets, gt_weights: list[Tensor] | None, pos: Tensor, dtype) -> Tensor:
        """(B, K) loss weight of each anchor: its matched box's weight where positive, else 1."""
        weight = torch.ones(pos.shape, dtype=dtype, device=pos.device)
        if gt_weights is None:
            return weight
        for b, (t, w) in enumerate(zip(targets, gt_weights)):
            if len(w):
                w = w.to(pos.device, dtype)
                weight[b, pos[b]] = w[t.matched[pos[b]]]
        return weight

    @torch.no_grad()
    def decode(self, out: HeadOutput, score_threshold: float = 0.1, nms_iou: float = 0.15,
               max_boxes: int = MAX_BOXES, pre_nms: int = PRE_NMS) -> list[Detections]:
        """Scores > threshold, top ``pre_nms``, centre inside the grid, rotated NMS, ``max_boxes``."""
        grid = self.cfg.grid
        cls, reg, direction = out.flat()
        results = []
        for b in range(cls.shape[0]):
            scores = torch.sigmoid(cls[b].float())  # (K,)
            candidates = torch.nonzero(scores > score_threshold).squeeze(1)
            if len(candidates) > pre_nms:
                candidates = candidates[torch.topk(scores[candidates], pre_nms).indices]
            boxes = decode_boxes(reg[b, candidates].float(), self.anchors[candidates])  # (n, 7)
            bins = direction[b, candidates].argmax(dim=1)
            boxes[:, 6] = apply_direction(boxes[:, 6], bins, self.cfg.dir_offset)
            inside = ((boxes[:, 0] >= grid.x_range[0]) & (boxes[:, 0] < grid.x_range[1])
                      & (boxes[:, 1] >= grid.y_range[0]) & (boxes[:, 1] < grid.y_range[1]))
            boxes, box_scores = boxes[inside], scores[candidates][inside]
            keep = rotated_nms_torch(boxes, box_scores, nms_iou, max_boxes)
            results.append(Detections(boxes[keep].cpu().double().numpy(), box_scores[keep].cpu().double().numpy()))
        return results

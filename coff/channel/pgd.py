"""A white-box PGD attack on one sender's feature map (as ROBOSAC attacks intermediate fusion).

The malicious sender knows the receiver's detector and fusion.  It changes its map, already in the
receiver's grid, by ``delta`` with ``|delta| <= eps`` in every value (L-inf, in the map's own units)
to maximise the receiver's false positives: the summed confidence of the anchors whose cell lies
more than ``FAR_FROM_GT_M`` from every true car.  ``steps`` signed-gradient steps of ``eps / 4``.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from coff.geometry.grid import BEVGrid

FAR_FROM_GT_M = 3.0


def background_cells(gt_boxes: np.ndarray, grid: BEVGrid) -> Tensor:
    """(H, W) bool: feature-map cells farther than FAR_FROM_GT_M from every GT centre (receiver frame)."""
    cx, cy = grid.cell_centers()  # (H, W) each
    far = np.ones(cx.shape, bool)
    for x, y in np.asarray(gt_boxes)[:, :2]:
        far &= np.hypot(cx - x, cy - y) > FAR_FROM_GT_M
    return torch.from_numpy(far)


def pgd_sender_map(detector, strategy, receiver_map: Tensor, sender_maps: list[Tensor], masks: list[Tensor],
                   attacker: int, gt_boxes: np.ndarray, eps: float, steps: int) -> Tensor:
    """The attacker's (C, H, W) map after PGD; the other senders' maps stay as they are."""
    grid = detector.cfg.grid
    background = background_cells(gt_boxes, grid).to(receiver_map.device)
    original = sender_maps[attacker].detach()
    delta = torch.zeros_like(original, requires_grad=True)
    step = eps / 4.0
    for _ in range(steps):
        maps = list(sender_maps)
        maps[attacker] = original + delta
        fused = strategy.fuse(receiver_map, maps, masks)
        cls = detector.head(fused[None]).cls[0]  # (A, H, W) logits
        objective = torch.sigmoid(cls)[:, background].sum()
        grad, = torch.autograd.grad(objective, delta)
        with torch.no_grad():
            delta += step * grad.sign()
            delta.clamp_(-eps, eps)
    return (original + delta).detach()

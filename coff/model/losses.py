"""Detection losses: sigmoid focal loss, smooth-L1 with the sin-difference yaw, direction CE."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Element-wise focal loss (RetinaNet) of logits against {0, 1} targets."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return alpha_t * (1 - p_t) ** gamma * ce


def sin_difference(pred: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """Replace the yaw residuals by sin(p)cos(t) and cos(p)sin(t): their gap is sin(p - t).

    SECOND's trick: the loss is then blind to a yaw error of pi, which the direction
    classifier resolves, so a car seen back-to-front is not punished as a 180 deg error.
    """
    p_yaw, t_yaw = pred[..., 6:7], target[..., 6:7]
    pred = torch.cat([pred[..., :6], torch.sin(p_yaw) * torch.cos(t_yaw)], dim=-1)
    target = torch.cat([target[..., :6], torch.cos(p_yaw) * torch.sin(t_yaw)], dim=-1)
    return pred, target


def smooth_l1(pred: Tensor, target: Tensor, beta: float) -> Tensor:
    """Element-wise smooth-L1 (Huber / beta); beta -> 0 gives L1."""
    diff = torch.abs(pred - target)
    return torch.where(diff < beta, 0.5 * diff ** 2 / beta, diff - 0.5 * beta)

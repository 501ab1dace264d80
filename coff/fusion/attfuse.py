"""AttFuse (OPV2V's attentive fusion, Xu et al. ICRA 2022): per-cell attention across the agents.

In every cell the receiver's 128-channel vector is the query; the keys and values are the vectors of
the receiver and of each sender that covers the cell.  Scaled dot-product attention, no learned
projection (as OpenCOOD's ``AttFusion``): the network learns to produce features that attend well,
trained in the loop like F-Cooper and CoFF.

    w_k(cell) = softmax_k( <F_0, F_k> / sqrt(C) )  over the receiver (k = 0) and the senders that see the cell
    F(cell)   = sum_k w_k F_k

A cell that no sender covers keeps the receiver's vector (its softmax has one term).  OpenCOOD
lets every agent query and keeps the receiver's row; only that row reaches the head, so the
receiver-as-query form computes the same map at a (K+1)-th of the cost.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor

from coff.fusion.base import FeatureFusion, FusionInfo, fuse_stacked


def attention_fuse(receiver: Tensor, senders: Tensor, masks: Tensor) -> Tensor:
    """(C, H, W) receiver, (K, C, H, W) senders, (K, H, W) bool masks -> (C, H, W) fused map.

    Computed without stacking the agents into one (1 + K, C, H, W) tensor: the dot products of the
    receiver and of the senders are reduced over the channels separately, and the weighted sum is
    accumulated agent by agent in the order of a sum over the agents (starting from 0, so a zero is
    never -0), which gives the stacked formula's map bit for bit (tests/fusion/test_fusion_fast.py).
    """
    if not torch.is_grad_enabled() or not (receiver.requires_grad or senders.requires_grad):
        own = (receiver * receiver).sum(dim=0, keepdim=True)  # (1, H, W)
        scores = torch.cat([own, (senders * receiver[None]).sum(dim=1)], dim=0) / math.sqrt(receiver.shape[0])
        valid = torch.cat([torch.ones_like(masks[:1]), masks], dim=0)  # the receiver always attends to itself
        weights = torch.softmax(scores.masked_fill(~valid, float("-inf")), dim=0)  # (1 + K, H, W)
        fused = receiver * weights[0]
        for k in range(senders.shape[0]):
            fused.add_(senders[k] * weights[k + 1])
        return fused.add_(0.0)  # -0 + 0 = +0, as the sum's zero start gives; every other value unchanged
    agents = torch.cat([receiver[None], senders], dim=0)  # (1 + K, C, H, W); training keeps the plain graph
    scores = (agents * receiver[None]).sum(dim=1) / math.sqrt(receiver.shape[0])  # (1 + K, H, W)
    valid = torch.cat([torch.ones_like(masks[:1]), masks], dim=0)  # the receiver always attends to itself
    weights = torch.softmax(scores.masked_fill(~valid, float("-inf")), dim=0)  # (1 + K, H, W)
    return (weights[:, None] * agents).sum(dim=0)


class AttFuseFusion(FeatureFusion):
    """AttFuse: per-cell scaled dot-product attention, the receiver's cell as the query."""

    name = "attfuse"

    def fuse_with_info(self, receiver: Tensor, senders: Sequence[Tensor],
                       masks: Sequence[Tensor]) -> tuple[Tensor, list[FusionInfo]]:
        return fuse_stacked(receiver, senders, masks, attention_fuse)

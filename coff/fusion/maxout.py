"""F-Cooper (maxout fusion): element-wise max of receiver and warped sender maps in the overlap."""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from coff.fusion.base import FeatureFusion, FusionInfo, check_fusion_inputs, overlap_info


def masked_max(receiver: Tensor, candidates: Sequence[Tensor], masks: Sequence[Tensor]) -> Tensor:
    """Cell-wise max of ``receiver`` and each candidate inside that candidate's mask (C, H, W).

    Outside every mask the receiver value is kept (even if it is negative), so a sender never
    changes cells it cannot see.  Max is commutative, so the order of the candidates is irrelevant.
    """
    fused = receiver
    for candidate, mask in zip(candidates, masks):
        fused = torch.where(mask[None], torch.maximum(fused, candidate), fused)  # (C, H, W)
    return fused


class FCooperFusion(FeatureFusion):
    """F-Cooper: F = max(F_receiver, F_sender_1, ...) inside each sender's overlap."""

    name = "fcooper"


    def fuse_with_info(self, receiver: Tensor, senders: Sequence[Tensor],
                       masks: Sequence[Tensor]) -> tuple[Tensor, list[FusionInfo]]:
        check_fusion_inputs(receiver, senders, masks)
        return masked_max(receiver, senders, masks), [overlap_info(m) for m in masks]

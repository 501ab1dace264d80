"""Ego (no cooperation): the receiver's own map, whatever the senders sent."""
from __future__ import annotations

from typing import Sequence

from torch import Tensor

from coff.fusion.base import FeatureFusion, FusionInfo, check_fusion_inputs, overlap_info


class EgoFusion(FeatureFusion):
    """Returns the receiver map unchanged."""

    name = "ego"


    def fuse_with_info(self, receiver: Tensor, senders: Sequence[Tensor],
                       masks: Sequence[Tensor]) -> tuple[Tensor, list[FusionInfo]]:
        check_fusion_inputs(receiver, senders, masks)
        return receiver, [overlap_info(m) for m in masks]

"""Ego (no cooperation): the receiver's own map, whatever the senders sent."""
from __future__ import annotations

from typing import Sequence

from torch import Tensor

from coff.fusion.base import FusionInfo, check_fusion_inputs, overlap_info


class EgoFusion:
    """Returns the receiver map unchanged."""

    name = "ego"

    def fuse(self, receiver: Tensor, senders: Sequence[Tensor], masks: Sequence[Tensor]) -> Tensor:
        """(C, H, W) receiver map, ignoring the senders."""
        return self.fuse_with_info(receiver, senders, masks)[0]

    def fuse_with_info(self, receiver: Tensor, senders: Sequence[Tensor],
                       masks: Sequence[Tensor]) -> tuple[Tensor, list[FusionInfo]]:
        check_fusion_inputs(receiver, senders, masks)
        return receiver, [overlap_info(m) for m in masks]

"""provmax: F-Cooper's max plus a learned correction that knows which agent each cell came from.

Not the paper's: a new method beside F-Cooper and CoFF (docs/fusion.md, "provmax").  In every cell
some sender covers and some agent occupies,

    F(cell) = relu( max(F_r, F_s1, ...) + g(F_r, max_k F_sk, [F_r occupied, some F_sk occupied, covering share]) )

where g is :class:`coff.model.provenance.ProvenanceAdapter`, trained in the loop with the RPN.  It
sees the receiver's vector and the senders' apart, which the max alone has merged, so it can learn
to drop the receiver's road features from a car only the sender sees (the 9 points F-Cooper's max
costs there).  g starts at zero: untrained, provmax is F-Cooper.  A cell no sender covers keeps
the receiver's value and an empty cell stays zero, as in F-Cooper.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from coff.fusion.base import FeatureFusion, FusionInfo, fuse_stacked
from coff.model.codec import occupied_columns
from coff.model.provenance import MAX_SENDERS_SCALE, ProvenanceAdapter


def senders_max(senders: Tensor, masks: Tensor) -> Tensor:
    """(K, C, H, W) senders, (K, H, W) masks -> (C, H, W) max of the covering senders (0 where none)."""
    return (senders * masks[:, None].to(senders.dtype)).amax(dim=0)  # maps are >= 0: a zero never wins wrongly


def provenance_fuse(adapter: ProvenanceAdapter, receiver: Tensor, senders: Tensor, masks: Tensor) -> Tensor:
    """(C, H, W) receiver, (K, C, H, W) warped senders, (K, H, W) bool masks -> (C, H, W) fused map."""
    channels = receiver.shape[0]
    theirs = senders_max(senders, masks)
    covered = masks.any(dim=0)
    # F-Cooper's map from the senders' max, not a second pass over every sender (maps are >= 0)
    maxed = torch.where(covered[None], torch.maximum(receiver, theirs), receiver)
    own_flat, theirs_flat = receiver.reshape(channels, -1), theirs.reshape(channels, -1)
    own_occupied, their_occupied = occupied_columns(own_flat), occupied_columns(theirs_flat)
    covering = masks.reshape(masks.shape[0], -1).sum(dim=0)  # (H*W,) senders covering each cell
    cells = ((covering > 0) & (own_occupied | their_occupied)).nonzero().squeeze(1)  # (N,)
    if cells.numel() == 0:
        return maxed
    flags = torch.stack([own_occupied[cells], their_occupied[cells], covering[cells] / MAX_SENDERS_SCALE],
                        dim=1).to(receiver.dtype)  # (N, 3)
    own_cells, their_cells = own_flat[:, cells].T, theirs_flat[:, cells].T  # (N, C)
    maxed_flat = maxed.reshape(channels, -1)
    corrected = torch.relu(maxed_flat[:, cells].T + adapter(own_cells, their_cells, flags))  # (N, C)
    return maxed_flat.index_copy(1, cells, corrected.T.to(maxed_flat.dtype)).reshape(receiver.shape)


class ProvenanceFusion(FeatureFusion):
    """provmax: the max of F-Cooper corrected per cell by a module that sees each agent's vector."""

    name = "provmax"

    def __init__(self, adapter: ProvenanceAdapter | None):
        if adapter is None:
            raise ValueError("provmax needs weights trained with it (model.provenance_hidden set; "
                             "coff train --fusion provmax), and these weights have no provenance module")
        self.adapter = adapter

    def fuse_with_info(self, receiver: Tensor, senders: Sequence[Tensor],
                       masks: Sequence[Tensor]) -> tuple[Tensor, list[FusionInfo]]:
        return fuse_stacked(receiver, senders, masks, lambda r, s, m: provenance_fuse(self.adapter, r, s, m))

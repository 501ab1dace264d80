"""The learned part of the ``provmax`` fusion: a per-cell correction of F-Cooper's max.

F-Cooper's max cannot tell which agent a value came from: in a cell that only a sender sees, the
receiver's own features of the road or of a nearby object are maxed into the sender's car
(docs/benchmarks.md, "Where a sender's cells are lost").  This module reads, per cell, the receiver's
vector, the senders' max, which of them has anything there and how many senders cover the cell, and
returns a correction that is added to the max.  Its last layer starts at zero, so untrained it is
F-Cooper exactly, and training from F-Cooper's weights starts from F-Cooper's AP.

It runs on the cells some sender covers and some agent occupies only (a gather, not a dense 1x1
conv), so a cell no sender covers keeps the receiver's value, and an empty cell stays zero.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

PROVENANCE_FLAGS = 3  # receiver occupied, some sender occupied, share of the senders covering the cell
MAX_SENDERS_SCALE = 3.0  # the covering count is divided by this (the default max_senders)


class ProvenanceAdapter(nn.Module):
    """(N, 2C + 3) per-cell provenance inputs -> (N, C) correction of the max (zero at init)."""

    def __init__(self, channels: int, hidden: int):
        super().__init__()
        self.inp = nn.Linear(2 * channels + PROVENANCE_FLAGS, hidden)
        self.out = nn.Linear(hidden, channels)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, own: Tensor, senders_max: Tensor, flags: Tensor) -> Tensor:
        """own, senders_max: (N, C) the cells' vectors; flags: (N, 3) -> (N, C)."""
        hidden = torch.relu(self.inp(torch.cat([own, senders_max, flags], dim=1)))
        return self.out(hidden)

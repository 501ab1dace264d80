"""Pillar feature net (Linear + BN + ReLU, max over a pillar's points) scattered to the BEV canvas."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from coff.geometry.grid import BEVGrid
from coff.model.voxelize import PILLAR_FEATURES, Pillars


class PillarEncoder(nn.Module):
    """Pillars -> pseudo-image (B, C_pfn, ny, nx); empty pillars are exactly zero."""

    def __init__(self, grid: BEVGrid, channels: int = 32, bn_momentum: float = 0.1):
        super().__init__()
        self.grid = grid
        self.linear = nn.Linear(PILLAR_FEATURES, channels, bias=False)
        self.norm = nn.BatchNorm1d(channels, eps=1e-3, momentum=bn_momentum)
        self.out_channels = channels

    def forward(self, pillars: Pillars) -> Tensor:
        g, C, B = self.grid, self.out_channels, pillars.batch_size
        x = self.linear(pillars.features)  # (P, C)
        if x.shape[0] == 0:  # no point inside the range: an all-zero canvas
            return x.new_zeros(B, g.ny, g.nx, C).permute(0, 3, 1, 2)
        # Batch statistics need two points; a near-empty batch falls back to the running ones.
        use_batch_stats = self.training and x.shape[0] > 1
        x = F.batch_norm(x, self.norm.running_mean, self.norm.running_var, self.norm.weight, self.norm.bias,
                         use_batch_stats, self.norm.momentum, self.norm.eps)
        x = F.relu(x)  # (P, C), >= 0
        # Points arrive grouped by pillar, so the max over a pillar is a segment reduction.
        pillar_features = torch.segment_reduce(x, "max", lengths=pillars.points_per_pillar)  # (n_pillars, C)
        canvas = torch.zeros(B * g.ny * g.nx, C, device=x.device, dtype=x.dtype)
        canvas.index_put_((pillars.pillar_cell,), pillar_features)  # (B*ny*nx, C); in place: no second canvas
        # (B, ny, nx, C) viewed as (B, C, ny, nx) is channels_last memory: no copy, and the
        # CPU convolutions are fastest in that layout.
        return canvas.view(B, g.ny, g.nx, C).permute(0, 3, 1, 2)  # (B, C, ny, nx)

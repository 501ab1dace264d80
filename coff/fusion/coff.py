"""CoFF: F = {F3 ∪ max(F1, F2·X)}·Y  (Guo et al., "CoFF", IEEE IoT Journal 2021).

F1 = receiver features inside the overlap, F2 = warped sender features there, F3 = receiver
features outside the overlap.  X enhances the sender's features according to how different they
are from the receiver's (S) and how small the overlap is (A_o / A); Y enhances the whole map.
The maths, the two readings of S and the multi-sender rule are in docs/fusion.md.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from coff.fusion.base import FeatureFusion, FusionInfo, check_fusion_inputs
from coff.fusion.config import FusionConfig
from coff.fusion.maxout import masked_max


@torch.no_grad()
def similarity(receiver: Tensor, sender: Tensor, mask: Tensor, s_mode: str) -> Tensor:
    """S of one sender over its overlap: (1,) for "relative" and "mean_l2", (C,) for "per_channel".

    relative: mean over the overlap cells of ||F1 - F2|| / (||F1|| + ||F2||) (0 where both maps are
    empty), which lies in [0, 1] and does not change when a network scales its features.
    mean_l2: mean over the A_o overlap cells of ||F1(cell) - F2(cell)||_2 (vector over channels).
    per_channel: ||F1_c - F2_c||_2 over the overlap cells, divided by A_o (the paper's W·H).
    No gradient: S only selects a weight (docs/fusion.md, "Training").
    """
    overlap_cells = int(mask.sum())
    if overlap_cells == 0:
        raise ValueError("similarity: empty overlap")
    cells = mask.reshape(-1).nonzero().squeeze(1)  # (A_o,) flat indices; index_select beats a 2-D bool index
    diff = (receiver - sender).reshape(receiver.shape[0], -1).index_select(1, cells)  # (C, A_o)
    if s_mode == "relative":
        return relative_difference(receiver.reshape(receiver.shape[0], -1).index_select(1, cells), diff)
    if s_mode == "mean_l2":
        return diff.square().sum(dim=0).sqrt().mean().reshape(1)  # (1,); faster than a dim-0 vector_norm
    if s_mode == "per_channel":
        return torch.linalg.vector_norm(diff, dim=1) / overlap_cells  # (C,)
    raise ValueError(f"unknown s_mode {s_mode!r}")


def relative_difference(f1: Tensor, diff: Tensor) -> Tensor:
    """(1,) mean over the overlap cells (columns) of ||F1 - F2|| / (||F1|| + ||F2||), 0 where both are 0.

    ``f1`` and ``diff`` = F1 - F2 are (C, A_o).  Like the paper's ||F1 - F2|| / (W·H), the sum runs over
    every overlap cell, so S is the share of the overlap where the sender's view differs from the
    receiver's, each cell counted by how much it differs (1: only one map sees something there).
    """
    distance = diff.square().sum(dim=0).sqrt()
    scale = f1.square().sum(dim=0).sqrt() + (f1 - diff).square().sum(dim=0).sqrt()
    per_cell = torch.where(scale > 0, distance / scale.clamp_min(torch.finfo(f1.dtype).tiny), 0.0)
    return per_cell.mean().reshape(1)


def enhancement_x(s: Tensor, overlap_fraction: float, cfg: FusionConfig) -> Tensor:
    """The paper's piecewise X(S, A_o/A), element-wise over ``s``."""
    ratio_term = s / overlap_fraction
    return torch.where(s < cfg.t1, ratio_term + cfg.c1,
                       torch.where(s < cfg.t2, ratio_term + cfg.c2, torch.full_like(s, cfg.x_max)))


class CoFFFusion(FeatureFusion):
    """CoFF fusion with Y = ``cfg.y`` (``coff``) or Y = 1 (``coff_noenh``, enhance=False)."""

    def __init__(self, cfg: FusionConfig | None = None, enhance: bool = True):
        self.cfg = cfg or FusionConfig()
        self.y = self.cfg.y if enhance else 1.0
        self.name = "coff" if enhance else "coff_noenh"

    def sender_weight(self, receiver: Tensor, sender: Tensor, mask: Tensor) -> tuple[Tensor | None, FusionInfo]:
        """X for one sender, shaped to broadcast over (C, H, W) (None if the overlap is empty)."""
        cells = int(mask.sum())
        info = FusionInfo(overlap_cells=cells, overlap_fraction=cells / mask.numel(), s_mode=self.cfg.s_mode)
        if cells == 0:
            return None, info
        s = similarity(receiver, sender, mask, self.cfg.s_mode)  # (1,) or (C,)
        x = enhancement_x(s, info.overlap_fraction, self.cfg)
        info.s, info.x = s.cpu().numpy().astype(np.float64), x.cpu().numpy().astype(np.float64)
        return x.reshape(-1, 1, 1).to(receiver.dtype), info

    def fuse_with_info(self, receiver: Tensor, senders: Sequence[Tensor],
                       masks: Sequence[Tensor]) -> tuple[Tensor, list[FusionInfo]]:
        """Fused (C, H, W) map and one FusionInfo per sender (in the senders' order)."""
        check_fusion_inputs(receiver, senders, masks)
        weighted, used_masks, infos = [], [], []
        for sender, mask in zip(senders, masks):
            x, info = self.sender_weight(receiver, sender, mask)
            infos.append(info)
            if x is not None:
                weighted.append(sender * x)  # F2_k · X_k, (C, H, W)
                used_masks.append(mask)
        # Inside sender k's overlap: max(F1, X_1 F2_1, ..., X_k F2_k); outside all overlaps: F3.
        fused = masked_max(receiver, weighted, used_masks)
        if fused is receiver or self.y == 1.0:  # never scale the caller's receiver map in place
            return fused * self.y, infos
        return fused.mul_(self.y), infos  # fused is a fresh tensor: scale it without another copy


"""CoFF: F = {F3 ∪ max(F1, F2·X)}·Y  (Guo et al., "CoFF", IEEE IoT Journal 2021).

F1 = receiver features inside the overlap, F2 = warped sender features there, F3 = receiver
features outside the overlap.  X enhances the sender's features according to how different they
are from the receiver's (S) and how small the overlap is (A_o / A); Y enhances the whole map.
The maths, the readings of S and the multi-sender rule are in docs/fusion.md.

``x_scope: cell`` is an extension, not the paper's CoFF: S and A_o/A are measured in a window of
``x_window`` cells around each overlap cell, so X is one value per cell (:func:`cell_enhancement_x`).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from coff.fusion.base import FeatureFusion, FusionInfo, check_fusion_inputs
from coff.fusion.config import S_MODES, FusionConfig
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
    f1 = receiver.reshape(receiver.shape[0], -1).index_select(1, cells)  # (C, A_o)
    f2 = sender.reshape(sender.shape[0], -1).index_select(1, cells)
    diff = f1 - f2  # (C, A_o): the overlap cells only, the same values as differencing the whole maps first
    if s_mode == "relative":
        return relative_per_cell(f1, f2, diff).mean().reshape(1)  # (1,) mean over every overlap cell
    if s_mode == "mean_l2":
        return diff.square().sum(dim=0).sqrt().mean().reshape(1)  # (1,); faster than a dim-0 vector_norm
    if s_mode == "per_channel":
        return torch.linalg.vector_norm(diff, dim=1) / overlap_cells  # (C,)
    raise ValueError(f"unknown s_mode {s_mode!r}")


def relative_per_cell(f1: Tensor, f2: Tensor, diff: Tensor) -> Tensor:
    """||F1 - F2|| / (||F1|| + ||F2||) per cell, 0 where both maps are empty; channels on dim 0.

    ``diff`` = F1 - F2, which the caller has already.  Like the paper's ||F1 - F2|| / (W·H), the
    relative S averages this over every overlap cell, so S is the share of the overlap where the
    sender's view differs from the receiver's, each cell counted by how much it differs (1: only one
    map sees something there).  The result keeps dim 0 with size 1.
    """
    distance = diff.square().sum(dim=0, keepdim=True).sqrt()
    scale = f1.square().sum(dim=0, keepdim=True).sqrt() + f2.square().sum(dim=0, keepdim=True).sqrt()
    return torch.where(scale > 0, distance / scale.clamp_min(torch.finfo(scale.dtype).tiny), 0.0)


def enhancement_x(s: Tensor, overlap_fraction: float | Tensor, cfg: FusionConfig) -> Tensor:
    """The paper's piecewise X(S, A_o/A), element-wise over ``s`` (and ``overlap_fraction`` if a tensor)."""
    ratio_term = s / overlap_fraction
    return torch.where(s < cfg.t1, ratio_term + cfg.c1,
                       torch.where(s < cfg.t2, ratio_term + cfg.c2, torch.full_like(s, cfg.x_max)))


def branch_shares(s, cfg: FusionConfig) -> tuple[float, float, float]:
    """Shares of the S values (a non-empty array) in X's three branches: S < t1, t1 <= S < t2, S >= t2."""
    s = np.asarray(s, dtype=float)
    low, high = s < cfg.t1, s >= cfg.t2
    return float(low.mean()), float((~low & ~high).mean()), float(high.mean())


def box_sum(values: Tensor, window: int) -> Tensor:
    """(K, H, W) -> (K, H, W) float64: the sum over the ``window`` x ``window`` cells centred on each cell.

    Cells beyond the map count as 0.  An integral image, so the cost does not grow with the window;
    float64 keeps the differences of large running sums exact to ~1e-12.
    """
    K, H, W = values.shape
    radius = min(window // 2, max(H, W) - 1)  # a wider window adds only cells beyond the map
    side = 2 * radius + 1
    padded = F.pad(values.to(torch.float64), (radius + 1, radius, radius + 1, radius))  # (K, H+side, W+side)
    integral = padded.cumsum(1).cumsum(2)  # integral[:, i, j] = sum of padded[:, :i+1, :j+1]
    return (integral[:, side:, side:] - integral[:, :-side, side:]
            - integral[:, side:, :-side] + integral[:, :-side, :-side])  # (K, H, W)


@torch.no_grad()
def cell_similarity(receiver: Tensor, sender: Tensor, mask: Tensor, s_mode: str,
                    window: int) -> tuple[Tensor, Tensor]:
    """Extension (``x_scope: cell``): S and A_o/A in the window around every cell, float64.

    Returns (S, share): S is (1, H, W) for "relative" and "mean_l2", (C, H, W) for "per_channel";
    share (1, H, W) is the part of the window's in-map cells that lie in the overlap.  Each is the
    paper's formula restricted to the overlap cells of the window, so a window that covers the whole
    map gives :func:`similarity` and A_o/A at every overlap cell.  Both are 0 outside the overlap.
    """
    if int(mask.sum()) == 0:
        raise ValueError("cell_similarity: empty overlap")
    if s_mode not in S_MODES:
        raise ValueError(f"unknown s_mode {s_mode!r}")
    inside = mask[None].to(torch.float64)  # (1, H, W)
    f1, f2 = receiver.to(torch.float64), sender.to(torch.float64)
    diff = (f1 - f2) * inside  # (C, H, W), 0 outside the overlap
    cells = box_sum(inside, window).clamp_min(1.0)  # (1, H, W) overlap cells in each window (>= 1 on the overlap)
    if s_mode == "per_channel":
        s = box_sum(diff.square(), window).clamp_min(0.0).sqrt() / cells  # (C, H, W) ||F1_c - F2_c|| / A_o
    else:
        per_cell = (relative_per_cell(f1, f2, diff) if s_mode == "relative"
                    else diff.square().sum(dim=0, keepdim=True).sqrt())  # (1, H, W)
        s = box_sum(per_cell * inside, window) / cells  # (1, H, W) mean over the window's overlap cells
    share = cells / box_sum(torch.ones_like(inside), window)  # (1, H, W) A_o / A in the window
    return s * inside, share * inside


@torch.no_grad()
def cell_enhancement_x(receiver: Tensor, sender: Tensor, mask: Tensor, cfg: FusionConfig) -> tuple[Tensor, Tensor]:
    """Extension (``x_scope: cell``): (X, S) per cell, (1|C, H, W) float64, from the window's S and A_o/A.

    X is the paper's piecewise rule applied cell by cell; outside the overlap X is 0 (never used).
    """
    s, share = cell_similarity(receiver, sender, mask, cfg.s_mode, cfg.x_window)
    x = enhancement_x(s, share.clamp_min(torch.finfo(torch.float64).tiny), cfg)
    return torch.where(mask[None], x, 0.0), s


class CoFFFusion(FeatureFusion):
    """CoFF fusion with Y = ``cfg.y`` (``coff``) or Y = 1 (``coff_noenh``, enhance=False).

    With ``cfg.x_scope == "cell"`` X is the per-cell extension, not the paper's one X per sender.
    """

    def __init__(self, cfg: FusionConfig | None = None, enhance: bool = True):
        self.cfg = cfg or FusionConfig()
        self.y = self.cfg.y if enhance else 1.0
        self.name = "coff" if enhance else "coff_noenh"

    def sender_weight(self, receiver: Tensor, sender: Tensor, mask: Tensor) -> tuple[Tensor | None, FusionInfo]:
        """X for one sender, shaped to broadcast over (C, H, W) (None if the overlap is empty).

        ``x_scope: cell``: X is (1|C, H, W); the info's S and X are their means over the overlap cells.
        """
        cells = int(mask.sum())
        info = FusionInfo(overlap_cells=cells, overlap_fraction=cells / mask.numel(), s_mode=self.cfg.s_mode,
                          x_scope=self.cfg.x_scope)
        if cells == 0:
            return None, info
        if self.cfg.x_scope == "cell":
            x_cells, s_cells = cell_enhancement_x(receiver, sender, mask, self.cfg)  # (1|C, H, W)
            inside = mask.reshape(-1).nonzero().squeeze(1)  # (A_o,)
            info.s = s_cells.reshape(s_cells.shape[0], -1)[:, inside].mean(dim=1).cpu().numpy()
            info.x = x_cells.reshape(x_cells.shape[0], -1)[:, inside].mean(dim=1).cpu().numpy()
            return x_cells.to(receiver.dtype), info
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


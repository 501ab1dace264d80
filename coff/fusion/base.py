"""What every feature-level fusion strategy shares: the input checks and the diagnostics record.

All feature-level strategies have one signature::

    fuse(receiver (C, H, W), senders: list of warped (C, H, W), masks: list of (H, W) bool) -> (C, H, W)

and a ``fuse_with_info`` variant that also returns one :class:`FusionInfo` per sender.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol, Sequence

import numpy as np
import torch
from torch import Tensor


@dataclass
class FusionInfo:
    """Diagnostics of one sender's contribution: overlap size, similarity S and weight X."""

    overlap_cells: int  # A_o, receiver cells whose centre lies in the sender's range
    overlap_fraction: float  # A_o / A with A = H * W
    s: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (1,) mean_l2 or (C,) per_channel
    x: np.ndarray = field(default_factory=lambda: np.zeros(0))  # same shape as s
    s_mode: str | None = None  # None for strategies without S (ego, fcooper)
    x_scope: str | None = None  # CoFF only: "sender" (the paper) or "cell" (extension; s, x = overlap means)

    def to_json(self) -> dict:
        out = {"overlap_cells": self.overlap_cells, "overlap_fraction": round(self.overlap_fraction, 6),
               "s_mode": self.s_mode, "s": np.round(self.s, 6).tolist(), "x": np.round(self.x, 6).tolist()}
        if self.x_scope == "cell":  # the paper's per-sender X keeps the record it always had
            out["x_scope"] = "cell"
        return out


class FeatureFusion(Protocol):
    """The interface of ego / fcooper / coff; a strategy implements ``fuse_with_info`` only."""

    name: str

    def fuse_with_info(self, receiver: Tensor, senders: Sequence[Tensor],
                       masks: Sequence[Tensor]) -> tuple[Tensor, list[FusionInfo]]: ...

    def fuse(self, receiver: Tensor, senders: Sequence[Tensor], masks: Sequence[Tensor]) -> Tensor:
        """(C, H, W) fused map, without the diagnostics."""
        return self.fuse_with_info(receiver, senders, masks)[0]


def check_fusion_inputs(receiver: Tensor, senders: Sequence[Tensor], masks: Sequence[Tensor]) -> None:
    """Raise ValueError unless shapes agree: receiver (C,H,W), each sender (C,H,W), each mask (H,W)."""
    if receiver.dim() != 3:
        raise ValueError(f"receiver map must be (C, H, W), got {tuple(receiver.shape)}")
    if len(senders) != len(masks):
        raise ValueError(f"{len(senders)} sender maps but {len(masks)} masks")
    for k, (sender, mask) in enumerate(zip(senders, masks)):
        if sender.shape != receiver.shape:
            raise ValueError(f"sender {k} map {tuple(sender.shape)} != receiver {tuple(receiver.shape)}")
        if mask.shape != receiver.shape[1:]:
            raise ValueError(f"sender {k} mask {tuple(mask.shape)} != map size {tuple(receiver.shape[1:])}")


def fuse_stacked(receiver: Tensor, senders: Sequence[Tensor], masks: Sequence[Tensor],
                 fuse: Callable[[Tensor, Tensor, Tensor], Tensor]) -> tuple[Tensor, list[FusionInfo]]:
    """``fuse_with_info`` of a strategy that takes every sender at once: ``fuse(receiver (C, H, W), senders
    (K, C, H, W), masks (K, H, W) bool)``; the receiver's map as it is when no sender is there."""
    check_fusion_inputs(receiver, senders, masks)
    infos = [overlap_info(m) for m in masks]
    if not senders:
        return receiver, infos
    return fuse(receiver, torch.stack(list(senders)), torch.stack(list(masks)).bool()), infos


def overlap_info(mask: Tensor) -> FusionInfo:
    """FusionInfo with only the overlap filled in (strategies that have no S)."""
    cells = int(mask.sum())
    return FusionInfo(overlap_cells=cells, overlap_fraction=cells / mask.numel())

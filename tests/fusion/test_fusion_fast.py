"""AttFuse without the stacked agents tensor, and CoFF's S on the overlap cells only, give the old maps bit
for bit (issue #27).  ``_reference_*`` are the implementations before the change, kept as the oracles.
"""
from __future__ import annotations

import math

import pytest
import torch

from coff.fusion.attfuse import AttFuseFusion, attention_fuse
from coff.fusion.coff import CoFFFusion, relative_per_cell, similarity
from coff.fusion.config import FusionConfig


def _reference_attention_fuse(receiver, senders, masks):
    agents = torch.cat([receiver[None], senders], dim=0)
    scores = (agents * receiver[None]).sum(dim=1) / math.sqrt(receiver.shape[0])
    valid = torch.cat([torch.ones_like(masks[:1]), masks], dim=0)
    weights = torch.softmax(scores.masked_fill(~valid, float("-inf")), dim=0)
    return (weights[:, None] * agents).sum(dim=0)


def _reference_similarity(receiver, sender, mask, s_mode):
    cells = mask.reshape(-1).nonzero().squeeze(1)
    diff = (receiver - sender).reshape(receiver.shape[0], -1).index_select(1, cells)
    if s_mode == "relative":
        f1 = receiver.reshape(receiver.shape[0], -1).index_select(1, cells)
        f2 = sender.reshape(sender.shape[0], -1).index_select(1, cells)
        return relative_per_cell(f1, f2, diff).mean().reshape(1)
    if s_mode == "mean_l2":
        return diff.square().sum(dim=0).sqrt().mean().reshape(1)
    return torch.linalg.vector_norm(diff, dim=1) / int(mask.sum())


def bits(t: torch.Tensor) -> torch.Tensor:
    return t.contiguous().view(torch.int32 if t.dtype == torch.float32 else torch.int64)


def inputs(seed: int, K: int, C: int = 16, H: int = 23, W: int = 37, negative: bool = True):
    g = torch.Generator().manual_seed(seed)
    def sparse():
        x = torch.randn(C, H, W, generator=g) * 3
        x = x if negative else x.relu()
        x = x * (torch.rand(1, H, W, generator=g) < 0.4)  # empty cells, with -0 where x was negative
        return x
    receiver = sparse()
    masks = torch.rand(K, H, W, generator=g) < torch.linspace(0.0, 0.9, K).clamp_min(0.05)[:, None, None]
    senders = torch.stack([sparse() for _ in range(K)]) * masks[:, None]  # warped maps: zero (or -0) outside
    return receiver, senders, masks


@pytest.mark.parametrize("K", [1, 2, 3])
@pytest.mark.parametrize("negative", [True, False])
@pytest.mark.parametrize("shape", [(16, 23, 37), (128, 20, 44)])
def test_attention_fuse_is_bit_identical(K, negative, shape):
    for seed in range(3):
        receiver, senders, masks = inputs(seed, K, *shape, negative=negative)
        expected = _reference_attention_fuse(receiver, senders, masks)
        with torch.inference_mode():
            fast = attention_fuse(receiver, senders, masks)
        assert torch.equal(bits(fast), bits(expected))
        assert torch.equal(bits(AttFuseFusion().fuse(receiver, list(senders), list(masks))), bits(expected))


def test_attention_fuse_keeps_the_graph_when_training():
    receiver, senders, masks = inputs(1, 2)
    receiver.requires_grad_(True)
    fused = attention_fuse(receiver, senders, masks)
    assert torch.equal(bits(fused.detach()), bits(_reference_attention_fuse(receiver.detach(), senders, masks)))
    fused.sum().backward()
    assert receiver.grad is not None


def test_attention_fuse_signed_zeros_and_empty_masks():
    receiver, senders, masks = inputs(2, 3)
    receiver[:, :4] = -0.0
    senders[:, :, :4] = -0.0
    masks[1] = False  # a sender that covers nothing
    expected = _reference_attention_fuse(receiver, senders, masks)
    with torch.no_grad():
        assert torch.equal(bits(attention_fuse(receiver, senders, masks)), bits(expected))


@pytest.mark.parametrize("s_mode", ["relative", "mean_l2", "per_channel"])
def test_similarity_on_the_overlap_cells_only_is_bit_identical(s_mode):
    for seed in range(4):
        receiver, senders, masks = inputs(seed, 3, C=32)
        for k in range(3):
            if not masks[k].any():
                continue
            assert torch.equal(bits(similarity(receiver, senders[k], masks[k], s_mode)),
                               bits(_reference_similarity(receiver, senders[k], masks[k], s_mode)))


@pytest.mark.parametrize("s_mode", ["relative", "mean_l2", "per_channel"])
def test_coff_fusion_map_unchanged(s_mode, monkeypatch):
    receiver, senders, masks = inputs(5, 3, C=32)
    cfg = FusionConfig(s_mode=s_mode)
    fast, fast_info = CoFFFusion(cfg).fuse_with_info(receiver, list(senders), list(masks))
    import coff.fusion.coff as coff_module
    monkeypatch.setattr(coff_module, "similarity", _reference_similarity)
    slow, slow_info = CoFFFusion(cfg).fuse_with_info(receiver, list(senders), list(masks))
    assert torch.equal(bits(fast), bits(slow))
    assert [i.to_json() for i in fast_info] == [i.to_json() for i in slow_info]

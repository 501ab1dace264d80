"""split "block1": the RPN's first block moved before fusion, started from extractor-split weights."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from coff.model.backbone import block1_split_tensors
from coff.model.detector import CooperativeDetector
from coff.train.synthetic import synthetic_frames, tiny_model_config


def _pair():
    torch.manual_seed(0)
    plain = CooperativeDetector(tiny_model_config(split="extractor", wire_channels=16)).eval()
    later = CooperativeDetector(tiny_model_config(split="block1", wire_channels=16)).eval()
    missing, unexpected = later.load_state_dict(block1_split_tensors(plain.state_dict()), strict=False)
    assert not unexpected and all(k.startswith("codec.") for k in missing)  # only the codec starts afresh
    return plain, later


def test_the_later_cut_is_the_same_layers_with_block1_before_fusion():
    plain, later = _pair()
    points = torch.from_numpy(synthetic_frames(1, seed=2)[0].receiver.points)
    with torch.no_grad():
        extractor_map = plain.encode(points)  # (C, H, W)
        block1 = plain.rpn.block1(extractor_map[None])[0]
        occupied = (extractor_map != 0).any(dim=0)  # the extractor's (dilated) occupancy
        sent = later.encode(points)
    assert later.map_channels == later.cfg.block1_channels == sent.shape[0] != extractor_map.shape[0]
    assert torch.allclose(sent, block1 * occupied, atol=1e-5)  # block1's map, background exactly zero
    assert torch.count_nonzero(sent[:, ~occupied]) == 0 and torch.count_nonzero(block1[:, ~occupied]) > 0
    with torch.no_grad():  # the rest of the RPN and the head are the same layers on block1's map
        rest = plain.anchor_head(plain.rpn.fuse(torch.cat([sent[None], plain.rpn.up2(plain.rpn.block2(sent[None]))],
                                                          dim=1)))
        head = later.head(sent[None])
    assert torch.allclose(head.cls, rest.cls, atol=1e-4)


def test_the_codec_is_sized_for_the_exchanged_map():
    _, later = _pair()
    assert later.codec.channels == later.cfg.block1_channels
    with pytest.raises(ValueError, match="wire_channels"):
        dataclasses.replace(tiny_model_config(split="block1"), wire_channels=later.cfg.block1_channels + 1)

"""provmax: untrained it is F-Cooper bit for bit; a hand-set correction gives its known answer; the cells it
may not touch stay; it trains from F-Cooper's weights and refuses weights that lack its module."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from coff.fusion.config import FusionConfig
from coff.fusion.maxout import FCooperFusion
from coff.fusion.pipeline import build_fusion
from coff.fusion.provenance import ProvenanceFusion
from coff.model.config import TrainConfig
from coff.model.detector import CooperativeDetector
from coff.model.provenance import ProvenanceAdapter
from coff.train import checkpoint as ckpt
from coff.train.loop import train
from coff.train.synthetic import synthetic_frames, tiny_model_config

C, H, W = 6, 5, 7


def _inputs(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    receiver = torch.relu(torch.randn((C, H, W), generator=g))
    receiver[:, :2] = 0  # rows the receiver does not see
    senders = torch.relu(torch.randn((2, C, H, W), generator=g))
    senders[:, :, :, :2] = 0  # columns no sender sees
    senders[:, :, 0, 6] = 0  # a cell nobody sees, inside both masks
    masks = torch.rand((2, H, W), generator=g) > 0.3
    masks[:, 0, 6] = True
    return receiver, senders, masks


def test_untrained_provmax_is_fcooper_bit_for_bit():
    receiver, senders, masks = _inputs()
    adapter = ProvenanceAdapter(C, 8)
    fused = ProvenanceFusion(adapter).fuse(receiver, list(senders), list(masks))
    assert torch.equal(fused, FCooperFusion().fuse(receiver, list(senders), list(masks)))


def test_hand_set_correction_leaves_the_senders_alone_where_they_are_larger():
    # hidden = relu(own) = own, correction = -own: F = relu(max(own, senders) - own) in every corrected cell
    receiver, senders, masks = _inputs(1)
    adapter = ProvenanceAdapter(C, C)
    with torch.no_grad():
        adapter.inp.weight.zero_()
        adapter.inp.bias.zero_()
        adapter.inp.weight[:, :C] = torch.eye(C)
        adapter.out.weight.copy_(-torch.eye(C))
    fused = ProvenanceFusion(adapter).fuse(receiver, list(senders), list(masks))
    theirs = torch.where(masks[:, None], senders, torch.zeros(())).amax(dim=0)
    covered = masks.any(dim=0)
    occupied = (receiver != 0).any(dim=0) | (theirs != 0).any(dim=0)
    corrected = covered & occupied
    expected = torch.where(corrected[None], torch.relu(torch.maximum(receiver, theirs) - receiver), receiver)
    assert corrected.sum() > 5 and (~covered).sum() > 0
    assert torch.allclose(fused, expected, atol=1e-6)
    sender_only = corrected & ~(receiver != 0).any(dim=0)
    assert torch.allclose(fused[:, sender_only], theirs[:, sender_only])  # the sender's own vector there


def test_cells_it_may_not_touch_stay_whatever_the_weights():
    receiver, senders, masks = _inputs(2)
    adapter = ProvenanceAdapter(C, 8)
    torch.nn.init.normal_(adapter.out.weight)
    torch.nn.init.normal_(adapter.out.bias)
    fused = ProvenanceFusion(adapter).fuse(receiver, list(senders), list(masks))
    uncovered = ~masks.any(dim=0)
    assert torch.equal(fused[:, uncovered], receiver[:, uncovered])  # no sender covers it: the receiver's
    assert torch.equal(fused[:, 0, 6], torch.zeros(C))  # covered, but nobody sees anything there
    assert (fused >= 0).all()
    assert not torch.equal(fused, FCooperFusion().fuse(receiver, list(senders), list(masks)))
    assert torch.equal(ProvenanceFusion(adapter).fuse(receiver, [], []), receiver)  # no sender


def test_weights_without_the_module_are_refused_with_the_fix():
    receiver, senders, masks = _inputs()
    with pytest.raises(ValueError, match="provenance"):
        build_fusion("provmax", FusionConfig()).fuse(receiver, list(senders), list(masks))
    plain = CooperativeDetector(tiny_model_config())
    with pytest.raises(ValueError, match="provenance"):
        build_fusion("provmax", FusionConfig(), plain)


def test_model_id_of_every_other_config_is_unchanged():
    cfg = tiny_model_config()
    assert "provenance_hidden" not in cfg.to_dict()
    assert dataclasses.replace(cfg, provenance_hidden=16).to_dict()["provenance_hidden"] == 16
    with pytest.raises(ValueError, match="provenance_hidden"):
        dataclasses.replace(cfg, provenance_hidden=0)


def test_trains_from_fcooper_weights_starting_as_fcooper(tmp_path):
    frames = synthetic_frames(4, seed=5, points_per_box=150, ground_points=1200)
    cfg = TrainConfig(batch_size=2, steps=2, lr=2e-3, ckpt_every=100, log_every=1, val_every=0, seed=1)
    fcooper = train(tiny_model_config(), cfg, frames, tmp_path / "fcooper", fusion="fcooper", device="cpu",
                    progress=False)
    with pytest.raises(ValueError, match="provenance_hidden"):
        train(tiny_model_config(), cfg, frames, tmp_path / "bad", fusion="provmax", device="cpu", progress=False)
    model_cfg = dataclasses.replace(tiny_model_config(), provenance_hidden=8)
    start = CooperativeDetector(model_cfg)
    assert not ckpt.load_weights(tmp_path / "fcooper", start)
    assert torch.count_nonzero(start.provenance.out.weight) == 0  # the correction starts at zero
    assert torch.equal(start.anchor_head.conv_cls.weight, fcooper.detector.anchor_head.conv_cls.weight)
    tuned = train(model_cfg, cfg, frames, tmp_path / "provmax", fusion="provmax", init=tmp_path / "fcooper",
                  device="cpu", progress=False)
    assert torch.count_nonzero(tuned.detector.provenance.out.weight) > 0  # the correction learned

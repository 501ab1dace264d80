"""AttFuse: known answers (equal inputs, outside the overlap, a hand-computed cell) and the pipeline."""
from __future__ import annotations

import math

import numpy as np
import torch

from coff.fusion.attfuse import AttFuseFusion
from coff.fusion.config import FusionConfig
from coff.fusion.pipeline import build_fusion, fuse_maps
from coff.geometry.grid import BEVGrid


def _maps(seed: int, c: int = 8, h: int = 5, w: int = 6) -> torch.Tensor:
    return torch.rand((c, h, w), generator=torch.Generator().manual_seed(seed))


def test_equal_inputs_give_the_input_back():
    receiver = _maps(0)
    mask = torch.ones(receiver.shape[1:], dtype=torch.bool)
    fused = AttFuseFusion().fuse(receiver, [receiver.clone(), receiver.clone()], [mask, mask])
    assert torch.allclose(fused, receiver, atol=1e-6)


def test_outside_every_overlap_the_receiver_is_unchanged():
    receiver, sender = _maps(1), _maps(2) * 5
    mask = torch.zeros(receiver.shape[1:], dtype=torch.bool)
    mask[:, :3] = True
    fused = AttFuseFusion().fuse(receiver, [sender], [mask])
    assert torch.equal(fused[:, :, 3:], receiver[:, :, 3:])
    assert not torch.allclose(fused[:, :, :3], receiver[:, :, :3])


def test_hand_computed_two_vector_cell():
    # one cell, C = 2: receiver q = (1, 0), sender k = (3, 1); scores q.q/sqrt(2), q.k/sqrt(2)
    receiver = torch.tensor([1.0, 0.0]).reshape(2, 1, 1)
    sender = torch.tensor([3.0, 1.0]).reshape(2, 1, 1)
    s0, s1 = 1 / math.sqrt(2), 3 / math.sqrt(2)
    w1 = math.exp(s1) / (math.exp(s0) + math.exp(s1))
    expected = (1 - w1) * np.array([1.0, 0.0]) + w1 * np.array([3.0, 1.0])
    fused = AttFuseFusion().fuse(receiver, [sender], [torch.ones(1, 1, dtype=torch.bool)])
    np.testing.assert_allclose(fused.reshape(2).numpy(), expected, rtol=1e-6)


def test_sender_order_does_not_matter_and_gradients_reach_every_map():
    receiver = _maps(3).requires_grad_()
    senders = [_maps(4).requires_grad_(), _maps(5).requires_grad_()]
    masks = [torch.rand(receiver.shape[1:], generator=torch.Generator().manual_seed(k)) > 0.3 for k in (6, 7)]
    fused = AttFuseFusion().fuse(receiver, senders, masks)
    swapped = AttFuseFusion().fuse(receiver, senders[::-1], masks[::-1])
    assert torch.allclose(fused, swapped, atol=1e-6)
    fused.sum().backward()
    assert all(t.grad is not None and t.grad.abs().sum() > 0 for t in [receiver, *senders])


def test_attfuse_through_the_pipeline_with_an_identity_pose():
    grid = BEVGrid(x_range=(0.0, 8.0), y_range=(-4.0, 4.0), z_range=(-3.0, 1.0), cell=0.4, stride=2)
    h, w = grid.map_shape
    receiver = torch.rand((4, h, w), generator=torch.Generator().manual_seed(8))
    fused, infos = fuse_maps(receiver, [receiver.clone()], [np.eye(4)], grid, "attfuse",
                             FusionConfig(align="points"))
    assert torch.allclose(fused, receiver, atol=1e-6)
    assert infos[0].overlap_cells == h * w
    assert build_fusion("attfuse", FusionConfig()).name == "attfuse"

"""The per-cell X (``x_scope: cell``, an extension of CoFF): known answers against the paper's rule."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from coff.fusion.coff import CoFFFusion, box_sum, cell_enhancement_x, cell_similarity, similarity
from coff.fusion.config import S_MODES, FusionConfig
from coff.fusion.pipeline import fuse_maps
from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import pose_to_matrix, sender_to_receiver

H, W = 12, 10
WHOLE_MAP = 2 * max(H, W) - 1  # from every cell, this window reaches every other cell


def sparse_pair(seed: int, C: int = 6) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Receiver and sender maps, zero on about half of the cells, and an irregular overlap."""
    g = torch.Generator().manual_seed(seed)
    receiver = torch.rand(C, H, W, generator=g) * (torch.rand(H, W, generator=g) < 0.5)
    sender = torch.rand(C, H, W, generator=g) * 2 * (torch.rand(H, W, generator=g) < 0.5)
    mask = torch.zeros(H, W, dtype=torch.bool)
    mask[2:9, 3:] = True
    mask[0, 0] = True  # a detached overlap cell
    return receiver, sender * mask, mask


def test_box_sum_against_a_direct_sum():
    values = torch.arange(2 * 5 * 4, dtype=torch.float32).reshape(2, 5, 4)
    got = box_sum(values, 3)
    padded = torch.nn.functional.pad(values.double(), (1, 1, 1, 1))
    want = torch.stack([padded[:, i:i + 3, j:j + 3].sum(dim=(1, 2)) for i in range(5) for j in range(4)], 1)
    assert torch.equal(got, want.reshape(2, 5, 4))
    assert torch.equal(box_sum(values, 1), values.double())
    assert torch.equal(box_sum(values, 101), values.double().sum(dim=(1, 2), keepdim=True).expand(2, 5, 4))


@pytest.mark.parametrize("s_mode", S_MODES)
def test_window_over_the_whole_overlap_gives_the_papers_rule(s_mode):
    receiver, sender, mask = sparse_pair(0)
    paper = FusionConfig(s_mode=s_mode, t1=0.1, t2=0.9)  # thresholds that put the cells in several branches
    cell = FusionConfig(s_mode=s_mode, t1=0.1, t2=0.9, x_scope="cell", x_window=WHOLE_MAP)
    s_paper = similarity(receiver, sender, mask, s_mode).double()  # (1,) or (C,)
    s_cells, share = cell_similarity(receiver, sender, mask, s_mode, WHOLE_MAP)
    assert torch.allclose(s_cells[:, mask], s_paper[:, None].expand(-1, int(mask.sum())), atol=1e-6)
    assert torch.allclose(share[0, mask], torch.full((int(mask.sum()),), mask.sum() / mask.numel(),
                                                     dtype=torch.float64), atol=1e-12)
    fused_paper, [info_paper] = CoFFFusion(paper).fuse_with_info(receiver, [sender], [mask])
    fused_cell, [info_cell] = CoFFFusion(cell).fuse_with_info(receiver, [sender], [mask])
    assert torch.allclose(fused_cell, fused_paper, atol=1e-5)
    assert info_cell.s == pytest.approx(info_paper.s, abs=1e-6)
    assert info_cell.x == pytest.approx(info_paper.x, abs=1e-5)
    assert info_paper.x_scope == "sender" and "x_scope" not in info_paper.to_json()
    assert info_cell.to_json()["x_scope"] == "cell"


def test_hand_computed_relative_window():
    # one channel, one row; the overlap is the first four cells, window 3
    receiver = torch.tensor([[[1.0, 1.0, 0.0, 0.0, 5.0]]])
    sender = torch.tensor([[[1.0, 3.0, 2.0, 0.0, 0.0]]])
    mask = torch.tensor([[True, True, True, True, False]])
    # relative per cell: 0, 2/4, 1, 0 (both empty); window means over the overlap cells of the window
    s, share = cell_similarity(receiver, sender, mask, "relative", 3)
    assert s[0, 0].tolist() == pytest.approx([0.25, 0.5, 0.5, 0.5, 0.0])
    # the window's in-map cells: 2, 3, 3, 3 at the first four; overlap cells in it: 2, 3, 3, 2
    assert share[0, 0].tolist() == pytest.approx([1.0, 1.0, 1.0, 2 / 3, 0.0])
    x, _ = cell_enhancement_x(receiver, sender, mask, FusionConfig.paper(s_mode="relative", x_scope="cell", x_window=3))
    assert x[0, 0].tolist() == pytest.approx([0.25 + 1.5, 1.8, 1.8, 1.8, 0.0])  # 0 outside: never used


def hand_made_scene(C: int = 4) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Overlap = the right 8 of 16 columns. Rows 0-7: both agents see the same car; rows 8-15: only the sender."""
    receiver, sender = torch.zeros(C, 16, 16), torch.zeros(C, 16, 16)
    mask = torch.zeros(16, 16, dtype=torch.bool)
    mask[:, 8:] = True
    car = torch.linspace(0.5, 2.0, C)[:, None, None]
    receiver[:, :8, 8:] = car  # both see the top block (the receiver's own view is identical)
    sender[:, :8, 8:] = car
    sender[:, 8:, 8:] = car  # only the sender sees the bottom block (an occluded car, for the receiver)
    receiver[:, :, :8] = 1.0  # outside the overlap: the receiver's own view, untouched by fusion
    return receiver, sender, mask


@pytest.mark.parametrize("s_mode", ("relative", "mean_l2"))
def test_x_is_higher_where_only_the_sender_sees(s_mode):
    receiver, sender, mask = hand_made_scene()
    cfg = FusionConfig(s_mode=s_mode, x_scope="cell", x_window=3)
    x, s = cell_enhancement_x(receiver, sender, mask, cfg)
    both, sender_only = x[0, 1:7, 9:15], x[0, 9:15, 9:15]  # block interiors: the window stays inside the block
    assert torch.equal(s[0, 1:7, 9:15], torch.zeros(6, 6, dtype=torch.float64))
    assert torch.allclose(both, torch.full_like(both, cfg.c1))  # S = 0, window fully in the overlap: X = c1
    assert torch.allclose(sender_only, torch.full_like(sender_only, cfg.x_max))  # S >= t2: X = x_max
    # the paper's single X gives every overlap cell the same weight
    fused_paper, [info] = CoFFFusion(FusionConfig(s_mode=s_mode)).fuse_with_info(receiver, [sender], [mask])
    fused_cell, _ = CoFFFusion(cfg).fuse_with_info(receiver, [sender], [mask])
    assert info.x.shape == (1,)
    assert torch.allclose(fused_paper[:, 9:15, 9:15] / fused_paper[:, 1:7, 9:15], torch.tensor(1.0))
    assert torch.allclose(fused_cell[:, 9:15, 9:15] / fused_cell[:, 1:7, 9:15], torch.tensor(cfg.x_max / cfg.c1))
    assert torch.equal(fused_cell[:, :, :8], receiver[:, :, :8] * cfg.y)  # F3 outside the overlap


def test_cell_x_is_differentiable_where_the_papers_is():
    receiver, sender, mask = sparse_pair(1)
    grads = {}
    for scope, window in (("sender", 9), ("cell", WHOLE_MAP), ("cell", 3)):
        f1, f2 = receiver.clone().requires_grad_(), sender.clone().requires_grad_()
        cfg = FusionConfig.paper(s_mode="relative", x_scope=scope, x_window=window)
        fused, _ = CoFFFusion(cfg).fuse_with_info(f1, [f2], [mask])
        fused.square().sum().backward()
        assert torch.isfinite(f1.grad).all() and torch.isfinite(f2.grad).all()
        assert f2.grad[:, mask].abs().sum() > 0 and f2.grad[:, ~mask].abs().sum() == 0
        grads[(scope, window)] = (f1.grad, f2.grad)
    for paper_grad, cell_grad in zip(grads[("sender", 9)], grads[("cell", WHOLE_MAP)]):
        assert torch.allclose(paper_grad, cell_grad, atol=1e-4)  # X is a constant of the pass in both


def test_empty_overlap_leaves_the_receiver_times_y():
    receiver, sender, _ = sparse_pair(2)
    empty = torch.zeros(H, W, dtype=torch.bool)
    cfg = FusionConfig.paper(s_mode="relative", x_scope="cell", x_window=5)
    fused, [info] = CoFFFusion(cfg).fuse_with_info(receiver, [sender * 0], [empty])
    assert torch.equal(fused, receiver * cfg.y)
    assert info.overlap_cells == 0 and info.s.size == 0 and info.x.size == 0
    with pytest.raises(ValueError, match="empty overlap"):
        cell_similarity(receiver, sender, empty, "relative", 5)


def test_both_maps_empty_in_the_overlap():
    receiver, mask = torch.zeros(3, H, W), torch.ones(H, W, dtype=torch.bool)
    x, s = cell_enhancement_x(receiver, receiver.clone(), mask, FusionConfig.paper(s_mode="relative", x_scope="cell"))
    assert torch.equal(s, torch.zeros(1, H, W, dtype=torch.float64))
    assert torch.allclose(x, torch.full((1, H, W), 1.2, dtype=torch.float64))


def test_cell_scope_through_fuse_maps_with_a_warp():
    grid = BEVGrid(x_range=(0.0, 12.8), y_range=(-6.4, 6.4), z_range=(-3.0, 1.0), cell=0.4, stride=2)
    g = torch.Generator().manual_seed(3)
    receiver = torch.rand(4, *grid.map_shape, generator=g)
    sender = torch.rand(4, *grid.map_shape, generator=g)
    T = sender_to_receiver(pose_to_matrix([3.0, 1.0, 0, 0, 0, 20.0]), pose_to_matrix([0, 0, 0, 0, 0, 0]))
    for s_mode in S_MODES:
        cfg = FusionConfig(s_mode=s_mode, x_scope="cell", x_window=5)
        fused, [info] = fuse_maps(receiver, [sender], [T], grid, "coff", cfg)
        assert fused.shape == receiver.shape and np.isfinite(info.x).all()
        assert info.x.shape == ((4,) if s_mode == "per_channel" else (1,))


@pytest.mark.parametrize("values, message", [({"x_scope": "window"}, "x_scope must be one of"),
                                             ({"x_window": 4}, "odd integer"), ({"x_window": 0}, "odd integer"),
                                             ({"x_window": -3}, "odd integer"), ({"x_window": 2.0}, "odd integer"),
                                             ({"x_window": True}, "odd integer")])
def test_config_rejects_bad_scope_and_window(values, message):
    with pytest.raises(ValueError, match=message):
        FusionConfig(**values)


def test_config_defaults_are_the_paper():
    cfg = FusionConfig()
    assert cfg.x_scope == "sender" and cfg.x_window % 2 == 1
    assert FusionConfig.from_dict({"x_scope": "cell", "x_window": 5}).x_window == 5

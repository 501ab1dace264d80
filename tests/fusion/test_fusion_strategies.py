"""Ego, F-Cooper and CoFF against hand-computed cases; FusionConfig loading."""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from coff.data.errors import DataError
from coff.fusion.coff import CoFFFusion, enhancement_x, similarity
from coff.fusion.config import FusionConfig
from coff.fusion.ego import EgoFusion
from coff.fusion.maxout import FCooperFusion
from coff.fusion.pipeline import fuse_maps
from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import pose_to_matrix, sender_to_receiver

H, W = 10, 10


def top_half_mask() -> torch.Tensor:
    mask = torch.zeros(H, W, dtype=torch.bool)
    mask[:5] = True  # A_o = 50, A_o / A = 0.5
    return mask


def pair_with_s(s_values: list[float], mode: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """F1 = 0 and F2 constant per channel on the overlap so that S takes the given value(s).

    mean_l2 (one value): F2 = s in channel 0, so every overlap cell is at L2 distance s.
    per_channel: channel c is d_c on A_o cells, ||.||_2 = d_c sqrt(A_o), so d_c = s_c sqrt(A_o).
    """
    mask = top_half_mask()
    cells = int(mask.sum())
    C = len(s_values)
    f1, f2 = torch.zeros(C, H, W), torch.zeros(C, H, W)
    for c, s in enumerate(s_values):
        f2[c][mask] = s if mode == "mean_l2" else s * math.sqrt(cells)
    return f1, f2, mask


@pytest.mark.parametrize("s, expected_x", [(0.1, 0.1 / 0.5 + 1.2), (0.2, 0.2 / 0.5 + 1.5),
                                           (0.15, 0.15 / 0.5 + 1.5), (0.3, 1.8), (0.9, 1.8), (0.0, 1.2)])
def test_x_branches_mean_l2(s, expected_x):
    f1, f2, mask = pair_with_s([s], "mean_l2")
    fused, [info] = CoFFFusion(FusionConfig.paper()).fuse_with_info(f1, [f2], [mask])
    assert info.overlap_cells == 50 and info.overlap_fraction == 0.5
    assert info.s == pytest.approx([s], abs=1e-6)
    assert info.x == pytest.approx([expected_x], abs=1e-5)
    # F1 = 0 inside the overlap, so the fused map there is X * F2 * Y
    assert torch.allclose(fused[0][mask], torch.full((50,), 2 * expected_x * s), atol=1e-5)


def test_x_branches_per_channel_one_x_per_channel():
    s_values = [0.1, 0.2, 0.5, 0.0]
    f1, f2, mask = pair_with_s(s_values, "per_channel")
    fused, [info] = CoFFFusion(FusionConfig.paper(s_mode="per_channel")).fuse_with_info(f1, [f2], [mask])
    expected_x = [0.1 / 0.5 + 1.2, 0.2 / 0.5 + 1.5, 1.8, 1.2]
    assert info.s == pytest.approx(s_values, abs=1e-6)
    assert info.x == pytest.approx(expected_x, abs=1e-5)
    for c in range(4):
        assert torch.allclose(fused[c][mask], 2 * expected_x[c] * f2[c][mask], atol=1e-4)


def test_tiny_hand_example_both_modes():
    # one row of 4 cells, overlap = first two cells (A_o / A = 0.5)
    mask = torch.tensor([[True, True, False, False]])
    f1 = torch.tensor([[[1.0, 0.0, 3.0, 0.0]], [[0.0, 0.0, 0.0, 0.0]]])  # (2, 1, 4)
    f2 = torch.tensor([[[0.8, 0.6, 9.0, 9.0]], [[0.0, 0.0, 9.0, 9.0]]])
    # mean_l2: cell distances 0.2 and 0.6 -> S = 0.4 -> X = 1.8
    fused, [info] = CoFFFusion(FusionConfig.paper()).fuse_with_info(f1, [f2], [mask])
    assert info.s == pytest.approx([0.4]) and info.x == pytest.approx([1.8])
    # ch0: max(1, 1.44) = 1.44, max(0, 1.08) = 1.08, outside overlap F3 = 3, 0; all x 2
    assert torch.allclose(fused[0, 0], torch.tensor([2.88, 2.16, 6.0, 0.0]))
    assert torch.equal(fused[1], torch.zeros(1, 4))  # zero background stays zero after Y
    # per_channel: S_0 = sqrt(0.2^2 + 0.6^2) / 2 = 0.3162 -> X = 1.8; S_1 = 0 -> X = 0 / 0.5 + 1.2
    _, [info] = CoFFFusion(FusionConfig.paper(s_mode="per_channel")).fuse_with_info(f1, [f2], [mask])
    assert info.s == pytest.approx([math.sqrt(0.4) / 2, 0.0], abs=1e-6)
    assert info.x == pytest.approx([1.8, 1.2])
    # receiver wins where it is larger: F1 = 3 vs X F2 = 0.9 * 1.8 at a cell
    f2_small = f2.clone()
    f2_small[0, 0, 0] = 0.5  # distances 0.5, 0.6 -> S = 0.55 -> X = 1.8; max(1, 0.9) = 1
    fused, _ = CoFFFusion(FusionConfig.paper()).fuse_with_info(f1, [f2_small], [mask])
    assert fused[0, 0, 0].item() == pytest.approx(2.0)


def test_y_factor_outside_overlap_and_noenh():
    torch.manual_seed(0)
    f1, f2 = torch.rand(6, H, W), torch.rand(6, H, W) * 5  # sender large everywhere
    mask = top_half_mask()
    cfg = FusionConfig(y=3.0)
    fused = CoFFFusion(cfg).fuse(f1, [f2], [mask])
    noenh = CoFFFusion(cfg, enhance=False).fuse(f1, [f2], [mask])
    assert torch.allclose(fused, 3.0 * noenh)
    assert torch.equal(noenh[:, ~mask], f1[:, ~mask])  # F3 unchanged outside the overlap
    assert torch.allclose(fused[:, ~mask], 3.0 * f1[:, ~mask])


def test_empty_overlap_returns_receiver_times_y():
    f1, f2 = torch.rand(3, H, W), torch.rand(3, H, W)
    empty = torch.zeros(H, W, dtype=torch.bool)
    cfg = FusionConfig()
    fused, [info] = CoFFFusion(cfg).fuse_with_info(f1, [f2], [empty])
    assert torch.allclose(fused, cfg.y * f1)
    assert info.overlap_cells == 0 and info.s.size == 0 and info.x.size == 0


def test_fcooper_is_max_in_overlap_receiver_outside():
    torch.manual_seed(1)
    f1, f2 = torch.randn(4, H, W), torch.randn(4, H, W)
    mask = top_half_mask()
    fused, [info] = FCooperFusion().fuse_with_info(f1, [f2], [mask])
    assert torch.equal(fused[:, mask], torch.maximum(f1, f2)[:, mask])
    assert torch.equal(fused[:, ~mask], f1[:, ~mask])  # even where the sender is larger
    assert info.overlap_cells == 50


def test_ego_ignores_senders():
    f1, f2 = torch.rand(2, H, W), torch.rand(2, H, W)
    assert EgoFusion().fuse(f1, [f2], [top_half_mask()]) is f1


def random_senders(seed: int, count: int = 3):
    g = torch.Generator().manual_seed(seed)
    f1 = torch.rand(8, H, W, generator=g)
    senders = [torch.rand(8, H, W, generator=g) * (k + 1) for k in range(count)]
    masks = [torch.rand(H, W, generator=g) > 0.4 for _ in range(count)]
    return f1, senders, masks


@pytest.mark.parametrize("s_mode", ["mean_l2", "per_channel"])
def test_multi_sender_rule_and_order_independence(s_mode):
    f1, senders, masks = random_senders(2)
    strategy = CoFFFusion(FusionConfig.paper(s_mode=s_mode))
    fused, infos = strategy.fuse_with_info(f1, senders, masks)
    # rule: X_k from F1 vs F2_k over mask k; max(F1, X_k F2_k over the masks covering a cell); x Y
    expected = f1.clone()
    for sender, mask, info in zip(senders, masks, infos):
        x = torch.tensor(info.x, dtype=torch.float32).reshape(-1, 1, 1)
        s_alone = similarity(f1, sender, mask, s_mode)
        assert np.allclose(info.s, s_alone.numpy())  # against the receiver, not the running fusion
        expected = torch.where(mask[None], torch.maximum(expected, x * sender), expected)
    assert torch.allclose(fused, 2.0 * expected)
    for order in itertools.permutations(range(3)):
        permuted, permuted_infos = strategy.fuse_with_info(f1, [senders[k] for k in order], [masks[k] for k in order])
        assert torch.equal(permuted, fused)
        assert [i.x.tolist() for i in permuted_infos] == [infos[k].x.tolist() for k in order]
    fc = FCooperFusion()
    assert torch.equal(fc.fuse(f1, senders, masks), fc.fuse(f1, senders[::-1], masks[::-1]))


def test_enhancement_x_vectorised_and_config_constants():
    cfg = FusionConfig(t1=0.1, t2=0.2, c1=1.0, c2=2.0, x_max=3.0)
    x = enhancement_x(torch.tensor([0.05, 0.1, 0.15, 0.2, 1.0]), 0.25, cfg)
    assert torch.allclose(x, torch.tensor([0.2 + 1.0, 0.4 + 2.0, 0.6 + 2.0, 3.0, 3.0]))


def test_coff_is_differentiable_in_both_maps():
    f1 = torch.rand(4, H, W, requires_grad=True)
    f2 = torch.rand(4, H, W, requires_grad=True)
    fused = CoFFFusion(FusionConfig()).fuse(f1, [f2], [top_half_mask()])
    fused.sum().backward()
    assert torch.isfinite(f1.grad).all() and f1.grad.abs().sum() > 0
    assert torch.isfinite(f2.grad).all() and f2.grad.abs().sum() > 0


def test_bad_inputs_raise():
    with pytest.raises(ValueError):
        CoFFFusion().fuse(torch.zeros(2, H, W), [torch.zeros(3, H, W)], [top_half_mask()])
    with pytest.raises(ValueError):
        FCooperFusion().fuse(torch.zeros(2, H, W), [torch.zeros(2, H, W)], [])


def test_decode_caps_are_checked_and_round_trip(tmp_path):
    with pytest.raises(ValueError, match="pre_nms must be >= max_boxes"):
        FusionConfig(max_boxes=500, pre_nms=400)
    with pytest.raises(ValueError, match="max_boxes must be >= 1"):
        FusionConfig(max_boxes=0)
    cfg = FusionConfig(max_boxes=100, pre_nms=1000)  # the front grid's caps, as a config file can ask
    cfg.to_yaml(tmp_path / "caps.yaml")
    assert FusionConfig.from_yaml(tmp_path / "caps.yaml") == cfg


def test_config_yaml_round_trip_and_unknown_key(tmp_path):
    cfg = FusionConfig.paper(s_mode="per_channel", y=1.5, max_senders=2, comm_range_m=70.0)
    path = tmp_path / "fusion.yaml"
    cfg.to_yaml(path)
    assert FusionConfig.from_yaml(path) == cfg
    (tmp_path / "nested.yaml").write_text("fusion:\n  t1: 0.1\n  t2: 0.2\n")
    assert FusionConfig.from_yaml(tmp_path / "nested.yaml").t2 == 0.2
    (tmp_path / "bad.yaml").write_text("s_mode: mean_l2\nthreshold: 3\n")
    with pytest.raises(DataError, match=r"bad.yaml \[threshold\]"):
        FusionConfig.from_yaml(tmp_path / "bad.yaml")
    with pytest.raises(DataError, match="s_mode"):
        FusionConfig.from_dict({"s_mode": "cosine"}, source="x.yaml")


DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA"))]


@pytest.mark.parametrize("device", DEVICES)
def test_warp_and_coff_on_device_match_cpu(device):
    grid = BEVGrid(x_range=(0.0, 32.0), y_range=(-16.0, 16.0))
    g = torch.Generator().manual_seed(7)
    receiver, sender = torch.rand(8, *grid.map_shape, generator=g), torch.rand(8, *grid.map_shape, generator=g)
    T = sender_to_receiver(pose_to_matrix([9, 3, 1.8, 0, 35, 0]), pose_to_matrix([0, 0, 1.8, 0, 0, 0]))
    cpu, cpu_infos = fuse_maps(receiver, [sender], [T], grid, "coff", FusionConfig())
    out, infos = fuse_maps(receiver.to(device), [sender.to(device)], [T], grid, "coff", FusionConfig())
    assert out.device.type == device
    assert torch.allclose(out.cpu(), cpu, atol=1e-5)
    assert infos[0].overlap_cells == cpu_infos[0].overlap_cells > 0


def test_relative_s_known_answer_and_scale_free():
    # three overlap cells, C = 2: identical vectors (0), only the receiver sees something (1),
    # both empty (0), and a fourth cell outside the overlap that must not count
    receiver = torch.tensor([[[1.0, 2.0, 0.0, 9.0]], [[1.0, 0.0, 0.0, 9.0]]])  # (2, 1, 4)
    sender = torch.tensor([[[1.0, 0.0, 0.0, 0.0]], [[1.0, 0.0, 0.0, 0.0]]])
    mask = torch.tensor([[True, True, True, False]])
    s = similarity(receiver, sender, mask, "relative")
    assert s.shape == (1,) and math.isclose(float(s), 1 / 3, rel_tol=1e-6)
    for scale in (1e-3, 7.0):
        assert math.isclose(float(similarity(receiver * scale, sender * scale, mask, "relative")), 1 / 3, rel_tol=1e-5)


def test_relative_s_lies_in_unit_interval_and_picks_the_paper_branches():
    gen = torch.Generator().manual_seed(3)
    for _ in range(20):
        a = torch.relu(torch.randn((8, 6, 6), generator=gen))
        b = torch.relu(torch.randn((8, 6, 6), generator=gen))
        mask = torch.rand((6, 6), generator=gen) > 0.2
        assert 0.0 <= float(similarity(a, b, mask, "relative")) <= 1.0
    cfg = FusionConfig.paper(s_mode="relative")
    assert math.isclose(float(enhancement_x(torch.tensor([0.1]), 0.5, cfg)), 0.1 / 0.5 + 1.2, rel_tol=1e-6)
    assert math.isclose(float(enhancement_x(torch.tensor([0.2]), 0.5, cfg)), 0.2 / 0.5 + 1.5, rel_tol=1e-6)
    assert math.isclose(float(enhancement_x(torch.tensor([0.6]), 0.5, cfg)), cfg.x_max, rel_tol=1e-6)

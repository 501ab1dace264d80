"""The batched, cached warp gives what the per-sender warp it replaced gave (issue #27).

``_reference_*`` below is the implementation before the change (one float64 sampling grid per sender in
a Python loop, ``F.pad`` of the maps on every call), kept here as the oracle.  With autograd (training)
the warp is bit for bit the reference; in inference the bilinear warp blends only the cells that read
an occupied sender cell (``warp.sparse_bilinear``): the same zero cells, values within ``SPARSE_RTOL``
of the largest (grid_sample fuses multiply-adds; measured 2.4e-7), whole-cell motions exact.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from coff.fusion import warp
from coff.fusion.warp import coverage_masks, sender_pixel_coords, warp_batch
from coff.geometry.grid import BEVGrid

AROUND = BEVGrid()  # the default 360° grid: map (100, 176)
SMALL = BEVGrid(x_range=(-12.0, 12.0), y_range=(-8.0, 8.0))  # map (20, 30): non-power-of-two sides


def _reference_sampling_grid(transforms, grid, padded_hw):
    Hp, Wp = padded_hw
    coords, masks = [], []
    for T in transforms:
        col, row = sender_pixel_coords(T, grid)
        masks.append(warp._inside(col, row, grid))
        coords.append(np.stack([(2 * col + 1) / Wp - 1, (2 * row + 1) / Hp - 1], axis=-1))
    return (torch.from_numpy(np.stack(coords)).to(dtype=torch.float32), torch.from_numpy(np.stack(masks)))


def _reference_warp_batch(sender_maps: torch.Tensor, transforms: Sequence[np.ndarray], grid: BEVGrid,
                          mode: str = "bilinear"):
    B, C, H, W = sender_maps.shape
    Hp, Wp = warp._next_pow2(H), warp._next_pow2(W)
    sample, mask = _reference_sampling_grid(transforms, grid, (Hp, Wp))
    padded = F.pad(sender_maps, (0, Wp - W, 0, Hp - H))
    warped = F.grid_sample(padded, sample.to(sender_maps.dtype), mode=mode, padding_mode="zeros",
                           align_corners=False)
    warped.mul_(mask[:, None].to(warped.dtype))
    return warped, mask


def motion(yaw: float, tx: float, ty: float) -> np.ndarray:
    T = np.identity(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = (tx, ty)
    return T


def random_motions(rng: np.random.Generator, n: int, grid: BEVGrid) -> list[np.ndarray]:
    cell = grid.map_cell
    out = []
    for k in range(n):
        kind = k % 4
        if kind == 0:  # general motion
            out.append(motion(rng.uniform(-math.pi, math.pi), rng.uniform(-20, 20), rng.uniform(-20, 20)))
        elif kind == 1:  # whole-cell shift: an exact copy
            out.append(motion(0.0, cell * rng.integers(-9, 10), cell * rng.integers(-9, 10)))
        elif kind == 2:  # a quarter or half turn onto cell centres
            out.append(motion(math.pi / 2 * rng.integers(1, 4), 0.0, 0.0))
        else:  # no overlap at all
            out.append(motion(rng.uniform(-1, 1), 1e4, -1e4))
    return out


SPARSE_RTOL = 1e-6


def bitwise_equal(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and torch.equal(a.view(torch.int32), b.view(torch.int32))


def warp_equal(a: torch.Tensor, b: torch.Tensor) -> bool:
    """The inference warp against the reference: the same zero cells, values to float rounding."""
    if a.shape != b.shape or a.dtype != b.dtype or not torch.equal(a == 0, b == 0):
        return False
    if a.numel() == 0:
        return True
    return float((a - b).abs().max()) <= SPARSE_RTOL * max(1.0, float(b.abs().max()))


def sparse_maps(B: int, C: int, grid: BEVGrid, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    maps = torch.randn(B, C, *grid.map_shape, generator=gen)
    return maps * (torch.rand(B, 1, *grid.map_shape, generator=gen) < 0.3)  # some empty cells, some negatives


@pytest.mark.parametrize("grid", [SMALL, AROUND], ids=["small", "around"])
@pytest.mark.parametrize("mode", ["bilinear", "nearest"])
def test_batched_warp_matches_the_per_sender_loop(grid, mode):
    rng = np.random.default_rng(7)
    warp._grid_cache.clear()
    for trial in range(3):
        B = (1, 3, 4)[trial]
        transforms = random_motions(rng, B, grid)
        maps = sparse_maps(B, 8, grid, seed=trial)
        expected, expected_mask = _reference_warp_batch(maps, transforms, grid, mode)
        for _ in range(2):  # the second call is served from the sampling-grid cache and the kept buffer
            warped, mask = warp_batch(maps, transforms, grid, mode)
            assert (warp_equal if mode == "bilinear" else bitwise_equal)(warped, expected)
            assert torch.equal(mask, expected_mask) and mask.dtype == torch.bool


def test_pixel_coords_batch_matches_the_single_transform_function():
    rng = np.random.default_rng(3)
    transforms = random_motions(rng, 8, AROUND)
    col, row = warp._pixel_coords_batch([warp.bev_motion(T) for T in transforms], AROUND)
    for k, T in enumerate(transforms):
        c1, r1 = sender_pixel_coords(T, AROUND)
        assert np.array_equal(col[k], c1) and np.array_equal(row[k], r1)
    masks = coverage_masks(transforms, AROUND)
    assert np.array_equal(masks, np.stack([warp._inside(*sender_pixel_coords(T, AROUND), AROUND) for T in transforms]))
    assert coverage_masks([], AROUND).shape == (0, *AROUND.map_shape)


def test_repeated_and_duplicate_transforms_and_a_small_cache(monkeypatch):
    monkeypatch.setattr(warp, "GRID_CACHE_SIZE", 2)
    warp._grid_cache.clear()
    rng = np.random.default_rng(11)
    pool = random_motions(rng, 5, SMALL)
    for trial in range(6):
        transforms = [pool[i] for i in rng.integers(0, len(pool), size=3)]  # duplicates within a batch too
        maps = sparse_maps(3, 4, SMALL, seed=100 + trial)
        expected, expected_mask = _reference_warp_batch(maps, transforms, SMALL)
        warped, mask = warp_batch(maps, transforms, SMALL)
        assert warp_equal(warped, expected) and torch.equal(mask, expected_mask)
        assert len(warp._grid_cache) <= 2


def test_callers_cannot_corrupt_the_cache_or_the_buffer():
    warp._grid_cache.clear()
    T = [motion(0.3, 2.0, -1.0)]
    maps = sparse_maps(1, 4, SMALL, seed=1)
    expected, expected_mask = _reference_warp_batch(maps, T, SMALL)
    warped, mask = warp_batch(maps, T, SMALL)
    mask.fill_(False)  # a caller that edits what it got back
    warped.fill_(7.0)
    other = sparse_maps(3, 4, SMALL, seed=2) * 100  # a larger batch through the same kept buffer, then a smaller one
    warp_batch(other, T * 3, SMALL)
    again, again_mask = warp_batch(maps, T, SMALL)
    assert warp_equal(again, expected) and torch.equal(again_mask, expected_mask)


def test_inference_mode_no_grad_and_autograd_all_agree():
    T = [motion(-0.7, 3.3, 1.2), motion(math.pi, 0.8, 0.0)]
    maps = sparse_maps(2, 4, SMALL, seed=5)
    expected, _ = _reference_warp_batch(maps, T, SMALL)
    with torch.inference_mode():
        inside, _ = warp_batch(maps, T, SMALL)
    outside, _ = warp_batch(maps, T, SMALL)  # the buffer made in inference mode is still usable here
    with torch.no_grad():
        quiet, _ = warp_batch(maps, T, SMALL)
    leaf = maps.clone().requires_grad_(True)
    graded, _ = warp_batch(leaf, T, SMALL)
    graded.sum().backward()
    assert bitwise_equal(graded.detach(), expected)  # training: grid_sample itself
    for out in (inside, outside, quiet):
        assert warp_equal(out, expected)
    assert leaf.grad is not None and leaf.grad.abs().sum() > 0


def test_other_channel_counts_and_dtypes_get_their_own_buffer():
    T = [motion(0.2, -1.0, 2.0)]
    for C, dtype in ((3, torch.float32), (5, torch.float64), (3, torch.float32)):
        maps = sparse_maps(1, C, SMALL, seed=C).to(dtype)
        expected, _ = _reference_warp_batch(maps, T, SMALL)
        warped, _ = warp_batch(maps, T, SMALL)
        assert warped.dtype == dtype and warp_equal(warped, expected)


@pytest.mark.parametrize("fill", [0.05, 1.0], ids=["sparse", "dense"])
def test_inference_warp_blends_only_occupied_cells_and_matches_grid_sample(fill):
    rng = np.random.default_rng(11)
    transforms = random_motions(rng, 4, AROUND)
    gen = torch.Generator().manual_seed(3)
    maps = torch.relu(torch.randn(4, 16, *AROUND.map_shape, generator=gen))
    maps = maps * (torch.rand(4, 1, *AROUND.map_shape, generator=gen) < fill)
    expected, expected_mask = _reference_warp_batch(maps, transforms, AROUND)
    with torch.no_grad():
        warped, mask = warp_batch(maps, transforms, AROUND)
    assert warp_equal(warped, expected) and torch.equal(mask, expected_mask)
    assert bitwise_equal(warped[1:3], expected[1:3])  # whole-cell shift, quarter turn: exact copies
    assert float(warped.abs().sum()) > 0 and float(warped[3].abs().sum()) == 0  # no overlap: all zero


def test_a_list_of_maps_warps_as_their_stack():
    """B (C, H, W) maps (the receiver node's decoded messages, read in place) give what their stack
    gives, in inference and with autograd, in every mode."""
    T = [motion(-0.7, 3.3, 1.2), motion(0.4, -2.0, 0.5)]
    maps = sparse_maps(2, 4, SMALL, seed=8)
    for mode in ("bilinear", "nearest", "splat"):
        with torch.no_grad():
            stacked, stacked_mask = warp_batch(maps, T, SMALL, mode)
            listed, listed_mask = warp_batch(list(maps), T, SMALL, mode)
        assert torch.equal(listed, stacked) and torch.equal(listed_mask, stacked_mask), mode
    leaves = [m.clone().requires_grad_(True) for m in maps]
    graded, _ = warp_batch(leaves, T, SMALL)
    graded.sum().backward()
    expected, _ = _reference_warp_batch(maps, T, SMALL)
    assert bitwise_equal(graded.detach(), expected) and all(leaf.grad.abs().sum() > 0 for leaf in leaves)

"""Warping a sender's BEV feature map into the receiver's grid.

The warp is a rigid motion in the ground plane: only the heading (yaw) and the xy translation of
``T_sender_to_receiver`` are used; z, roll and pitch are ignored because the map has no z axis.

For every receiver cell centre ``p_r`` we find the sender-frame point ``p_s`` with
``p_r = R(yaw) p_s + t`` and sample the sender map there bilinearly
(``torch.nn.functional.grid_sample``, ``align_corners=False``, zero padding).  The overlap mask
marks the receiver cells whose centre lands inside the sender's grid range.

Exactness: sampling positions are computed in float64 and snapped to a cell centre when they are
within ``SNAP_CELLS`` of one; the map is zero-padded to power-of-two sides before sampling so that
cell centres are exactly representable normalised coordinates in float32.  Together these make a
shift by whole cells, or a rotation by a multiple of 90 degrees that maps centres onto centres, an
exact copy, while general motions are plain bilinear interpolation.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import yaw_of

SNAP_CELLS = 1e-6  # offsets below a millionth of a cell are float noise of the pose maths


def _next_pow2(n: int) -> int:
    return 1 << (int(n) - 1).bit_length()


def bev_motion(T_sender_to_receiver: np.ndarray) -> tuple[float, float, float]:
    """(yaw, tx, ty) of a 4x4 transform projected onto the ground plane."""
    T = np.asarray(T_sender_to_receiver, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_sender_to_receiver must be 4x4, got {T.shape}")
    return yaw_of(T), float(T[0, 3]), float(T[1, 3])


def sender_pixel_coords(T_sender_to_receiver: np.ndarray, grid: BEVGrid) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (col, row) in the sender map of every receiver cell centre, each (H, W) float64."""
    yaw, tx, ty = bev_motion(T_sender_to_receiver)
    x_r, y_r = grid.cell_centers()  # (H, W) metric receiver cell centres
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = x_r - tx, y_r - ty
    # p_s = R(yaw)^T (p_r - t)
    x_s = c * dx + s * dy
    y_s = -s * dx + c * dy
    col = (x_s - grid.x_range[0]) / grid.map_cell - 0.5
    row = (y_s - grid.y_range[0]) / grid.map_cell - 0.5
    return _snap(col), _snap(row)


def _snap(coord: np.ndarray) -> np.ndarray:
    nearest = np.round(coord)
    return np.where(np.abs(coord - nearest) < SNAP_CELLS, nearest, coord)


def coverage_masks(transforms: Sequence[np.ndarray], grid: BEVGrid) -> np.ndarray:
    """(B, H, W) bool: receiver cells whose centre lies inside each sender's grid range."""
    masks = [_inside(*sender_pixel_coords(T, grid), grid) for T in transforms]
    return np.stack(masks) if masks else np.zeros((0, *grid.map_shape), dtype=bool)


def _inside(col: np.ndarray, row: np.ndarray, grid: BEVGrid) -> np.ndarray:
    # A centre is inside the sender's range iff x_min <= x < x_max, i.e. -0.5 <= col < W - 0.5.
    H, W = grid.map_shape
    return (col >= -0.5) & (col < W - 0.5) & (row >= -0.5) & (row < H - 0.5)


def _sampling_grid(transforms: Sequence[np.ndarray], grid: BEVGrid, padded_hw: tuple[int, int],
                   device) -> tuple[Tensor, Tensor]:
    """Normalised grid_sample grids (B, H, W, 2) for a padded map, and overlap masks (B, H, W)."""
    Hp, Wp = padded_hw
    coords, masks = [], []
    for T in transforms:
        col, row = sender_pixel_coords(T, grid)
        masks.append(_inside(col, row, grid))
        # align_corners=False: pixel k of an n-wide input has its centre at (2k + 1) / n - 1.
        coords.append(np.stack([(2 * col + 1) / Wp - 1, (2 * row + 1) / Hp - 1], axis=-1))
    sample = torch.from_numpy(np.stack(coords)).to(device=device, dtype=torch.float32)
    mask = torch.from_numpy(np.stack(masks)).to(device=device)
    return sample, mask


def warp_batch(sender_maps: Tensor, transforms: Sequence[np.ndarray], grid: BEVGrid,
               mode: str = "bilinear") -> tuple[Tensor, Tensor]:
    """Warp B sender maps (B, C, H, W) with their B sender->receiver transforms.

    ``mode`` "bilinear" blends the four nearest sender cells; "nearest" copies one, so a sparse
    map's non-zero values are moved, never smeared over empty neighbours; "splat" pushes every
    sender cell forward into the receiver cell its centre lands in (max where two land together), so
    each occupied cell arrives exactly once, at whole-cell positions, with no hole and no copy.

    Returns the warped maps (B, C, H, W), zero outside each overlap, and the overlap masks
    (B, H, W) bool, both on the maps' device.  Differentiable with respect to the maps.
    """
    if sender_maps.dim() != 4:
        raise ValueError(f"sender_maps must be (B, C, H, W), got {tuple(sender_maps.shape)}")
    B, C, H, W = sender_maps.shape
    if (H, W) != grid.map_shape:
        raise ValueError(f"sender map is {H}x{W} but the grid's map is {grid.map_shape}")
    if len(transforms) != B:
        raise ValueError(f"{B} sender maps but {len(transforms)} transforms")
    if mode == "splat":
        return splat_batch(sender_maps, transforms, grid)
    Hp, Wp = _next_pow2(H), _next_pow2(W)
    sample, mask = _sampling_grid(transforms, grid, (Hp, Wp), sender_maps.device)
    padded = F.pad(sender_maps, (0, Wp - W, 0, Hp - H))  # (B, C, Hp, Wp), zeros beyond the range
    warped = F.grid_sample(padded, sample.to(sender_maps.dtype), mode=mode,
                           padding_mode="zeros", align_corners=False)  # (B, C, H, W)
    # Cells outside the overlap only see zero padding, but bilinear blending at the border may
    # leak a fraction of the edge cell; masking keeps "outside the overlap" exactly zero.
    warped.mul_(mask[:, None].to(warped.dtype))  # in place: grid_sample's output is a fresh tensor
    return warped, mask


def receiver_cells_of_sender(T_sender_to_receiver: np.ndarray, grid: BEVGrid) -> np.ndarray:
    """(H*W,) int64: the receiver cell (flat row-major index) each sender cell centre lands in; -1 outside."""
    yaw, tx, ty = bev_motion(T_sender_to_receiver)
    x_s, y_s = grid.cell_centers()
    c, s = np.cos(yaw), np.sin(yaw)
    x_r, y_r = c * x_s - s * y_s + tx, s * x_s + c * y_s + ty
    col = _snap(((x_r - grid.x_range[0]) / grid.map_cell).ravel() - 0.5) + 0.5
    row = _snap(((y_r - grid.y_range[0]) / grid.map_cell).ravel() - 0.5) + 0.5
    H, W = grid.map_shape
    col, row = np.floor(col).astype(np.int64), np.floor(row).astype(np.int64)
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    return np.where(inside, row * W + col, -1)


def splat_batch(sender_maps: Tensor, transforms: Sequence[np.ndarray], grid: BEVGrid) -> tuple[Tensor, Tensor]:
    """The "splat" warp of :func:`warp_batch`: (B, C, H, W) maps pushed forward cell by cell (max)."""
    B, C, H, W = sender_maps.shape
    warped = []
    for b, T in enumerate(transforms):
        target = torch.from_numpy(receiver_cells_of_sender(T, grid)).to(sender_maps.device)
        moved = target >= 0
        index = target[moved].expand(C, -1)  # (C, n) receiver cells of the sender cells that land inside
        values = sender_maps[b].reshape(C, H * W)[:, moved]
        # maps are >= 0 (ReLU), so the zero start loses nothing
        warped.append(sender_maps.new_zeros(C, H * W).scatter_reduce(1, index, values, reduce="amax"))
    mask = torch.from_numpy(coverage_masks(transforms, grid)).to(sender_maps.device)
    out = torch.stack(warped).view(B, C, H, W)
    return out * mask[:, None].to(out.dtype), mask  # cells outside the overlap stay exactly zero


def warp_to_receiver(sender_map: Tensor, T_sender_to_receiver: np.ndarray, grid: BEVGrid,
                     mode: str = "bilinear") -> tuple[Tensor, Tensor]:
    """Warp one sender map (C, H, W) into the receiver grid -> (warped (C, H, W), overlap_mask (H, W))."""
    warped, mask = warp_batch(sender_map[None], [T_sender_to_receiver], grid, mode)
    return warped[0], mask[0]

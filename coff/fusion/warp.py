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

import threading
from collections import OrderedDict
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from numba import njit
from torch import Tensor

from coff.model.codec import occupied_columns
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
    if not len(transforms):
        return np.zeros((0, *grid.map_shape), dtype=bool)
    return _inside(*_pixel_coords_batch([bev_motion(T) for T in transforms], grid), grid)  # one batched pass


def _inside(col: np.ndarray, row: np.ndarray, grid: BEVGrid) -> np.ndarray:
    # A centre is inside the sender's range iff x_min <= x < x_max, i.e. -0.5 <= col < W - 0.5.
    H, W = grid.map_shape
    return (col >= -0.5) & (col < W - 0.5) & (row >= -0.5) & (row < H - 0.5)


def _pixel_coords_batch(motions: Sequence[tuple[float, float, float]], grid: BEVGrid) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sender_pixel_coords` of B ground-plane motions at once: (col, row), each (B, H, W) float64.

    The same float64 operations, element by element, as the per-transform function (cos and sin are
    taken per motion on the scalar yaw, as there), so the result is bit-identical; only the (H, W)
    array work is batched.
    """
    x_r, y_r = grid.cell_centers()  # (H, W)
    yaw = [m[0] for m in motions]
    c = np.array([np.cos(v) for v in yaw], dtype=np.float64)[:, None, None]  # (B, 1, 1)
    s = np.array([np.sin(v) for v in yaw], dtype=np.float64)[:, None, None]
    tx = np.array([m[1] for m in motions], dtype=np.float64)[:, None, None]
    ty = np.array([m[2] for m in motions], dtype=np.float64)[:, None, None]
    dx, dy = x_r - tx, y_r - ty  # (B, H, W)
    x_s = c * dx + s * dy
    y_s = -s * dx + c * dy
    col = (x_s - grid.x_range[0]) / grid.map_cell - 0.5
    row = (y_s - grid.y_range[0]) / grid.map_cell - 0.5
    return _snap(col), _snap(row)


# Sampling grids depend only on the ground-plane motion and the grid: an evaluation that runs several
# methods on one frame, or a receiver whose senders stand still, computes each once.
GRID_CACHE_SIZE = 64  # motions kept (each a (H, W, 2) float32 grid and a (H, W) mask: ~0.16 MB on the 360° grid)
_grid_cache: "OrderedDict[tuple, tuple[Tensor, Tensor]]" = OrderedDict()
_grid_cache_lock = threading.Lock()


def _sampling_grid(transforms: Sequence[np.ndarray], grid: BEVGrid, padded_hw: tuple[int, int],
                   device) -> tuple[Tensor, Tensor]:
    """Normalised grid_sample grids (B, H, W, 2) for a padded map, and overlap masks (B, H, W).

    One batched float64 computation for the motions not in the cache (:data:`GRID_CACHE_SIZE`
    entries, least recently used dropped); the result is the same as computing each alone.
    """
    Hp, Wp = padded_hw
    motions = [bev_motion(T) for T in transforms]
    keys = [(m, grid, Hp, Wp) for m in motions]
    with _grid_cache_lock:
        found = {k: _grid_cache[k] for k in keys if k in _grid_cache}
        for k in found:
            _grid_cache.move_to_end(k)
    missing = list(dict.fromkeys(k for k in keys if k not in found))
    if missing:
        col, row = _pixel_coords_batch([k[0] for k in missing], grid)  # (M, H, W) each
        inside = _inside(col, row, grid)
        # align_corners=False: pixel k of an n-wide input has its centre at (2k + 1) / n - 1.
        coords = torch.from_numpy(np.stack([(2 * col + 1) / Wp - 1, (2 * row + 1) / Hp - 1], axis=-1))
        coords = coords.to(torch.float32)  # (M, H, W, 2), rounded once from float64 as before
        computed = {k: (coords[i], torch.from_numpy(inside[i])) for i, k in enumerate(missing)}
        found.update(computed)
        with _grid_cache_lock:
            for k, v in computed.items():
                _grid_cache[k] = v
                _grid_cache.move_to_end(k)
            while len(_grid_cache) > GRID_CACHE_SIZE:
                _grid_cache.popitem(last=False)
    if not keys:
        H, W = grid.map_shape
        return (torch.zeros(0, H, W, 2, device=device), torch.zeros(0, H, W, dtype=torch.bool, device=device))
    sample = torch.stack([found[k][0] for k in keys]).to(device)  # fresh tensors: the cache stays untouched
    mask = torch.stack([found[k][1] for k in keys]).to(device)
    return sample, mask


# The zero-padded copy of the sender maps is made in a buffer kept per thread, so the padding is not
# allocated and zero-filled again on every call (a fresh ~50 MB tensor for three senders on the 360°
# grid); only the maps' own cells are written, and the padding stays zero because nothing else ever
# writes there.  The padded map is a view of that buffer whose row and plane strides are *not* powers
# of two (PAD_SKEW spare rows and columns, never read): with power-of-two strides the four corners
# grid_sample gathers fall into the same cache sets, and the sampling ran 2-3x slower on a CPU.  The
# sizes, hence the coordinates and the result, are those of the power-of-two map.
PAD_SKEW = (1, 16)  # spare rows, spare columns (16 floats: rows stay 64-byte aligned)
_pad_buffers = threading.local()


def _padded(sender_maps: Tensor, Hp: int, Wp: int) -> Tensor:
    """(B, C, H, W) -> (B, C, Hp, Wp), zeros beyond the map; equal to ``F.pad`` of the maps."""
    B, C, H, W = sender_maps.shape
    if sender_maps.requires_grad or sender_maps.device.type != "cpu":
        return F.pad(sender_maps, (0, Wp - W, 0, Hp - H))  # autograd (and other devices) take the plain path
    key = (C, Hp, Wp, sender_maps.dtype)
    buffer = getattr(_pad_buffers, "buffer", None)
    if buffer is None or getattr(_pad_buffers, "key", None) != key or buffer.shape[0] < B:
        with torch.inference_mode(False):  # a normal tensor, usable inside and outside inference mode
            buffer = torch.zeros(max(B, 1), C, Hp + PAD_SKEW[0], Wp + PAD_SKEW[1], dtype=sender_maps.dtype)
        _pad_buffers.buffer, _pad_buffers.key = buffer, key
    padded = buffer[:B, :, :Hp, :Wp]  # (B, C, Hp, Wp) with skewed strides
    padded[:, :, :H, :W] = sender_maps
    return padded


def warp_batch(sender_maps: Tensor | Sequence[Tensor], transforms: Sequence[np.ndarray], grid: BEVGrid,
               mode: str = "bilinear") -> tuple[Tensor, Tensor]:
    """Warp B sender maps (B, C, H, W), or a list of B (C, H, W) maps, with their B sender->receiver transforms.

    ``mode`` "bilinear" blends the four nearest sender cells; "nearest" copies one, so a sparse
    map's non-zero values are moved, never smeared over empty neighbours; "splat" pushes every
    sender cell forward into the receiver cell its centre lands in (max where two land together), so
    each occupied cell arrives exactly once, at whole-cell positions, with no hole and no copy.

    Returns the warped maps (B, C, H, W), zero outside each overlap, and the overlap masks
    (B, H, W) bool, both on the maps' device.  Differentiable with respect to the maps.
    """
    if not isinstance(sender_maps, Tensor):  # B (C, H, W) maps
        maps = list(sender_maps)
        if not (mode == "bilinear" and maps and all(m.dim() == 3 and _sparse_path(m) for m in maps)
                and len({(m.shape, m.dtype) for m in maps}) == 1):
            return warp_batch(torch.stack(maps), transforms, grid, mode)
        sender_maps = maps  # the sparse blend reads each map where it is: no (B, C, H, W) copy
    elif sender_maps.dim() != 4:
        raise ValueError(f"sender_maps must be (B, C, H, W), got {tuple(sender_maps.shape)}")
    B, (C, H, W) = len(sender_maps), sender_maps[0].shape
    if (H, W) != grid.map_shape:
        raise ValueError(f"sender map is {H}x{W} but the grid's map is {grid.map_shape}")
    if len(transforms) != B:
        raise ValueError(f"{B} sender maps but {len(transforms)} transforms")
    if mode == "splat":
        return splat_batch(sender_maps, transforms, grid)
    Hp, Wp = _next_pow2(H), _next_pow2(W)
    sample, mask = _sampling_grid(transforms, grid, (Hp, Wp), sender_maps[0].device)
    if mode == "bilinear" and (isinstance(sender_maps, list) or _sparse_path(sender_maps)):
        return sparse_bilinear(sender_maps, sample, mask, (Hp, Wp)), mask
    padded = _padded(sender_maps, Hp, Wp)  # (B, C, Hp, Wp), zeros beyond the range
    warped = F.grid_sample(padded, sample.to(sender_maps.dtype), mode=mode,
                           padding_mode="zeros", align_corners=False)  # (B, C, H, W)
    # Cells outside the overlap only see zero padding, but bilinear blending at the border may
    # leak a fraction of the edge cell; masking keeps "outside the overlap" exactly zero.
    warped.mul_(mask[:, None].to(warped.dtype))  # in place: grid_sample's output is a fresh tensor
    return warped, mask


def _sparse_path(sender_maps: Tensor) -> bool:
    """Inference on the CPU: no gradient to keep, so only the cells that can be non-zero are computed."""
    return sender_maps.device.type == "cpu" and sender_maps.dtype in (torch.float32, torch.float64) \
        and not (sender_maps.requires_grad and torch.is_grad_enabled())


def _bilinear_taps(sample: Tensor, padded_hw: tuple[int, int]) -> tuple[Tensor, Tensor, Tensor]:
    """Every receiver cell's top-left tap (col, row; each (B, H, W) float) and the (B, 4, H, W) weights
    of its taps (x0, y0), (x1, y0), (x0, y1), (x1, y1), as grid_sample takes them.

    The same float formula as ``grid_sample(align_corners=False)`` (unnormalise, floor, the products
    of the distances); grid_sample fuses multiply-adds, so the blends agree to float rounding (~2e-7).
    """
    Hp, Wp = padded_hw
    ix = ((sample[..., 0] + 1) * Wp - 1) / 2
    iy = ((sample[..., 1] + 1) * Hp - 1) / 2
    x0, y0 = torch.floor(ix), torch.floor(iy)
    x1, y1 = x0 + 1, y0 + 1
    weights = torch.stack([(x1 - ix) * (y1 - iy), (ix - x0) * (y1 - iy), (x1 - ix) * (iy - y0), (ix - x0) * (iy - y0)],
                          dim=1)
    return x0, y0, weights


@njit(cache=True, nogil=True)
def _table_row(row_of: np.ndarray, x: int, y: int, H: int, W: int) -> int:
    """The table row of sender cell (x, y): 0 (the zero row) outside the map or where it is empty."""
    return row_of[y * W + x] if 0 <= x < W and 0 <= y < H else 0


@njit(cache=True, nogil=True)
def _blend_occupied(table, row_of, inside, x0, y0, weights, H, W, out) -> None:
    """out[:, cell] = the four taps' table rows blended, for each ``inside`` receiver cell that reads an
    occupied sender cell; the others are left as they are (zero).  One pass, four adds per value."""
    for cell in range(inside.shape[0]):
        if not inside[cell]:
            continue
        x, y = int(x0[cell]), int(y0[cell])
        r0, r1 = _table_row(row_of, x, y, H, W), _table_row(row_of, x + 1, y, H, W)
        r2, r3 = _table_row(row_of, x, y + 1, H, W), _table_row(row_of, x + 1, y + 1, H, W)
        if r0 + r1 + r2 + r3 == 0:
            continue
        w0, w1, w2, w3 = weights[0, cell], weights[1, cell], weights[2, cell], weights[3, cell]
        for c in range(table.shape[1]):  # the sum in grid_sample's tap order
            out[c, cell] = table[r0, c] * w0 + table[r1, c] * w1 + table[r2, c] * w2 + table[r3, c] * w3


def sparse_bilinear(sender_maps: Tensor | Sequence[Tensor], sample: Tensor, mask: Tensor,
                    padded_hw: tuple[int, int]) -> Tensor:
    """The bilinear warp of :func:`warp_batch`, computed only where a tap reads an occupied sender cell.

    A sender's map is sparse (the message carries about a tenth of the cells, the rest are exactly 0),
    so most receiver cells blend four zeros.  The occupied sender cells are gathered once into a
    (cells, C) table, each receiver cell that reads one blends its four table rows in one compiled
    pass (numba; the torch ops it replaced cost ~3 ms a sender in per-op overhead), and every other
    cell stays 0: the result equals grid_sample's (to float rounding) with the same zero cells.  No
    autograd (:func:`_sparse_path`).
    """
    B, (C, H, W) = len(sender_maps), sender_maps[0].shape  # (B, C, H, W), or B (C, H, W) maps
    out = sender_maps[0].new_zeros(B, C, H * W)
    x0, y0, weights = _bilinear_taps(sample.to(out.dtype), padded_hw)  # in the maps' precision
    for b in range(B):
        src = sender_maps[b].reshape(C, H * W)
        occupied = torch.nonzero(occupied_columns(src)).squeeze(1)
        table = torch.cat([src.new_zeros(1, C), src.index_select(1, occupied).t()])  # row 0: the zero cell
        row_of = torch.zeros(H * W, dtype=torch.int64)
        row_of[occupied] = torch.arange(1, len(occupied) + 1)
        _blend_occupied(table.numpy(), row_of.numpy(), mask[b].reshape(-1).numpy(), x0[b].reshape(-1).numpy(),
                        y0[b].reshape(-1).numpy(), weights[b].reshape(4, -1).numpy(), H, W, out[b].numpy())
    return out.view(B, C, H, W)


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

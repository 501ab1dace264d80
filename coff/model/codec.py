"""The learned channel compressor of the wire (issue #20): a 1x1 encoder before it, a 1x1 decoder after it.

A sender compresses its (C, H, W) map to ``wire_channels`` values per cell; the receiver restores
(C, H, W).  Background stays background: the code is zero where the map is zero, and the restored
map is zero wherever no code arrived, so cell-sparse encodings and spatial selection keep working.
The decoder ends in a ReLU because every consumer (the value checks, maxout) expects maps >= 0.

The codec is trained in the loop with the detector (``ModelConfig.wire_channels``,
docs/training.md): :func:`coff.fusion.pipeline.fuse_frame` passes every sender map through
:meth:`ChannelCodec.forward`, so the RPN learns on what a receiver really gets.  A fresh codec
starts from PCA of real maps (:meth:`ChannelCodec.fit_pca`), the best linear code of that width.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def occupied_cells(fmap: Tensor) -> Tensor:
    """(B, C, H, W) -> (B, 1, H, W) float {0, 1}: cells with any non-zero channel."""
    return (fmap != 0).any(dim=1, keepdim=True).to(fmap.dtype)


def occupied_columns(features: Tensor) -> Tensor:
    """(N,) bool: the cells of a (C, N) map with any non-zero channel.

    Two column reductions, about 10x faster on a CPU than ``(features != 0).any(0)``, which makes a
    (C, N) bool tensor first.  -0.0 counts as empty, as for ``!= 0``.
    """
    return (features.amax(dim=0) > 0) | (features.amin(dim=0) < 0)


class ChannelCodec(nn.Module):
    """(B, C, H, W) <-> (B, c, H, W) code; zero cells stay zero both ways."""

    def __init__(self, channels: int, wire_channels: int):
        super().__init__()
        if not 1 <= wire_channels <= channels:
            raise ValueError(f"wire_channels must be in [1, {channels}], got {wire_channels}")
        self.channels, self.wire_channels = channels, wire_channels
        self.encoder = nn.Conv2d(channels, wire_channels, 1)
        self.decoder = nn.Conv2d(wire_channels, channels, 1)

    def compress(self, fmap: Tensor) -> Tensor:
        """(B, C, H, W) map -> (B, c, H, W) code, zero where the map is zero."""
        return self.encoder(fmap) * occupied_cells(fmap)

    def restore(self, code: Tensor) -> Tensor:
        """(B, c, H, W) code -> (B, C, H, W) map >= 0, zero where no code arrived."""
        return F.relu(self.decoder(code)) * occupied_cells(code)

    def compress_cells(self, cells: Tensor) -> Tensor:
        """(N, C) features of N occupied cells -> (N, c): :meth:`compress` for those cells."""
        weight = self.encoder.weight[:, :, 0, 0]  # (c, C)
        return cells @ weight.T + self.encoder.bias

    def restore_cells(self, code: Tensor) -> Tensor:
        """(N, c) codes of N cells -> (N, C): :meth:`restore` for the cells a sparse message carries."""
        weight = self.decoder.weight[:, :, 0, 0]  # (C, c)
        return F.relu(code @ weight.T + self.decoder.bias)

    def compress_map(self, fmap: Tensor, keep: Tensor | None = None) -> Tensor:
        """One (C, H, W) map -> its (c, H, W) code in the ``keep`` cells ((H, W) bool; None: all), zero elsewhere.

        ``compress(fmap[None])[0] * keep``, but only the occupied kept cells are computed: a sender sends
        a few percent of its cells, and the dense 1x1 convolution cost more than the rest of the message.
        """
        flat = fmap.reshape(len(fmap), -1)  # (C, H*W); a copy only for a strided map, so made once
        cells = occupied_columns(flat)
        if keep is not None:
            cells &= keep.reshape(-1)
        index = cells.nonzero()[:, 0]
        code = fmap.new_zeros(self.wire_channels, cells.numel())
        code.index_copy_(1, index, self.compress_cells(flat.index_select(1, index).T).T)
        return code.view(self.wire_channels, *fmap.shape[1:])

    def restore_map(self, code: Tensor) -> Tensor:
        """One (c, H, W) code -> the (C, H, W) map: ``restore(code[None])[0]``, computed only where a code arrived."""
        flat = code.reshape(len(code), -1)  # (c, H*W)
        index = occupied_columns(flat).nonzero()[:, 0]
        fmap = code.new_zeros(self.channels, flat.shape[1])
        fmap.index_copy_(1, index, self.restore_cells(flat.index_select(1, index).T).T)
        return fmap.view(self.channels, *code.shape[1:])

    def forward(self, fmap: Tensor) -> Tensor:
        """The map a receiver gets back (training and in-memory evaluation; no quantisation)."""
        return self.restore(self.compress(fmap))

    @torch.no_grad()
    def fit_pca(self, maps: Tensor) -> float:
        """Set encoder/decoder to the top-``c`` principal components of the occupied cells of ``maps``.

        Returns the share of the cells' variance the code keeps.
        """
        cells = maps.permute(0, 2, 3, 1).reshape(-1, maps.shape[1])  # (B*H*W, C)
        cells = cells[(cells != 0).any(dim=1)].double()
        if len(cells) <= self.wire_channels:
            raise ValueError(f"fit_pca: {len(cells)} occupied cells are too few for {self.wire_channels} channels")
        mean = cells.mean(dim=0)
        _, values, vectors_t = torch.linalg.svd(cells - mean, full_matrices=False)
        basis = vectors_t[:self.wire_channels]  # (c, C), rows orthonormal
        self.encoder.weight.copy_(basis[:, :, None, None].float())
        self.encoder.bias.copy_((-basis @ mean).float())
        self.decoder.weight.copy_(basis.T[:, :, None, None].float())
        self.decoder.bias.copy_(mean.float())
        variance = values.square()
        return float(variance[:self.wire_channels].sum() / variance.sum())

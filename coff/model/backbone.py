"""2-D BEV networks: the backbone (or extractor) whose output agents exchange, and the RPN.

Three split points (ModelConfig.split, docs/model.md):

* ``backbone`` (default): pseudo-image -> :class:`BEVBackbone` (two scales, upsampled, mixed) -> the
  shared 128-channel map; only the 1x1 anchor head runs after fusion.
* ``extractor`` (the CoFF paper's VoxelNet split): pseudo-image -> :class:`PillarExtractor` (one
  strided block) -> the shared 128-channel map; after fusion a region proposal network
  (:class:`MultiScaleBlocks`, two scales plus upsampling) runs on the fused map, so convolutions can
  reconcile a receiver's and a sender's features.
* ``block1`` (fusing later, not the paper's): the extractor and the RPN's first block run on each
  agent's points in its own frame (:class:`ExtractorBlock1`), so the exchanged map is block1's
  64-channel output, read by the network in the frame it was made in; the RPN's second scale, its
  upsampling and mixing run after fusion.  The same layers as ``extractor``, cut one block later, so
  extractor-split weights start it (:func:`block1_split_tensors`).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def _conv_bn_relu(cin: int, cout: int, stride: int, momentum: float, kernel: int = 3) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=False),
            nn.BatchNorm2d(cout, eps=1e-3, momentum=momentum), nn.ReLU(inplace=True)]


class MultiScaleBlocks(nn.Module):
    """block1 (stride ``first_stride``) and block2 (2x coarser), block2 upsampled, concat, 1x1 mix.

    (B, C_in, h, w) -> (B, channels, h / first_stride, w / first_stride), >= 0.  A 3x3 mixing conv
    cost more than the rest on a 2-core CPU, hence 1x1.  With ``first_stride`` 1 the input
    conv is 1x1 too: it only reduces the fused map's channels before the 3x3 convs.
    """

    def __init__(self, in_channels: int, first_stride: int, block1_channels: int, block1_layers: int,
                 block2_channels: int, block2_layers: int, up_channels: int, channels: int, bn_momentum: float):
        super().__init__()
        m = bn_momentum
        layers1 = _conv_bn_relu(in_channels, block1_channels, first_stride, m, kernel=3 if first_stride > 1 else 1)
        for _ in range(block1_layers):
            layers1 += _conv_bn_relu(block1_channels, block1_channels, 1, m)
        layers2 = _conv_bn_relu(block1_channels, block2_channels, 2, m)
        for _ in range(block2_layers):
            layers2 += _conv_bn_relu(block2_channels, block2_channels, 1, m)
        self.block1 = nn.Sequential(*layers1)
        self.block2 = nn.Sequential(*layers2)
        self.up2 = nn.Sequential(
            nn.ConvTranspose2d(block2_channels, up_channels, 2, stride=2, bias=False),
            nn.BatchNorm2d(up_channels, eps=1e-3, momentum=m), nn.ReLU(inplace=True))
        self.fuse = nn.Sequential(*_conv_bn_relu(block1_channels + up_channels, channels, 1, m, kernel=1))
        # channels_last: the CPU (oneDNN) convolutions run several times faster in that layout.
        self.to(memory_format=torch.channels_last)
        self.out_channels = channels

    def forward(self, x: Tensor) -> Tensor:
        x1 = self.block1(x.contiguous(memory_format=torch.channels_last))  # (B, C1, H, W)
        x2 = self.block2(x1)  # (B, C2, H/2, W/2)
        up = self.up2(x2)  # (B, C_up, H, W)
        if up.shape[-2:] != x1.shape[-2:]:  # odd map sizes: pad the upsampled map's last row/col
            up = F.pad(up, (0, x1.shape[-1] - up.shape[-1], 0, x1.shape[-2] - up.shape[-2]))
        return self.fuse(torch.cat([x1, up], dim=1))  # (B, C, H, W)


class OccupancyMask(nn.Module):
    """(B, ny, nx) bool non-empty pillars -> (B, 1, H, W) {0, 1} at map resolution, dilated."""

    def __init__(self, stride: int, dilation: int):
        super().__init__()
        self.stride, self.dilation = stride, dilation

    def forward(self, occupied: Tensor, dtype=torch.float32) -> Tensor:
        occ = occupied.unsqueeze(1).to(dtype)  # (B, 1, ny, nx)
        occ = F.max_pool2d(occ, kernel_size=self.stride, stride=self.stride)  # (B, 1, H, W)
        k = self.dilation
        return F.max_pool2d(occ, kernel_size=k, stride=1, padding=k // 2) if k > 1 else occ


class ExtractorBlock1(nn.Module):
    """split "block1": :class:`PillarExtractor`, then the RPN's first block, masked to zero background."""

    def __init__(self, extractor: "PillarExtractor", block1: nn.Sequential, out_channels: int):
        super().__init__()
        self.extractor, self.block1, self.out_channels = extractor, block1, out_channels

    def forward(self, pseudo_image: Tensor, occupied: Tensor) -> Tensor:
        features = self.extractor(pseudo_image, occupied)  # (B, C, H, W), zero background
        x1 = self.block1(features.contiguous(memory_format=torch.channels_last))  # (B, C1, H, W)
        # block1's BatchNorm shifts empty cells off zero: the mask keeps the wire's sparsity
        return (x1 * self.extractor.occupancy(occupied, x1.dtype)).contiguous()


def block1_split_tensors(tensors: dict[str, Tensor]) -> dict[str, Tensor]:
    """Extractor-split weights renamed for split "block1": the RPN's block1 moves before fusion.

    Their wire codec (sized for the 128-channel map) is left out: the 64-channel map needs its own,
    which starts from PCA like any fresh codec.
    """
    out = {}
    for key, value in tensors.items():
        if key.startswith("codec."):
            continue
        if key.startswith("backbone.blocks."):
            key = "backbone.extractor." + key[len("backbone."):]
        elif key.startswith("rpn.block1."):
            key = "backbone.block1." + key[len("rpn.block1."):]
        out[key] = value
    return out


class BEVBackbone(MultiScaleBlocks):
    """Pseudo-image (B, C_in, ny, nx) -> map (B, channels, ny/2, nx/2), >= 0, zero background.

    The occupancy mask (non-empty pillars, max-pooled to the map and dilated) multiplies the output
    so that cells far from any point are exactly zero (they cost nothing on the wire).
    """

    def __init__(self, in_channels: int, block1_channels: int = 64, block1_layers: int = 3,
                 block2_channels: int = 128, block2_layers: int = 3, up_channels: int = 64,
                 channels: int = 128, stride: int = 2, occupancy_dilation: int = 3, bn_momentum: float = 0.1):
        if stride != 2:
            raise ValueError("BEVBackbone supports a map stride of 2 (block1 is the map)")
        super().__init__(in_channels, stride, block1_channels, block1_layers, block2_channels, block2_layers,
                         up_channels, channels, bn_momentum)
        self.stride = stride
        self.occupancy = OccupancyMask(stride, occupancy_dilation)

    def forward(self, pseudo_image: Tensor, occupied: Tensor) -> Tensor:
        """``occupied``: (B, ny, nx) bool of non-empty pillars."""
        features = super().forward(pseudo_image)  # (B, C, H, W)
        # Standard layout out: consumers (warp, wire encoding) expect plain contiguous maps.
        return (features * self.occupancy(occupied, features.dtype)).contiguous()


class PillarExtractor(nn.Module):
    """The paper's split: pseudo-image -> one strided block -> 1x1 to ``channels``; zero background.

    (B, C_in, ny, nx) -> (B, channels, ny/2, nx/2).  Only local (3x3, two layers) context: the
    wide-context convolutions are the RPN's, after fusion.
    """

    def __init__(self, in_channels: int, hidden: int = 64, layers: int = 1, channels: int = 128, stride: int = 2,
                 occupancy_dilation: int = 3, bn_momentum: float = 0.1):
        super().__init__()
        if stride != 2:
            raise ValueError("PillarExtractor supports a map stride of 2")
        m = bn_momentum
        blocks = _conv_bn_relu(in_channels, hidden, stride, m)
        for _ in range(layers):
            blocks += _conv_bn_relu(hidden, hidden, 1, m)
        blocks += _conv_bn_relu(hidden, channels, 1, m, kernel=1)
        self.blocks = nn.Sequential(*blocks)
        self.to(memory_format=torch.channels_last)
        self.occupancy = OccupancyMask(stride, occupancy_dilation)
        self.stride = stride
        self.out_channels = channels

    def forward(self, pseudo_image: Tensor, occupied: Tensor) -> Tensor:
        features = self.blocks(pseudo_image.contiguous(memory_format=torch.channels_last))  # (B, C, H, W)
        return (features * self.occupancy(occupied, features.dtype)).contiguous()

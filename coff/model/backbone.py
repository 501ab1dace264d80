"""2-D BEV backbone: the output is the shared 128-channel feature map at the grid's stride."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def _conv_bn_relu(cin: int, cout: int, stride: int, momentum: float) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm2d(cout, eps=1e-3, momentum=momentum), nn.ReLU(inplace=True)]


class BEVBackbone(nn.Module):
    """Pseudo-image (B, C_in, ny, nx) -> map (B, channels, ny/2, nx/2), >= 0, zero background.

    block1: stride 2 (map resolution), block2: stride 4; block2 is upsampled back (transposed
    conv), both are concatenated and mixed by a 1x1 conv (a 3x3 one there cost more than the
    rest of the backbone on a 2-core CPU).  The occupancy mask (non-empty pillars, max-pooled to
    the map and dilated) multiplies the output so that cells far from any point are exactly zero.
    """

    def __init__(self, in_channels: int, block1_channels: int = 64, block1_layers: int = 3,
                 block2_channels: int = 128, block2_layers: int = 3, up_channels: int = 64,
                 channels: int = 128, stride: int = 2, occupancy_dilation: int = 3, bn_momentum: float = 0.1):
        super().__init__()
        if stride != 2:
            raise ValueError("BEVBackbone supports a map stride of 2 (block1 is the map)")
        m = bn_momentum
        layers1 = _conv_bn_relu(in_channels, block1_channels, 2, m)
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
        self.fuse = nn.Sequential(
            nn.Conv2d(block1_channels + up_channels, channels, 1, bias=False),
            nn.BatchNorm2d(channels, eps=1e-3, momentum=m), nn.ReLU(inplace=True))
        # channels_last: the CPU (oneDNN) convolutions run several times faster in that layout.
        self.to(memory_format=torch.channels_last)
        self.stride = stride
        self.occupancy_dilation = occupancy_dilation
        self.out_channels = channels

    def forward(self, pseudo_image: Tensor, occupied: Tensor) -> Tensor:
        """``occupied``: (B, ny, nx) bool of non-empty pillars."""
        x1 = self.block1(pseudo_image.contiguous(memory_format=torch.channels_last))  # (B, C1, H, W)
        x2 = self.block2(x1)  # (B, C2, H/2, W/2)
        up = self.up2(x2)  # (B, C2, H, W)
        if up.shape[-2:] != x1.shape[-2:]:  # odd map sizes: pad the upsampled map's last row/col
            up = F.pad(up, (0, x1.shape[-1] - up.shape[-1], 0, x1.shape[-2] - up.shape[-2]))
        features = self.fuse(torch.cat([x1, up], dim=1))  # (B, C, H, W)
        # Standard layout out: consumers (warp, wire encoding) expect plain contiguous maps.
        return (features * self.occupancy_mask(occupied, features.dtype)).contiguous()

    def occupancy_mask(self, occupied: Tensor, dtype=torch.float32) -> Tensor:
        """(B, ny, nx) bool -> (B, 1, H, W) {0, 1}: dilated non-empty cells at map resolution."""
        occ = occupied.unsqueeze(1).to(dtype)  # (B, 1, ny, nx)
        occ = F.max_pool2d(occ, kernel_size=self.stride, stride=self.stride)  # (B, 1, H, W)
        k = self.occupancy_dilation
        return F.max_pool2d(occ, kernel_size=k, stride=1, padding=k // 2) if k > 1 else occ

"""Image backbone + neck: a small ResNet-style CNN trained from scratch (no downloaded weights).

GroupNorm instead of BatchNorm: batches are tiny (1-2 clips) and the env runs the
model in eval mode, so batch statistics would differ between training and use.
"""
from __future__ import annotations

import torch
from torch import nn
import torch.nn.functional as F

# ImageNet statistics; images arrive in [0, 1].
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


def _norm(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, c // 4) or 1, c)


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 convs, stride on the first, 1x1 projection on the shortcut."""

    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.n1 = _norm(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.n2 = _norm(cout)
        self.short = None
        if stride != 1 or cin != cout:
            self.short = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), _norm(cout))

    def forward(self, x):
        y = F.relu(self.n1(self.conv1(x)))
        y = self.n2(self.conv2(y))
        return F.relu(y + (x if self.short is None else self.short(x)))


class Backbone(nn.Module):
    """`[N, 3, h, w]` in [0, 1] -> features `[N, C, h / stride, w / stride]` (C = embed_dim).

    Stem (3x3 conv, stride 2), then one basic block per entry of `channels`, every block
    after the first with stride 2. Neck (FPN-lite): 1x1 laterals on the last two stages, the
    coarser upsampled and added, then a 3x3 conv; output at the finer of the two, so
    `stride = 2 * 2 ** (len(channels) - 2)`: 4 for the default (16, 32, 64), i.e. 16 x 28
    features from 64 x 112 images.
    """

    def __init__(self, channels: tuple, embed_dim: int):
        super().__init__()
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)
        c0 = channels[0]
        self.stem = nn.Sequential(nn.Conv2d(3, c0, 3, 2, 1, bias=False), _norm(c0), nn.ReLU(inplace=True))
        blocks, cin = [], c0
        for i, c in enumerate(channels):
            blocks.append(BasicBlock(cin, c, 1 if i == 0 else 2))
            cin = c
        self.blocks = nn.ModuleList(blocks)
        self.lat_top = nn.Conv2d(channels[-1], embed_dim, 1)
        self.lat_fine = nn.Conv2d(channels[-2], embed_dim, 1) if len(channels) >= 2 else None
        self.out = nn.Conv2d(embed_dim, embed_dim, 3, 1, 1)
        # Output stride: stem 2, then stride 2 per block after the first; the neck fuses the last two levels
        # and outputs at the finer one.
        self.stride = 2 * 2 ** max(len(channels) - 2, 0)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.stem((images - self.mean) / self.std)
        feats = []
        for b in self.blocks:
            x = b(x)
            feats.append(x)
        y = self.lat_top(feats[-1])
        if self.lat_fine is not None:
            fine = self.lat_fine(feats[-2])
            y = fine + F.interpolate(y, size=fine.shape[-2:], mode="nearest")
        return self.out(y)

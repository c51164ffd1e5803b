"""Occupancy head: a linear map C -> Z height-bin logits per BEV cell (no activation)."""
from __future__ import annotations

import torch
from torch import nn

from vidar_world.model.fused import full_precision


class OccupancyHead(nn.Module):
    def __init__(self, dim: int, z_bins: int):
        super().__init__()
        self.proj = nn.Conv2d(dim, z_bins, 1)  # a per-cell linear layer

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        """`[B, C, H, W]` -> logits `[B, Z, H, W]` float32 over the forecast volume (bin k: z_min + k*cell_z).

        Always float32, also under bf16 autocast: the read-out takes an argmax along rays and
        bf16 logits (8-bit mantissa) would quantise it into ties; the layer is cheap."""
        with torch.autocast(bev.device.type, enabled=False):
            return self.proj(full_precision(bev))

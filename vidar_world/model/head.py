"""Occupancy head: a linear map C -> Z height-bin logits per BEV cell (no activation)."""
from __future__ import annotations

import torch
from torch import nn


class OccupancyHead(nn.Module):
    def __init__(self, dim: int, z_bins: int):
        super().__init__()
        self.proj = nn.Conv2d(dim, z_bins, 1)  # a per-cell linear layer

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        """`[B, C, H, W]` -> logits `[B, Z, H, W]` over the forecast volume (bin k: z_min + k*cell_z)."""
        return self.proj(bev)

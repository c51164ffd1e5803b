"""Deformable attention (sampling fused on the CPU, `grid_sample` elsewhere: `model.fused`) and BEV grid helpers.

BEV maps are `[B, C, H, W]` in the current LiDAR frame: row i <-> x, column j <-> y
(see `geometry.ForecastGrid`). `grid_sample` takes (gx, gy) = (column, row) in [-1, 1]
with `align_corners=False`, so a metric BEV point (x, y) maps to (y / R, x / R),
R = xy_range: -1 and +1 are the outer edges of the border cells.
"""
from __future__ import annotations

import math

import torch
from torch import nn
import torch.nn.functional as F

from vidar_world.geometry import ForecastGrid
from vidar_world.model.fused import deform_sample, point_softmax


def bev_cell_centres(grid: ForecastGrid) -> torch.Tensor:
    """Metric (x, y) of every BEV cell centre, `[H*W, 2]` float32, row-major (i over x, j over y)."""
    c = (torch.arange(grid.bev_size, dtype=torch.float64) + 0.5) * grid.cell_xy - grid.xy_range
    x, y = torch.meshgrid(c, c, indexing="ij")
    return torch.stack([x.reshape(-1), y.reshape(-1)], -1).float()


def metric_to_bev_grid(xy: torch.Tensor, grid: ForecastGrid) -> torch.Tensor:
    """Metric `[..., 2]` (x, y) -> `grid_sample` coordinates `[..., 2]` (gx, gy) = (y / R, x / R)."""
    return torch.stack([xy[..., 1], xy[..., 0]], -1) / grid.xy_range


def se2_matrix_torch(action: torch.Tensor) -> torch.Tensor:
    """Actions `[B, 3]` (dx, dy, dyaw) -> planar SE(3) `[B, 4, 4]` (differentiable in the action)."""
    B = action.shape[0]
    c, s = torch.cos(action[:, 2]), torch.sin(action[:, 2])
    m = torch.zeros(B, 4, 4, dtype=action.dtype, device=action.device)
    m[:, 0, 0], m[:, 0, 1], m[:, 1, 0], m[:, 1, 1] = c, -s, s, c
    m[:, 0, 3], m[:, 1, 3] = action[:, 0], action[:, 1]
    m[:, 2, 2] = m[:, 3, 3] = 1.0
    return m


def lidar_motion_torch(action: torch.Tensor, lidar_to_ego: torch.Tensor) -> torch.Tensor:
    """Batched `geometry.lidar_motion`: `[B, 4, 4]` mapping frame t's LiDAR points into frame t-1's LiDAR.

    `T = L^-1 E(action) L` (lever arm of the LiDAR mount), `action [B, 3]`, `lidar_to_ego [B, 4, 4]`.
    """
    L = lidar_to_ego.to(action.dtype)
    return torch.linalg.inv(L) @ se2_matrix_torch(action) @ L


def warp_reference_points(centres: torch.Tensor, action: torch.Tensor, lidar_to_ego: torch.Tensor,
                          grid: ForecastGrid) -> torch.Tensor:
    """Where the cells of frame t lie in frame t-1's BEV: `grid_sample` coords `[B, H*W, 2]`.

    `centres [H*W, 2]` metric cell centres of frame t (its LiDAR frame, z = 0 plane),
    `action [B, 3]` the ego-motion from t-1 to t. Sampling frame t-1's BEV at these
    points gives a map aligned to frame t (the BEV is a planar map, so the z of the
    lever-arm transform is dropped).
    """
    return _cells_in(lidar_motion_torch(action, lidar_to_ego), centres.to(action.dtype), grid).float()


def _cells_in(T: torch.Tensor, xy: torch.Tensor, grid: ForecastGrid) -> torch.Tensor:
    """Metric points `xy [HW, 2]` of one frame moved by `T [B, 4, 4]` into another -> its `grid_sample` coords `[B, HW, 2]`."""
    return metric_to_bev_grid(xy @ T[:, :2, :2].transpose(1, 2) + T[:, None, :2, 3], grid)


def warp_bev(bev: torch.Tensor, action: torch.Tensor, lidar_to_ego: torch.Tensor, grid: ForecastGrid) -> torch.Tensor:
    """Resample frame t-1's BEV `[B, C, H, W]` into frame t (bilinear, zeros outside) -> `[B, C, H, W]`."""
    ref = warp_reference_points(bev_cell_centres(grid).to(bev.device), action, lidar_to_ego, grid)
    return resample_bev(bev, ref)


def carry_bev(bev: torch.Tensor, actions: torch.Tensor, lidar_to_ego: torch.Tensor, grid: ForecastGrid,
              mode: str = "bilinear") -> torch.Tensor:
    """Resample frame 0's BEV `[B, C, H, W]` into frame t, `actions [B, t, 3]` the ego-motions from frame 0 to
    frame t, in one lookup (`mode` of `grid_sample`, zeros outside) -> `[B, C, H, W]`; t = 0 returns `bev`."""
    B, C, H, W = bev.shape
    T = torch.eye(4, dtype=torch.float64, device=bev.device).expand(B, 4, 4)
    for k in range(actions.shape[1]):  # frame t -> frame 0 = M_1 M_2 ... M_t (M_k: frame k -> frame k-1)
        T = T @ lidar_motion_torch(actions[:, k].double(), lidar_to_ego.double())
    ref = _cells_in(T, bev_cell_centres(grid).to(bev.device).double(), grid).to(bev.dtype).view(B, H, W, 2)
    return F.grid_sample(bev, ref, mode=mode, padding_mode="zeros", align_corners=False)


def resample_bev(bev: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Read `bev [B, C, H, W]` at one `grid_sample` point per cell, `ref [B, H*W, 2]` (bilinear, zeros
    outside) -> `[B, C, H, W]`."""
    B, C, H, W = bev.shape
    return F.grid_sample(bev, ref.view(B, H, W, 2), mode="bilinear", padding_mode="zeros", align_corners=False)


class DeformableAttention(nn.Module):
    """Multi-head, multi-map deformable attention (Deformable DETR), sampling with `grid_sample`.

    Each query predicts, per head and value map, `points` offsets around its reference
    point (in cells of that map) and softmax weights over all (map, point) pairs.
    """

    def __init__(self, dim: int, heads: int, maps: int, points: int):
        super().__init__()
        self.dim, self.heads, self.maps, self.points = dim, heads, maps, points
        self.offsets = nn.Linear(dim, heads * maps * points * 2)
        self.weights = nn.Linear(dim, heads * maps * points)
        self.value = nn.Linear(dim, dim)
        self.out = nn.Linear(dim, dim)
        self._reset()

    def _reset(self):
        # Deformable DETR init: zero offset weights, biases spread the points on rings
        # around the reference in `heads` directions, so sampling starts diverse.
        nn.init.zeros_(self.offsets.weight)
        ang = torch.arange(self.heads, dtype=torch.float32) * (2 * math.pi / self.heads)
        d = torch.stack([ang.cos(), ang.sin()], -1)
        d = d / d.abs().max(-1, keepdim=True)[0]
        bias = d.view(self.heads, 1, 1, 2).repeat(1, self.maps, self.points, 1)
        bias = bias * torch.arange(1, self.points + 1, dtype=torch.float32).view(1, 1, -1, 1)
        with torch.no_grad():
            self.offsets.bias.copy_(bias.reshape(-1))
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)
        nn.init.xavier_uniform_(self.value.weight)
        nn.init.zeros_(self.value.bias)
        nn.init.xavier_uniform_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, query: torch.Tensor, values: list, refs: list, shapes: list) -> torch.Tensor:
        """`query [B, N, C]`; `values`: `maps` token maps `[B, H_l*W_l, C]` (row-major, the layout
        of the queries themselves, so no transposes); `refs`: `maps` reference points `[B, N, 2]` in
        `grid_sample` coords; `shapes`: `maps` pairs (H_l, W_l). Returns `[B, N, C]`."""
        B, N, C = query.shape
        M, P, L, Dh = self.heads, self.points, self.maps, C // self.heads
        off = self.offsets(query).view(B, N, M, L, P, 2)  # in cells of each map
        w = point_softmax(self.weights(query), B, N, M, L * P).view(B, N, M, L, P)
        value = torch.cat([self.value(v) for v in values], 1) if L > 1 else self.value(values[0])
        ref = torch.stack(refs, 2)[:, :, :, None]  # [B, N, L, 1, 2]
        out = deform_sample(value.view(B, -1, M, Dh), shapes, ref, off, w)  # [B, N, M, Dh]
        return self.out(out.reshape(B, N, C))


class FFN(nn.Module):
    def __init__(self, dim: int, ratio: int):
        super().__init__()
        # Not ReLU(inplace=True): on the Linear's output (a view of its 2-D matmul) an in-place op makes
        # autograd's backward zero-fill and copy the whole hidden gradient (CopySlices), ~4 % of a training step.
        self.net = nn.Sequential(nn.Linear(dim, dim * ratio), nn.ReLU(), nn.Linear(dim * ratio, dim))

    def forward(self, x):
        return self.net(x)


class BEVPositionalEmbedding(nn.Module):
    """Learned row + column embedding (BEVFormer's LearnedPositionalEncoding) -> `[H*W, C]`."""

    def __init__(self, size: int, dim: int):
        super().__init__()
        self.row = nn.Embedding(size, dim // 2)
        self.col = nn.Embedding(size, dim // 2)
        self.size = size

    def forward(self) -> torch.Tensor:
        S = self.size
        r = self.row.weight[:, None, :].expand(S, S, -1)
        c = self.col.weight[None, :, :].expand(S, S, -1)
        return torch.cat([r, c], -1).reshape(S * S, -1)

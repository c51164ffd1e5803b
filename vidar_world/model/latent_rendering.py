"""Multi-group Latent Rendering (ViDAR paper, Sec. 3.2 and supplementary; DESIGN.md section 5).

For every BEV cell q a 2-D ray is cast in the BEV plane from the origin o (the
LiDAR, the centre of the map) through the centre of q, with waypoints
`w_k = o + k * lambda * d`, k = 0, 1, ... (lambda = 1 cell) up to the map border.
Values at waypoints are read bilinearly. Per group g (G groups):

- independent probability   p = sigmoid(Linear_{C->G}(F_bev))                [B, G, H, W]
- conditional probability   P(q) = p(q) * prod_{k: k*lambda < |q - o|} (1 - p(w_k))
  (only waypoints strictly nearer than q), and the same along the ray for the
  waypoints themselves: P(w_k) = p(w_k) * prod_{j < k} (1 - p(w_j))
- ray feature               R(q) = sum_k P(w_k) f(w_k) / (sum_k P(w_k) + eps), the
  normalised expectation over the whole ray to the border, f = Linear_{C->G}(F_bev)
- output                    Linear_{G->C}(P(q) * R(q))                       [B, C, H, W]

As the official code, f is one channel per group and the groups are mapped back to C.
"""
from __future__ import annotations

import math

import torch
from torch import nn
import torch.nn.functional as F

EPS = 1e-6


def bev_rays(size: int, step: float = 1.0):
    """Fixed 2-D rays of a `size x size` BEV map, one per cell, origin at the map centre.

    Returns (in `grid_sample` coordinates, `align_corners=False`):
    - `waypoints [H*W, K, 2]` (gx, gy) of `w_k = o + k * step * d_q`, k = 0..K-1
    - `inside [H*W, K]` bool: waypoint within the map (beyond the border it is ignored)
    - `nearer [H*W, K]` bool: `k * step < |q - o|` (strictly nearer than the cell centre)
    Distances are in cells. K covers the longest ray (to a corner).
    """
    c = torch.arange(size, dtype=torch.float64) + 0.5 - size / 2.0  # cell centre rel. to origin, in cells
    ci, cj = torch.meshgrid(c, c, indexing="ij")
    rel = torch.stack([ci.reshape(-1), cj.reshape(-1)], -1)  # [HW, 2] (row, col) offsets
    r = rel.norm(dim=-1)  # [HW], > 0 (the origin is a cell corner for even sizes)
    d = rel / r.clamp_min(1e-9)[:, None]
    K = int(math.floor(size / 2.0 * math.sqrt(2.0) / step)) + 1
    k = torch.arange(K, dtype=torch.float64) * step
    pos = d[:, None, :] * k[None, :, None]  # [HW, K, 2] rel. to origin, cells
    inside = (pos.abs() <= size / 2.0).all(-1)
    nearer = k[None, :] < r[:, None]
    g = pos / (size / 2.0)  # -> [-1, 1]; (row, col) -> (gy, gx)
    waypoints = torch.stack([g[..., 1], g[..., 0]], -1).float()
    return waypoints, inside, nearer


def sample_on_rays(x: torch.Tensor, waypoints: torch.Tensor) -> torch.Tensor:
    """Bilinear reads of `x [B, G, H, W]` at `waypoints [Q, K, 2]` -> `[B, G, Q, K]`.

    `padding_mode="border"`: waypoints between the last cell centre and the map edge
    take the border value instead of blending with zeros."""
    B = x.shape[0]
    grid = waypoints[None].expand(B, -1, -1, -1)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)


def render_terms(p: torch.Tensor, f: torch.Tensor, waypoints: torch.Tensor, inside: torch.Tensor,
                 nearer: torch.Tensor, eps: float = EPS):
    """Conditional probability and ray feature of every cell.

    `p [B, G, H, W]` independent probabilities in (0, 1), `f [B, G, H, W]` per-group
    features, rays from `bev_rays`. Returns `(P [B, G, H, W], R [B, G, H, W])`.
    """
    B, G, H, W = p.shape
    pw = sample_on_rays(p, waypoints) * inside  # [B, G, Q, K]; outside the map: p = 0 (free)
    fw = sample_on_rays(f, waypoints)
    # log-transmittance: log prod (1 - p) as a cumulative sum, stable and with clean gradients.
    log_free = torch.log1p(-pw.clamp(max=1.0 - 1e-6))
    cum = torch.cumsum(log_free, -1)
    excl = torch.cat([torch.zeros_like(cum[..., :1]), cum[..., :-1]], -1)  # sum over j < k
    Pw = pw * torch.exp(excl)  # [B, G, Q, K] conditional probability of each waypoint
    R = (Pw * fw).sum(-1) / (Pw.sum(-1) + eps)  # [B, G, Q]
    T_cell = torch.exp((log_free * nearer).sum(-1))  # waypoints strictly nearer than the cell
    P = p.flatten(2) * T_cell  # [B, G, Q]
    return P.view(B, G, H, W), R.view(B, G, H, W)


class LatentRendering(nn.Module):
    """`[B, C, H, W]` -> `[B, C, H, W]` geometric features (no residual, as the official code)."""

    def __init__(self, dim: int, groups: int, size: int, step: float = 1.0, batch_chunk: int = 8):
        super().__init__()
        self.density = nn.Conv2d(dim, groups, 1)
        self.feature = nn.Conv2d(dim, groups, 1)
        self.back = nn.Conv2d(groups, dim, 1)
        wp, inside, nearer = bev_rays(size, step)
        self.register_buffer("waypoints", wp, persistent=False)
        self.register_buffer("inside", inside.float(), persistent=False)
        self.register_buffer("nearer", nearer.float(), persistent=False)
        # The [B, G, H*W, K] ray tensors are large (64 x 16 x 4096 x 46 floats at batch 64), so the
        # batch is processed in chunks; autograd keeps them anyway, so this only helps inference.
        self.batch_chunk = batch_chunk

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        p = torch.sigmoid(self.density(bev))
        f = self.feature(bev)
        outs = []
        for s in range(0, bev.shape[0], self.batch_chunk):
            P, R = render_terms(p[s:s + self.batch_chunk], f[s:s + self.batch_chunk], self.waypoints,
                                self.inside, self.nearer)
            outs.append(P * R)
        return self.back(torch.cat(outs, 0))

"""BEVFormer-style History Encoder: camera features -> BEV `[B, C, H, W]` in the current LiDAR frame.

Each layer (post-norm, as BEVFormer):
  q = LN(q + TemporalSelfAttention(q, [previous BEV aligned by ego-motion, q]))
  q = LN(q + SpatialCrossAttention(q, camera features))
  q = LN(q + FFN(q))
Latent Rendering runs inside the encoder after layer `render_after_layer` (official
code) or after the last layer (`render_placement="between"`, the paper's figure).
History frames are encoded recurrently, oldest first; each frame's BEV is the
previous BEV of the next.
"""
from __future__ import annotations

import torch
from torch import nn

from vidar_world.model.attention import (FFN, BEVPositionalEmbedding, DeformableAttention, bev_cell_centres,
                                         metric_to_bev_grid, warp_reference_points)
from vidar_world.model.config import ModelConfig
from vidar_world.model.fused import add_layer_norm, deform_sample, point_softmax
from vidar_world.model.latent_rendering import LatentRendering


def pillar_points(cfg: ModelConfig) -> torch.Tensor:
    """3-D points of every BEV pillar in the LiDAR frame, `[H*W, Zp, 3]`: cell centre at
    `pillar_points` heights spread uniformly (bin centres) over [z_min, z_max]."""
    g = cfg.grid
    xy = bev_cell_centres(g)
    z = g.z_min + (torch.arange(cfg.pillar_points, dtype=torch.float32) + 0.5) * (g.z_max - g.z_min) / cfg.pillar_points
    Q, Zp = xy.shape[0], z.shape[0]
    return torch.cat([xy[:, None, :].expand(Q, Zp, 2), z[None, :, None].expand(Q, Zp, 1)], -1)


def project_to_cameras(points: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor,
                       lidar_to_ego: torch.Tensor, image_hw: tuple):
    """Project LiDAR-frame points into every camera.

    `points [Q, Zp, 3]`, `intrinsics [B, Ncam, 3, 3]` (pixel units, OpenCV: pixel centres at
    integer coordinates), `cam_to_ego [B, Ncam, 4, 4]` (camera frame x right, y down, z forward),
    `lidar_to_ego [B, 4, 4]`. Returns `grid [B, Ncam, Q, Zp, 2]` in `grid_sample` coordinates
    (`align_corners=False`) and `visible [B, Ncam, Q, Zp]` bool (in front of the camera, inside the image).
    """
    h, w = image_hw
    lidar_to_cam = torch.linalg.inv(cam_to_ego) @ lidar_to_ego[:, None]  # [B, Ncam, 4, 4]
    P = intrinsics @ lidar_to_cam[..., :3, :]  # [B, Ncam, 3, 4]
    ph = torch.cat([points, torch.ones_like(points[..., :1])], -1)  # [Q, Zp, 4]
    uvz = torch.einsum("bnij,qzj->bnqzi", P, ph)
    z = uvz[..., 2]
    uv = uvz[..., :2] / z.clamp_min(1e-3)[..., None]
    gx = (uv[..., 0] + 0.5) / w * 2 - 1
    gy = (uv[..., 1] + 0.5) / h * 2 - 1
    visible = (z > 0.1) & (gx > -1) & (gx < 1) & (gy > -1) & (gy < 1)
    return torch.stack([gx, gy], -1), visible


class SpatialCrossAttention(nn.Module):
    """BEV queries sample every camera's features at their projected pillar points (+ learned
    offsets), softmax-weighted over the pillar points; cameras are averaged over those that see
    the pillar (BEVFormer)."""

    def __init__(self, dim: int, heads: int, pillar: int, points: int):
        super().__init__()
        self.dim, self.heads, self.pillar, self.points = dim, heads, pillar, points
        self.offsets = nn.Linear(dim, heads * pillar * points * 2)
        self.weights = nn.Linear(dim, heads * pillar * points)
        self.value = nn.Conv2d(dim, dim, 1)
        self.out = nn.Linear(dim, dim)
        nn.init.zeros_(self.offsets.weight)
        nn.init.zeros_(self.offsets.bias)  # start exactly at the projected points
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)

    def forward(self, query: torch.Tensor, feats: torch.Tensor, grid: torch.Tensor, visible: torch.Tensor):
        """`query [B, Q, C]`, `feats [B, Ncam, C, h, w]`, `grid [B, Ncam, Q, Zp, 2]`,
        `visible [B, Ncam, Q, Zp]` -> `[B, Q, C]`.

        The cameras are the maps of one multi-map deformable sampling: point (camera, pillar
        point) weighs softmax(pillar point) * visible / (cameras that see the pillar). A pillar is
        seen by ~1-2 of 6 cameras; the fused kernel skips the zero weights of the others, which is
        what BEVFormer's per-camera gather of visible queries buys, without the gather."""
        B, Q, C = query.shape
        Ncam, h, w = feats.shape[1], feats.shape[-2], feats.shape[-1]
        M, Zp, P, Dh = self.heads, self.pillar, self.points, C // self.heads
        v = self.value(feats.flatten(0, 1)).view(B, Ncam, C, h * w)
        value = v.permute(0, 1, 3, 2).reshape(B, Ncam * h * w, M, Dh)  # cameras stacked, channels last
        off = self.offsets(query).view(B, Q, M, 1, Zp * P, 2)  # in feature cells, shared by the cameras
        wgt = point_softmax(self.weights(query), B, Q, M, Zp * P).view(B, Q, M, 1, Zp * P)
        count = visible.any(-1).sum(1).clamp_min(1)  # [B, Q] cameras that see the pillar
        vis = visible.permute(0, 2, 1, 3).float() / count[:, :, None, None]  # [B, Q, Ncam, Zp]; 0: not seen
        out = deform_sample(value, [(h, w)] * Ncam, grid.permute(0, 2, 1, 3, 4), off, wgt, vis)
        return self.out(out.reshape(B, Q, C))


class EncoderLayer(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        C = cfg.embed_dim
        self.tsa = DeformableAttention(C, cfg.num_heads, maps=2, points=cfg.tsa_points)
        self.sca = SpatialCrossAttention(C, cfg.num_heads, cfg.pillar_points, cfg.sca_points)
        self.ffn = FFN(C, cfg.ffn_ratio)
        self.n1, self.n2, self.n3 = nn.LayerNorm(C), nn.LayerNorm(C), nn.LayerNorm(C)

    def forward(self, q, pos, prev_map, prev_ref, self_ref, feats, grid, visible, S):
        """`q, pos [B, Q, C]`; `prev_map [B, Q, C]` tokens of the previous BEV (or q itself for the first frame)."""
        q = add_layer_norm(q, self.tsa(q + pos, [prev_map, q], [prev_ref, self_ref], [(S, S), (S, S)]), self.n1)
        q = add_layer_norm(q, self.sca(q + pos, feats, grid, visible), self.n2)
        return add_layer_norm(q, self.ffn(q), self.n3)


class HistoryEncoder(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        C, S = cfg.embed_dim, cfg.grid.bev_size
        self.queries = nn.Parameter(torch.randn(S * S, C) * 0.02)
        self.pos = BEVPositionalEmbedding(S, C)
        self.layers = nn.ModuleList(EncoderLayer(cfg) for _ in range(cfg.encoder_layers))
        self.render = LatentRendering(C, cfg.render_groups, S)
        # "between": the encoder output of each frame (also the next frame's previous BEV) is not
        # rendered; ViDAR.encode renders only the last frame's output, as the paper draws it.
        self.render_after = cfg.render_after_layer if cfg.render_placement == "encoder" else None
        self.register_buffer("centres", bev_cell_centres(cfg.grid), persistent=False)
        self.register_buffer("pillars", pillar_points(cfg), persistent=False)

    def forward(self, feats: torch.Tensor, intrinsics, cam_to_ego, lidar_to_ego, image_hw, prev_bev=None,
                action=None) -> torch.Tensor:
        """One frame. `feats [B, Ncam, C, h, w]`; `prev_bev [B, C, S, S]` of the previous frame and
        `action [B, 3]` the ego-motion from it to this frame (both None for the first frame).
        Returns the BEV `[B, C, S, S]`."""
        B = feats.shape[0]
        S, C = self.cfg.grid.bev_size, self.cfg.embed_dim
        q = self.queries[None].expand(B, -1, -1)
        pos = self.pos()[None]
        self_ref = metric_to_bev_grid(self.centres, self.cfg.grid)[None].expand(B, -1, -1)
        if prev_bev is None:
            prev_ref = self_ref
        else:
            prev_ref = warp_reference_points(self.centres, action, lidar_to_ego, self.cfg.grid)
        prev_tokens = None if prev_bev is None else prev_bev.flatten(2).transpose(1, 2)  # [B, Q, C] view
        grid, visible = project_to_cameras(self.pillars, intrinsics, cam_to_ego, lidar_to_ego, image_hw)
        for i, layer in enumerate(self.layers):
            # Without a previous frame BEVFormer attends to the queries themselves.
            prev_map = prev_tokens if prev_bev is not None else q
            q = layer(q, pos, prev_map, prev_ref, self_ref, feats, grid, visible, S)
            if i + 1 == self.render_after:
                q = self.render(q.transpose(1, 2).reshape(B, C, S, S)).flatten(2).transpose(1, 2)
        return q.transpose(1, 2).reshape(B, C, S, S)


class MotionFeatures(nn.Module):
    """What moved between the last two frames, for the decoder: `bev + f([bev, prev])`, `bev, prev [B, C, H, W]`
    (prev: the previous frame's BEV warped into this frame; zeros for a one-frame history).

    f is depthwise-separable (1x1 mix of the two maps, a 7x7 depthwise conv: a car moves up to ~3 cells in 0.5 s,
    a 1x1 projection) with its last layer zero-initialised, so a trained model fine-tuned with it starts unchanged.
    """

    def __init__(self, dim: int, kernel: int = 7):
        super().__init__()
        self.mix = nn.Conv2d(2 * dim, dim, 1)
        self.spread = nn.Conv2d(dim, dim, kernel, padding=kernel // 2, groups=dim)
        self.out = nn.Conv2d(dim, dim, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, bev: torch.Tensor, prev: torch.Tensor) -> torch.Tensor:
        h = torch.nn.functional.gelu(self.spread(torch.nn.functional.gelu(self.mix(torch.cat([bev, prev], 1)))))
        return bev + self.out(h)

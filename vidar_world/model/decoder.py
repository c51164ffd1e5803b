"""Future Decoder: `F_t = Dec(F_{t-1}, action_t)`, one 0.5 s step, autoregressive.

Queries are learned BEV embeddings + positional embedding + an MLP embedding of the
action (paper Sec. 3.3). Each layer (post-norm):
  q = LN(q + DeformableSelfAttention(q, q))
  q = LN(q + TemporalCrossAttention(q, F_{t-1}) at reference points warped by the action)
  q = LN(q + FFN(q))
The last layer's output is the next BEV state, in frame t's LiDAR coordinates.
"""
from __future__ import annotations

import torch
from torch import nn

from vidar_world.geometry import EGO_MOTION_HIGH
from vidar_world.model.attention import (FFN, BEVPositionalEmbedding, DeformableAttention, bev_cell_centres,
                                         metric_to_bev_grid, resample_bev, warp_reference_points)
from vidar_world.model.config import ModelConfig
from vidar_world.model.fused import add_layer_norm


class ActionEmbedding(nn.Module):
    """`(dx, dy, dyaw) [B, 3]` -> `[B, C]`. Inputs scaled by the kinematic bounds so each is O(1)."""

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("scale", torch.tensor(EGO_MOTION_HIGH, dtype=torch.float32), persistent=False)
        self.mlp = nn.Sequential(nn.Linear(3, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        return self.mlp(action / self.scale)


class DecoderLayer(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        C = cfg.embed_dim
        self.self_attn = DeformableAttention(C, cfg.num_heads, maps=1, points=cfg.decoder_points)
        self.cross_attn = DeformableAttention(C, cfg.num_heads, maps=1, points=cfg.decoder_points)
        self.ffn = FFN(C, cfg.ffn_ratio)
        self.n1, self.n2, self.n3 = nn.LayerNorm(C), nn.LayerNorm(C), nn.LayerNorm(C)

    def forward(self, q, pos, prev, self_ref, warp_ref, S):
        """`q, pos [B, Q, C]`, `prev [B, Q, C]` tokens of F_{t-1} -> `[B, Q, C]`."""
        q = add_layer_norm(q, self.self_attn(q + pos, [q], [self_ref], [(S, S)]), self.n1)
        q = add_layer_norm(q, self.cross_attn(q + pos, [prev], [warp_ref], [(S, S)]), self.n2)
        return add_layer_norm(q, self.ffn(q), self.n3)


class FutureDecoder(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        C, S = cfg.embed_dim, cfg.grid.bev_size
        self.queries = nn.Parameter(torch.randn(S * S, C) * 0.02)
        self.pos = BEVPositionalEmbedding(S, C)
        self.action_embed = ActionEmbedding(C)
        self.layers = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.decoder_layers))
        self.register_buffer("centres", bev_cell_centres(cfg.grid), persistent=False)
        self.residual_norm = nn.LayerNorm(C) if cfg.decoder_residual else None

    def forward(self, prev: torch.Tensor, action: torch.Tensor, lidar_to_ego: torch.Tensor) -> torch.Tensor:
        """`prev [B, C, S, S]` BEV of frame t-1, `action [B, 3]` ego-motion t-1 -> t,
        `lidar_to_ego [B, 4, 4]` -> BEV of frame t `[B, C, S, S]`."""
        B, C, S, _ = prev.shape
        pos = self.pos()[None]
        q = self.queries[None] + self.action_embed(action)[:, None, :]  # [B, Q, C]
        self_ref = metric_to_bev_grid(self.centres, self.cfg.grid)[None].expand(B, -1, -1)
        warp_ref = warp_reference_points(self.centres, action, lidar_to_ego, self.cfg.grid)
        prev_tokens = prev.flatten(2).transpose(1, 2)  # [B, Q, C] view
        for layer in self.layers:
            q = layer(q, pos, prev_tokens, self_ref, warp_ref, S)
        if self.residual_norm is not None:
            # The previous state moved by the ego-motion carries on (what makes the LiDAR copy strong
            # on a mostly static street); the decoder learns what changes. Normalised so that the
            # state's scale does not grow along a rollout.
            q = add_layer_norm(q, resample_bev(prev, warp_ref).flatten(2).transpose(1, 2), self.residual_norm)
        return q.transpose(1, 2).reshape(B, C, S, S)

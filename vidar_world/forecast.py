"""Paper-protocol forecasts: roll a model out on a batch and read it out along the true future rays.

`forecast_batch` is what `vidar-world evaluate` (paper-protocol tables) and training's
validation share; it sits below both so that neither imports the other.
"""
from __future__ import annotations

import dataclasses

import torch

from vidar_world.clip import Batch


def _directions(points: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """GT points `[..., N, 3]` -> unit ray directions; invalid rays get a harmless (1, 0, 0)."""
    norm = points.norm(dim=-1, keepdim=True)
    ok = valid[..., None] & (norm > 1e-6)
    fallback = torch.zeros_like(points)
    fallback[..., 0] = 1.0
    return torch.where(ok, points / norm.clamp_min(1e-6), fallback)


@torch.no_grad()
def dvr_read_out(logits: torch.Tensor, directions: torch.Tensor, grid, step: float = 1.0, chunk: int = 4096):
    """4D-Occ read-out of a DVR-trained volume: the expected depth along each ray (what its L1 loss trains).

    `logits [B, Z, H, W]`, `directions [B, N, 3]` -> `(points [B, N, 3], depth [B, N], valid [B, N])`;
    valid where the ray's opacity `1 - exp(-sum sigma)` exceeds 0.5. The argmax read-out of
    `ViDAR.read_out` suits ray-CE logits, not DVR densities, so the ablation is read out its own way.
    """
    from vidar_world.model.losses import dvr_expected_depth
    from vidar_world.raycast import ray_waypoints, trilinear, unit_directions

    B, N = directions.shape[:2]
    depth = torch.zeros(B, N)
    opacity = torch.zeros(B, N)
    for s in range(0, N, chunk):
        d = directions[:, s : s + chunk].float()
        wp, dep, inside = ray_waypoints(d, grid, step)
        R, M = wp.shape[1], wp.shape[2]
        lw = trilinear(logits, wp.reshape(B, R * M, 3), grid).view(B, R, M)
        depth[:, s : s + chunk] = dvr_expected_depth(lw, dep, inside, step)
        opacity[:, s : s + chunk] = 1 - torch.exp(-(torch.relu(lw) * inside * step).sum(-1))
    points = unit_directions(directions.float()) * depth[..., None]
    return points, depth, opacity > 0.5


@torch.no_grad()
def forecast_batch(model, batch: Batch, actions: torch.Tensor, gt_points: torch.Tensor, gt_valid: torch.Tensor) -> dict:
    """Encode the history, roll the decoder under `actions [B, F, 3]`, read out along the GT rays.

    `gt_points [B, F, N, 3]`, `gt_valid [B, F, N]` give the rays (and nothing else).
    DVR-trained models (`config.loss == "dvr"`) are read out by expected depth (`dvr_read_out`).
    Returns `points`: list over B of list over F of `[M, 3]` numpy clouds (rays with a
    valid GT and a valid prediction), `depth [B, F, N]`, `valid [B, F, N]` (prediction hit).
    """
    # collate's permute leaves images channels-last in memory; the encoder's views need them contiguous (B=1)
    batch = dataclasses.replace(batch, images=batch.images.contiguous())
    state = model.encode_batch(batch)
    B, F = actions.shape[:2]
    depths, valids, clouds = [], [], [[None] * F for _ in range(B)]
    for t in range(F):
        state = model.step(state, actions[:, t])
        logits = model.occupancy(state)
        dirs = _directions(gt_points[:, t], gt_valid[:, t])
        if getattr(model.config, "loss", "ray_ce") == "dvr":
            pts, depth, valid = dvr_read_out(logits, dirs, model.config.grid, model.config.ray_step)
        else:
            pts, depth, valid = model.read_out(logits, dirs, step=t + 1)
        keep = valid & gt_valid[:, t]
        for i in range(B):
            clouds[i][t] = pts[i][keep[i]].float().cpu().numpy()
        depths.append(depth.float().cpu())
        valids.append(keep.cpu())
    return {"points": clouds, "depth": torch.stack(depths, 1), "valid": torch.stack(valids, 1)}

"""Rays through the forecast volume: waypoints, trilinear reads of `[B, Z, H, W]`, argmax read-out.

Rays start at the LiDAR (the origin of the current frame's LiDAR coordinates, where the
volume lives). Waypoints are spaced 1 voxel apart *in voxel units* (`step` voxels): the
ray is stepped in coordinates scaled by the voxel size (cell_xy, cell_xy, cell_z), so a
flat ray advances ~one BEV cell per waypoint and a steep one ~one height bin. With the
default grid (1.6 m x 1.6 m x 0.5 m voxels, 64 x 64 x 16) every ray has M = 47 waypoints,
`lambda_j = (j + 1) * step / |d / voxel|` metres, j = 0..M-1; waypoints outside the volume
are flagged (`inside = False`).
"""
from __future__ import annotations

import hashlib
import math
import warnings
from collections import OrderedDict

import torch
import torch.nn.functional as F

from vidar_world.geometry import ForecastGrid


def _voxel(grid: ForecastGrid, like: torch.Tensor) -> torch.Tensor:
    return torch.tensor([grid.cell_xy, grid.cell_xy, grid.cell_z], dtype=like.dtype, device=like.device)


def num_waypoints(grid: ForecastGrid, step: float = 1.0) -> int:
    """Waypoints per ray: enough to reach the farthest corner of the volume from the origin."""
    ext = []
    for lo, hi, v in ((-grid.xy_range, grid.xy_range, grid.cell_xy),) * 2 + ((grid.z_min, grid.z_max, grid.cell_z),):
        ext.append(max(abs(lo), abs(hi)) / v)
    return int(math.ceil(math.sqrt(sum(e * e for e in ext)) / step))


def unit_directions(directions: torch.Tensor) -> torch.Tensor:
    n = directions.norm(dim=-1, keepdim=True)
    if not torch.isfinite(directions).all() or (n <= 1e-9).any():
        raise ValueError("ray directions must be finite and non-zero")
    return directions / n


def ray_waypoints(directions: torch.Tensor, grid: ForecastGrid, step: float = 1.0):
    """Waypoints of rays from the origin.

    `directions [..., 3]` (normalised here) -> `points [..., M, 3]`, `depth [..., M]` (metres from
    the origin), `inside [..., M]` bool (in the volume, half-open upper bound like `ForecastGrid.contains`).
    """
    d = unit_directions(directions)
    M = num_waypoints(grid, step)
    per_voxel = (d / _voxel(grid, d)).norm(dim=-1, keepdim=True)  # voxels per metre along the ray
    j = torch.arange(1, M + 1, dtype=d.dtype, device=d.device)
    depth = j * step / per_voxel  # [..., M]
    points = depth[..., None] * d[..., None, :]
    lo = torch.tensor(grid.lower, dtype=d.dtype, device=d.device)
    hi = torch.tensor(grid.upper, dtype=d.dtype, device=d.device)
    inside = ((points >= lo) & (points < hi)).all(-1)
    return points, depth, inside


def volume_grid_coords(points: torch.Tensor, grid: ForecastGrid) -> torch.Tensor:
    """Metric `[..., 3]` -> `grid_sample` coords `[..., 3]` (gx, gy, gz) of a `[B, 1, Z, H, W]`
    volume: gx <-> W <-> y, gy <-> H <-> x, gz <-> Z <-> z, `align_corners=False` (cell centres)."""
    gz = (points[..., 2] - grid.z_min) / (grid.z_max - grid.z_min) * 2 - 1
    return torch.stack([points[..., 1] / grid.xy_range, points[..., 0] / grid.xy_range, gz], -1)


def trilinear(volume: torch.Tensor, points: torch.Tensor, grid: ForecastGrid) -> torch.Tensor:
    """Trilinear reads of `volume [B, Z, H, W]` at metric `points [B, P, 3]` -> `[B, P]`.

    Values live at voxel centres; between the outermost centres and the volume faces the
    border value is used (`padding_mode="border"`); callers mask points outside the volume."""
    B, P = points.shape[:2]
    g = volume_grid_coords(points, grid).to(volume.dtype).view(B, 1, 1, P, 3)
    out = F.grid_sample(volume[:, None], g, mode="bilinear", padding_mode="border", align_corners=False)
    return out.view(B, P)


def trilinear_matrix(points: torch.Tensor, grid: ForecastGrid) -> torch.Tensor:
    """`trilinear` as a sparse CSR matrix: `[P, Z*H*W]` with 8 entries per row, so that reads of a
    flattened volume `[Z*H*W, B]` are one sparse product (same border clamp as `trilinear`)."""
    S, Zb = grid.bev_size, grid.z_bins
    u = ((points[:, 0].double() + grid.xy_range) / grid.cell_xy - 0.5).clamp(0, S - 1)  # row (x)
    v = ((points[:, 1].double() + grid.xy_range) / grid.cell_xy - 0.5).clamp(0, S - 1)  # col (y)
    w = ((points[:, 2].double() - grid.z_min) / grid.cell_z - 0.5).clamp(0, Zb - 1)  # bin (z)
    i0, j0, k0 = u.floor(), v.floor(), w.floor()
    fu, fv, fw = u - i0, v - j0, w - k0
    rows, cols, vals = [], [], []
    r = torch.arange(points.shape[0])
    for di in (0, 1):
        for dj in (0, 1):
            for dk in (0, 1):
                i = (i0 + di).clamp(max=S - 1).long()
                j = (j0 + dj).clamp(max=S - 1).long()
                k = (k0 + dk).clamp(max=Zb - 1).long()
                wt = (fu if di else 1 - fu) * (fv if dj else 1 - fv) * (fw if dk else 1 - fw)
                rows.append(r)
                cols.append((k * S + i) * S + j)
                vals.append(wt)
    A = torch.sparse_coo_tensor(torch.stack([torch.cat(rows), torch.cat(cols)]), torch.cat(vals).float(),
                                (points.shape[0], Zb * S * S), check_invariants=False).coalesce()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "sparse CSR support is in beta"
        return A.to_sparse_csr()


_PLANS: "OrderedDict[tuple, list]" = OrderedDict()
PLAN_RAYS = 2048  # rays per cached block: [2048 * M, B] reads at a time


def _readout_plan(directions: torch.Tensor, grid: ForecastGrid, step: float):
    """Cached per fixed ray set (the env's LiDAR rig): blocks of (sparse reads, depth, inside, last)."""
    d = unit_directions(directions.detach().to("cpu", torch.float32))
    key = (hashlib.sha1(d.numpy().tobytes()).hexdigest(), tuple(d.shape), grid, float(step))
    if key in _PLANS:
        _PLANS.move_to_end(key)
        return d, _PLANS[key]
    blocks = []
    for s in range(0, d.shape[0], PLAN_RAYS):
        wp, depth, inside = ray_waypoints(d[s:s + PLAN_RAYS], grid, step)
        blocks.append((s, trilinear_matrix(wp.reshape(-1, 3), grid), depth, inside,
                       inside.long().cumsum(-1).argmax(-1)))
    _PLANS[key] = blocks
    while len(_PLANS) > 4:
        _PLANS.popitem(last=False)
    return d, blocks


def soft_offset(lw: torch.Tensor, idx: torch.Tensor, window: int) -> torch.Tensor:
    """Sub-waypoint refinement of an argmax: `sum_k softmax(lw[i+k]) k` over the finite
    (in-volume) waypoints within `window` of the argmax `idx`. `lw [..., M]` (-inf outside the
    volume), `idx [...]` -> offsets `[...]` in waypoints (0 for window 0)."""
    if window <= 0:
        return torch.zeros(idx.shape, dtype=lw.dtype, device=lw.device)
    M = lw.shape[-1]
    k = torch.arange(-window, window + 1, device=lw.device)
    j = idx[..., None] + k  # [..., 2w+1]
    ok = (j >= 0) & (j < M)
    v = lw.gather(-1, j.clamp(0, M - 1)).masked_fill(~ok, float("-inf"))
    best = lw.gather(-1, idx[..., None])
    e = torch.exp(v - best).nan_to_num(0.0)  # rays with no finite waypoint: all 0
    return (e * k.to(lw.dtype)).sum(-1) / e.sum(-1).clamp_min(1e-12)


def refined_depth(depth: torch.Tensor, idx: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Depth at waypoint `idx + offset`: waypoints are evenly spaced along each ray, so the depth
    is linear in the index. `depth [..., M]` (per-ray waypoint depths), `idx, offset [...]`."""
    d = depth.expand(*idx.shape, depth.shape[-1]) if depth.dim() < idx.dim() + 1 else depth
    spacing = d[..., 1] - d[..., 0] if d.shape[-1] > 1 else torch.zeros_like(d[..., 0])
    return d.gather(-1, idx[..., None])[..., 0] + offset * spacing


def _read_out_shared(logits, directions, grid, step, min_logit, window=0):
    """Shared directions `[N, 3]`: all batch elements read the same waypoints, so the reads are one
    sparse product per block of rays with the batch as columns (~7x faster than grid_sample here)."""
    B = logits.shape[0]
    d, blocks = _readout_plan(directions, grid, step)
    vol = logits.detach().float().reshape(B, -1).T.contiguous().cpu()  # [Z*H*W, B]
    pts, dep, val = [], [], []
    for s, A, depth, inside, last in blocks:
        n, M = depth.shape
        lw = (A @ vol).view(n, M, B).permute(2, 0, 1)  # [B, n, M]
        lw = lw.masked_fill(~inside, float("-inf"))
        best, idx = lw.max(-1)
        ok = (idx != last) & torch.isfinite(best)
        if min_logit is not None:
            ok &= best >= min_logit
        dd = refined_depth(depth[None].expand(B, -1, -1), idx, soft_offset(lw, idx, window))
        pts.append(dd[..., None] * d[None, s:s + n])
        dep.append(dd)
        val.append(ok)
    dev = logits.device
    return torch.cat(pts, 1).to(dev, logits.dtype), torch.cat(dep, 1).to(dev, logits.dtype), torch.cat(val, 1).to(dev)


def read_out(logits: torch.Tensor, directions: torch.Tensor, grid: ForecastGrid, step: float = 1.0,
             min_logit: float | None = None, chunk: int = 65536, window: int = 0):
    """Argmax read-out of a logits volume along rays from the LiDAR at the origin.

    `logits [B, Z, H, W]`, `directions [B, N, 3]` or `[N, 3]` (shared by the batch).
    Returns `points [B, N, 3]`, `depth [B, N]` (metres), `valid [B, N]` bool.

    The depth is that of the in-volume waypoint with the largest logit. Validity rule: a
    ray is invalid when (a) its argmax is its last in-volume waypoint (the ray leaves the
    volume without a peak before the border: no surface inside) or (b) `min_logit` is
    given and the peak logit is below it. Invalid rays keep their point (for plotting)
    but should be ignored. Rays are processed `chunk` at a time, so memory stays at
    about `chunk * M` floats (M waypoints, 47 for the default grid): `chunk` counts
    (batch x ray) pairs, so a batch of B reads `max(1, chunk // B)` rays at a time.
    Directions `[N, 3]` shared by the batch (the env's fixed rig) take a faster path: their
    waypoints' trilinear weights are built once as sparse matrices (cached for the last 4
    ray sets) and every call is a sparse product, in blocks of `PLAN_RAYS` rays.
    `window > 0` refines the depth by a soft-argmax over the waypoints within `window` of the
    argmax (`soft_offset`): the hard argmax quantises depth to the waypoint spacing (1.6 m on
    the default grid).
    """
    if logits.dim() != 4 or logits.shape[1] != grid.z_bins or logits.shape[2] != grid.bev_size or logits.shape[3] != grid.bev_size:
        raise ValueError(f"read_out: logits must be [B, {grid.z_bins}, {grid.bev_size}, {grid.bev_size}], got {tuple(logits.shape)}")
    B = logits.shape[0]
    if directions.dim() == 2 and directions.shape[-1] == 3 and logits.device.type == "cpu":
        return _read_out_shared(logits, directions, grid, step, min_logit, window)
    if directions.dim() == 2:
        directions = directions[None].expand(B, -1, -1)
    if directions.dim() != 3 or directions.shape[0] != B or directions.shape[-1] != 3:
        raise ValueError(f"read_out: directions must be [N, 3] or [B={B}, N, 3], got {tuple(directions.shape)}")
    directions = directions.to(logits.dtype)
    pts, dep, val = [], [], []
    rays = max(1, chunk // B)
    with torch.no_grad():
        for s in range(0, directions.shape[1], rays):
            d = unit_directions(directions[:, s:s + rays])
            n = d.shape[1]
            wp, depth, inside = ray_waypoints(d, grid, step)  # [B, n, M, 3], [B, n, M], [B, n, M]
            M = wp.shape[2]
            lw = trilinear(logits, wp.reshape(B, n * M, 3), grid).view(B, n, M)
            lw = lw.masked_fill(~inside, float("-inf"))
            best, idx = lw.max(-1)
            last = (inside.long().cumsum(-1).argmax(-1))  # index of the last in-volume waypoint
            ok = (idx != last) & torch.isfinite(best)
            if min_logit is not None:
                ok &= best >= min_logit
            dd = refined_depth(depth, idx, soft_offset(lw, idx, window))
            pts.append(dd[..., None] * d)
            dep.append(dd)
            val.append(ok)
    return torch.cat(pts, 1), torch.cat(dep, 1), torch.cat(val, 1)

"""Losses on the logits volume `[B, Z, H, W]`: ray-wise cross-entropy (ViDAR) and the
differentiable ray-casting L1 depth loss (4D-Occ, the paper's ablation).

Both cast, for every ground-truth point g, the ray from the sensor (origin) through g,
with waypoints x_j at 1-voxel steps through the whole volume (beyond the hit too; see
`vidar_world.raycast`). Rays whose GT point lies outside the volume are dropped.
"""
from __future__ import annotations

import torch

from vidar_world.geometry import OBSTACLE_BAND, ForecastGrid
from vidar_world.model.fused import full_precision
from vidar_world.raycast import ray_waypoints, trilinear


def sample_gt_rays(points: torch.Tensor, valid: torch.Tensor, grid: ForecastGrid, num: int,
                   generator: torch.Generator | None = None, sampling: str = "uniform", voxel: float = 1.0,
                   outside: bool = False):
    """Subsample up to `num` usable GT points per batch element.

    `points [B, N, 3]` (own LiDAR frame), `valid [B, N]` -> `(rays [B, R, 3], mask [B, R], inside [B, R])`,
    R = min(num, max usable count). Usable: valid, not at the sensor, and inside the volume
    (or anywhere with `outside=True`; `inside` says which). `sampling="voxel"` first keeps one
    random point per `voxel`-metre cube, so that the ground (most raw points of a sweep) does not
    outweigh cars, poles and far facades; `sampling="mixed"` draws the first `num // 2` rays from
    the raw points (the sensor's density on near obstacles), then one point per cube that half
    does not already hold, so no ray repeats. The draw uses `generator` (torch's default when None).
    """
    device = points.device
    points, valid = points.detach().cpu(), valid.cpu()  # index bookkeeping on CPU (the draw uses a CPU generator)
    B = points.shape[0]
    lo = torch.tensor(grid.lower, dtype=points.dtype)
    hi = torch.tensor(grid.upper, dtype=points.dtype)
    in_vol = ((points >= lo) & (points < hi)).all(-1)
    usable = valid & (points.norm(dim=-1) > 1e-3) & (in_vol | outside) & torch.isfinite(points).all(-1)
    picks = []
    for b in range(B):
        idx = torch.nonzero(usable[b], as_tuple=False)[:, 0]
        idx = idx[torch.randperm(idx.numel(), generator=generator)]
        if sampling in ("voxel", "mixed") and idx.numel():
            inv = cube_ids(torch.floor(points[b, idx] / voxel).long())
            first = torch.full((int(inv.max()) + 1,), idx.numel(), dtype=torch.long)
            first.scatter_reduce_(0, inv, torch.arange(idx.numel()), reduce="amin")  # first point (in random order) per cube
            keep = first.sort().values  # positions in idx, one per cube
            if sampling == "mixed":  # half at the sensor's density, then one per cube that half does not hold
                raw = torch.arange(min(num // 2, idx.numel()))
                held = torch.zeros(first.numel(), dtype=torch.bool)
                held[inv[raw]] = True
                keep = torch.cat([raw, keep[~held[inv[keep]]]])
            idx = idx[keep]
        picks.append(idx[:num])
    R = max([p.numel() for p in picks] + [1])
    rays = torch.zeros(B, R, 3, dtype=points.dtype)
    mask = torch.zeros(B, R, dtype=torch.bool)
    inside = torch.ones(B, R, dtype=torch.bool)
    for b, p in enumerate(picks):
        rays[b, : p.numel()] = points[b, p]
        mask[b, : p.numel()] = True
        inside[b, : p.numel()] = in_vol[b, p]
    return rays.to(device), mask.to(device), inside.to(device)


def cube_ids(key: torch.Tensor) -> torch.Tensor:
    """`key [N, 3]` integer cube coordinates -> `[N]` the index of each row's cube among the distinct rows, in
    lexicographic order: `torch.unique(key, dim=0, return_inverse=True)[1]`. The rows are first packed into one
    int64 each (offsets from the minimum, row-major), since `unique(dim=0)` on the CPU compares rows one pair at a
    time (a sixth of a training step of the voxel recipe, by torch.profiler)."""
    if key.numel() == 0:
        return torch.zeros(0, dtype=torch.long, device=key.device)
    lo, hi = key.min(0).values, key.max(0).values
    size = [int(h) - int(l) + 1 for l, h in zip(lo.tolist(), hi.tolist())]  # Python ints: no overflow here
    if size[0] * size[1] * size[2] >= 2**62:  # would not fit one int64 (cubes far smaller than the sweep's span)
        return torch.unique(key, dim=0, return_inverse=True)[1]
    rel = key - lo
    packed = (rel[:, 0] * size[1] + rel[:, 1]) * size[2] + rel[:, 2]
    return torch.unique(packed, return_inverse=True)[1]


def _ray_reads(logits: torch.Tensor, rays: torch.Tensor, grid: ForecastGrid, step: float):
    B, R = rays.shape[:2]
    wp, depth, inside = ray_waypoints(rays, grid, step)  # [B, R, M, 3], [B, R, M], [B, R, M]
    M = wp.shape[2]
    lw = trilinear(logits, wp.reshape(B, R * M, 3), grid).view(B, R, M)
    return lw, depth, inside


def ray_ce_loss(logits: torch.Tensor, rays: torch.Tensor, mask: torch.Tensor, grid: ForecastGrid,
                step: float = 1.0, null: torch.Tensor | None = None, inside: torch.Tensor | None = None) -> torch.Tensor:
    """ViDAR ray-wise cross-entropy (paper Eq. loss), mean over the rays with `mask`.

    For ray i with GT point g and waypoints x_j:
    `-log( exp(P(g)) / (sum_j exp(P(x_j)) + exp(P(g))) )`, P = trilinear read of `logits [B, Z, H, W]`;
    waypoints outside the volume count as -inf. `rays [B, R, 3]`, `mask [B, R]` -> scalar.
    With a `null` logit (a scalar: "no return inside the volume") it joins every ray's
    softmax as one more class, and rays whose GT point lies outside the volume (`inside [B, R]`
    False) take it as their target: `-log( exp(null) / (sum_j exp(P(x_j)) + exp(null)) )`.
    """
    logits = full_precision(logits)  # the log-sum-exp and the loss in float32 (also under autocast)
    safe = torch.where(mask[..., None], rays, torch.ones_like(rays))  # padded rays: any valid direction
    lw, _, wp_inside = _ray_reads(logits, safe, grid, step)
    lg = trilinear(logits, safe, grid)  # [B, R]
    lw = lw.masked_fill(~wp_inside, float("-inf"))
    if null is None:
        if inside is not None and not bool(inside[mask].all()):
            raise ValueError("ray_ce_loss: rays outside the volume need a null logit")
        lse = torch.logsumexp(torch.cat([lg[..., None], lw], -1), -1)
        per_ray = lse - lg
    else:
        inside = torch.ones_like(mask) if inside is None else inside
        nl = full_precision(null).reshape(1, 1, 1).expand(*lg.shape, 1)
        target = torch.where(inside, lg, nl[..., 0])
        lg_in = lg.masked_fill(~inside, float("-inf"))  # an outside point is no class of its own
        lse = torch.logsumexp(torch.cat([lg_in[..., None], lw, nl], -1), -1)
        per_ray = lse - target
    m = mask.to(per_ray.dtype)
    return (per_ray * m).sum() / m.sum().clamp_min(1.0)


def dvr_expected_depth(logits_w: torch.Tensor, depth: torch.Tensor, inside: torch.Tensor,
                       step: float = 1.0) -> torch.Tensor:
    """Differentiable ray casting (4D-Occ): sigma = relu(logit) at each waypoint,
    alpha_j = 1 - exp(-sigma_j * step) (step in voxel units), weights
    w_j = alpha_j * prod_{k<j} (1 - alpha_k), expected depth sum_j w_j lambda_j
    (paper Eq. distance expectation; no remainder term). `[..., M]` -> `[...]`."""
    sigma = torch.relu(logits_w) * inside
    tau = sigma * step
    excl = torch.cumsum(tau, -1) - tau  # optical depth strictly before j
    w = torch.exp(-excl) * (1 - torch.exp(-tau))
    return (w * depth).sum(-1)


def dvr_loss(logits: torch.Tensor, rays: torch.Tensor, mask: torch.Tensor, grid: ForecastGrid,
             step: float = 1.0, null=None, inside=None) -> torch.Tensor:
    """L1 between the DVR expected depth and the GT depth |g|, mean over masked rays."""
    logits = full_precision(logits)  # transmittance products and the loss in float32 (also under autocast)
    safe = torch.where(mask[..., None], rays, torch.ones_like(rays))
    lw, depth, inside = _ray_reads(logits, safe, grid, step)
    pred = dvr_expected_depth(lw, depth, inside, step)
    err = (pred - safe.norm(dim=-1)).abs()
    m = mask.to(err.dtype)
    return (err * m).sum() / m.sum().clamp_min(1.0)


def seen_obstacle_map(points: torch.Tensor, valid: torch.Tensor, lidar_to_ego: torch.Tensor, grid: ForecastGrid,
                      band=OBSTACLE_BAND, max_range: float = 20.0, azimuth_bins: int = 360):
    """What a true sweep says about the obstacle band of each BEV column within `max_range` m of the LiDAR.

    `points [B, N, 3]` (own LiDAR frame, whose axes are the ego's), `valid [B, N]`, `lidar_to_ego [B, 4, 4]`
    -> `(target [B, H, W] float32, labeled [B, H, W] bool)`. A column is 1 where a return lies in it with
    ego-frame height in `band` (metres above the ground); 0 where it was seen free: its centre lies more than
    one cell short of the nearest band return of its azimuth bin (and of the farthest return of any height
    there), so that bin's rays crossed it. Columns behind the first band return (occluded, or inside it) and
    beyond `max_range` are left out: the sweep says nothing about them.
    """
    C, cell = grid.bev_size, grid.cell_xy
    c = -grid.xy_range + (torch.arange(C, dtype=torch.float32) + 0.5) * cell
    cx, cy = torch.meshgrid(c, c, indexing="ij")
    rc = torch.hypot(cx, cy).reshape(-1)
    to_bin = lambda x, y: ((torch.atan2(y, x) + torch.pi) / (2 * torch.pi) * azimuth_bins).long().clamp(0, azimuth_bins - 1)
    cbin = to_bin(cx, cy).reshape(-1)
    points, valid, L = points.detach().float().cpu(), valid.cpu(), lidar_to_ego.detach().float().cpu()
    B = points.shape[0]
    target = torch.zeros(B, C * C)
    labeled = torch.zeros(B, C * C, dtype=torch.bool)
    for b in range(B):
        p = points[b][valid[b]]
        r, a = torch.hypot(p[:, 0], p[:, 1]), to_bin(p[:, 0], p[:, 1])
        z = p[:, 2] + L[b, 2, 3]
        i = torch.floor((p[:, 0] + grid.xy_range) / cell).long()
        j = torch.floor((p[:, 1] + grid.xy_range) / cell).long()
        hit = (z >= band[0]) & (z <= band[1]) & (r > 1e-3)
        inside = hit & (i >= 0) & (i < C) & (j >= 0) & (j < C)
        occ = torch.zeros(C * C, dtype=torch.bool)
        occ[i[inside] * C + j[inside]] = True
        first = torch.full((azimuth_bins,), float("inf")).scatter_reduce(0, a[hit], r[hit], "amin")
        far = torch.zeros(azimuth_bins).scatter_reduce(0, a, r, "amax")
        free = (rc < torch.minimum(first, far)[cbin] - cell) & ~occ
        target[b] = occ.float()
        labeled[b] = (rc <= max_range) & (occ | free)
    dev = lidar_to_ego.device
    return target.view(B, C, C).to(dev), labeled.view(B, C, C).to(dev)


def band_bins(grid: ForecastGrid, lidar_to_ego: torch.Tensor, band=OBSTACLE_BAND) -> torch.Tensor:
    """`[B, Z]` bool: the height bins whose centre (ego frame, `lidar_to_ego [B, 4, 4]`) lies in `band`."""
    zc = grid.z_min + (torch.arange(grid.z_bins, device=lidar_to_ego.device) + 0.5) * grid.cell_z
    z = zc[None] + lidar_to_ego[:, 2, 3, None].float()
    bins = (z >= band[0]) & (z <= band[1])
    if not bool(bins.any(1).all()):
        raise ValueError(f"band_bins: no height bin of the grid (ego-frame centres {z[0].tolist()}) lies in the band {band}")
    return bins


def column_bce_loss(logits: torch.Tensor, target: torch.Tensor, labeled: torch.Tensor, bins: torch.Tensor,
                    offset: torch.Tensor | float = 0.0, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Binary cross-entropy of each column's score, `max over bins of logits - offset` (what the planners'
    map and the env's collision flag read), against `target [B, H, W]` on the `labeled [B, H, W]` columns.

    `logits [B, Z, H, W]`, `bins [B, Z]` bool, optional per-column `weight [B, H, W]` -> scalar (weighted mean
    over labeled columns; 0 when there are none).
    """
    logits = full_precision(logits)
    score = logits.masked_fill(~bins[:, :, None, None], float("-inf")).amax(1) - offset  # [B, H, W]
    per = torch.nn.functional.binary_cross_entropy_with_logits(score, target.to(score.dtype), reduction="none")
    w = labeled.to(per.dtype) if weight is None else torch.where(labeled, weight.to(per.dtype), torch.zeros_like(per))
    per = torch.where(labeled, per * w, torch.zeros_like(per))  # unlabelled columns count for nothing, NaN or not
    return per.sum() / w.sum().clamp_min(torch.finfo(per.dtype).tiny)  # no labelled column: 0 / tiny = 0


def within_one_column(mask: torch.Tensor) -> torch.Tensor:
    """`[B, H, W]` bool: the columns of `mask` and their 8 neighbours."""
    return torch.nn.functional.max_pool2d(mask.float()[:, None], 3, 1, 1)[:, 0] > 0


def changed_columns(target0: torch.Tensor, labeled0: torch.Tensor, target: torch.Tensor, labeled: torch.Tensor,
                    actions: torch.Tensor, lidar_to_ego: torch.Tensor, grid: ForecastGrid) -> torch.Tensor:
    """`[B, H, W]` bool: the columns of a future sweep whose obstacle-band state differs from the current sweep's.

    `target0, labeled0 [B, H, W]` (`seen_obstacle_map` of the current sweep, frame 0), `target, labeled [B, H, W]`
    (of the future sweep, frame t), `actions [B, t, 3]` the ego-motions from frame 0 to frame t. Each column
    centre of frame t is carried into frame 0 and looks up the nearest column there; a column changed where both
    sweeps saw it (labeled in both) and one saw an obstacle where the other saw no obstacle within one column.
    What is left is where moving cars arrived and the places they left (and a little noise at occlusion edges).
    """
    from vidar_world.model.attention import carry_bev

    maps = torch.stack([target0.float(), labeled0.float()], 1)  # [B, 2, H, W]
    old = carry_bev(maps, actions, lidar_to_ego, grid, mode="nearest")
    seen_both = labeled & (old[:, 1] > 0.5)
    now_occ, old_occ = target > 0.5, old[:, 0] > 0.5
    # One column of slack each way: a wall's edge falls into a neighbouring column after the ego has moved.
    return seen_both & ((now_occ & ~within_one_column(old_occ)) | (old_occ & ~within_one_column(now_occ)))

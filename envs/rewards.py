"""Pluggable rewards and terminations for the driving envs.

Signature
---------
After every step each env builds a `StepContext` and calls::

    reward, terms = reward_fn(ctx)        # float, dict[str, float]
    terminated    = termination_fn(ctx)   # bool

`terms` are copied into the step's ``info`` (one key per term, floats), so an
agent's logs show what the reward was made of. Both callables see the same
context in ``ViDAR-Imagine-v0`` (imagined cloud and occupancy) and in
``SynthTown-v0`` (ray-cast cloud, true collision, ``occupancy=None``), so one
function scores both. Pass them as ``gym.make(..., reward_fn=f, termination_fn=g)``.

Default: `ProgressReward` = forward progress ``dx / 10 m`` (in ``[-0.2, 1]`` per
step) minus ``collision_penalty`` when the ego collides; `CollisionTermination`
ends the episode on a collision. In imagination "collides" means the
*predicted* occupancy inside the ego footprint (`footprint_occupancy`) exceeds
``collision_threshold``; in SynthTown it is the ground truth `SynthTown.collides`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from vidar_world.geometry import EGO_MOTION_HIGH, ForecastGrid
from vidar_world.raycast import trilinear


@dataclass
class StepContext:
    """Everything a reward / termination function may look at, for one env after one step."""

    step: int  # steps taken in this episode after this one, 1 .. horizon
    horizon: int
    ego_motion: np.ndarray  # [3] physical (dx, dy, dyaw) applied in this step (after clipping)
    ego_pose: np.ndarray  # [4, 4] world-from-ego after the step (float64)
    points: np.ndarray  # [N, 3] float32 this step's cloud in the LiDAR frame
    valid: np.ndarray  # [N] bool
    collision: bool  # predicted (imagination) or true (SynthTown) collision of the ego footprint
    collision_prob: float  # max predicted occupancy probability in the footprint; 0/1 in SynthTown
    # [Z, H, W] logits in the LiDAR frame minus the model's null logit (`readout.occupancy_offset`: 0 reads "as
    # likely as no return", in the env and in `branch_rollout` alike); None in SynthTown
    occupancy: torch.Tensor | None
    grid: ForecastGrid
    lidar_to_ego: np.ndarray  # [4, 4]
    imagined: bool


RewardFn = Callable[[StepContext], "tuple[float, dict[str, float]]"]
TerminationFn = Callable[[StepContext], bool]


@dataclass
class ProgressReward:
    """Forward progress minus a collision penalty (the default reward)."""

    progress_scale: float = 1.0 / float(EGO_MOTION_HIGH[0])  # 1.0 for the largest forward step
    collision_penalty: float = 1.0

    def __call__(self, ctx: StepContext) -> tuple[float, dict[str, float]]:
        progress = float(ctx.ego_motion[0]) * self.progress_scale
        penalty = self.collision_penalty if ctx.collision else 0.0
        return progress - penalty, {"progress": progress, "collision_penalty": -penalty}


@dataclass
class CollisionTermination:
    """Terminate when the ego collides (predicted in imagination, true in SynthTown)."""

    def __call__(self, ctx: StepContext) -> bool:
        return bool(ctx.collision)


def never_terminate(ctx: StepContext) -> bool:
    """Episodes only end by truncation at the horizon."""
    return False


@dataclass(frozen=True)
class EgoFootprint:
    """The ego's box in its own frame (x forward from the rear axle, z up from the ground), metres.

    SynthTown's ego box (`world/ego.py`: 4.5 m x 1.9 m, centre 1.3 m ahead of
    the rear axle), so imagined and true collisions test the same box; `z_low`
    skips the ground and curbs so that only obstacles count.
    """

    x_min: float = -0.95
    x_max: float = 3.55
    half_width: float = 0.95
    z_low: float = 0.3
    z_high: float = 1.8


def footprint_indices(grid: ForecastGrid, lidar_to_ego: np.ndarray, fp: EgoFootprint = EgoFootprint()) -> np.ndarray:
    """Flat indices into a `[Z, H, W]` volume of the voxels the ego footprint overlaps.

    x/y: every BEV cell the footprint rectangle touches (sampled at 0.1 m);
    z: the height bins whose centre lies within `[z_low, z_high]` above the
    ground (at least the nearest one). The volume lives in the LiDAR frame, so
    the footprint is shifted by the mount (LiDAR axes are the ego's).
    """
    t = np.asarray(lidar_to_ego, dtype=np.float64)[:3, 3]
    xs = np.arange(fp.x_min, fp.x_max + 1e-9, 0.1) - t[0]
    ys = np.arange(-fp.half_width, fp.half_width + 1e-9, 0.1) - t[1]
    ii = np.unique(np.floor((xs + grid.xy_range) / grid.cell_xy).astype(int))
    jj = np.unique(np.floor((ys + grid.xy_range) / grid.cell_xy).astype(int))
    ii = ii[(ii >= 0) & (ii < grid.bev_size)]
    jj = jj[(jj >= 0) & (jj < grid.bev_size)]
    zc = grid.z_min + (np.arange(grid.z_bins) + 0.5) * grid.cell_z  # bin centres, LiDAR frame
    h = zc + t[2]  # height above the ground (ego z = 0)
    kk = np.where((h >= fp.z_low) & (h <= fp.z_high))[0]
    if kk.size == 0:
        kk = np.array([int(np.argmin(np.abs(h - 0.5 * (fp.z_low + fp.z_high))))])
    if ii.size == 0 or jj.size == 0:
        raise ValueError(f"footprint_indices: the ego footprint lies outside the forecast grid {grid}")
    k, i, j = np.meshgrid(kk, ii, jj, indexing="ij")
    return ((k * grid.bev_size + i) * grid.bev_size + j).ravel()


def footprint_occupancy(logits: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Max occupancy probability `sigmoid(logits)` over the footprint voxels: `[B, Z, H, W]` -> `[B]`."""
    flat = logits.reshape(logits.shape[0], -1)
    return torch.sigmoid(flat.index_select(1, index).amax(dim=1))


def box_points(lidar_to_ego: np.ndarray, fp: EgoFootprint = EgoFootprint(), spacing: float = 0.2) -> np.ndarray:
    """`[P, 3]` float32 LiDAR-frame points on a lattice over the ego box itself, for `box_occupancy`: both faces
    of each side included, so the step is the one nearest `spacing` metres that divides the side."""
    if not spacing > 0:
        raise ValueError(f"box_points: spacing must be positive, got {spacing}")
    t = np.asarray(lidar_to_ego, dtype=np.float64)[:3, 3]
    axes = [np.linspace(lo, hi, max(2, int(round((hi - lo) / spacing)) + 1)) - off
            for lo, hi, off in ((fp.x_min, fp.x_max, t[0]), (-fp.half_width, fp.half_width, t[1]), (fp.z_low, fp.z_high, t[2]))]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)


def box_occupancy(logits: torch.Tensor, points: torch.Tensor, grid: ForecastGrid) -> torch.Tensor:
    """Max occupancy probability read inside the ego box: `sigmoid(max_p trilinear(logits, p))` over
    `points [P, 3]` (`box_points`), `[B, Z, H, W]` -> `[B]`.

    The same trilinear reads between voxel centres as the rays' read-out, so an obstacle in a
    footprint cell but beyond the box's side weighs by how near its cell centre is, where
    `footprint_occupancy` counts every cell the box touches in full (1.6 m cells make that about
    6.4 x 3.2 m for the 4.5 x 1.9 m box). Measured against it in `examples/collision_agreement.py`.
    """
    B = logits.shape[0]
    p = points.to(device=logits.device, dtype=logits.dtype)[None].expand(B, -1, -1)
    return torch.sigmoid(trilinear(logits, p, grid).amax(dim=1))


def points_in_footprint(points: np.ndarray, valid: np.ndarray, lidar_to_ego: np.ndarray, fp: EgoFootprint = EgoFootprint()) -> np.ndarray:
    """`[B, N, 3]` LiDAR-frame points, `[B, N]` valid -> `[B]` int: returns inside the ego box."""
    t = np.asarray(lidar_to_ego, dtype=np.float64)[:3, 3]
    p = np.asarray(points, dtype=np.float64) + t  # LiDAR axes are the ego's
    inside = (
        (p[..., 0] >= fp.x_min) & (p[..., 0] <= fp.x_max) & (np.abs(p[..., 1]) <= fp.half_width)
        & (p[..., 2] >= fp.z_low) & (p[..., 2] <= fp.z_high)
    )
    return np.sum(inside & np.asarray(valid, bool), axis=-1)


def bev_from_points(points: np.ndarray, valid: np.ndarray, grid: ForecastGrid, lidar_to_ego: np.ndarray,
                    min_height: float = 0.3, max_height: float = 3.0) -> np.ndarray:
    """Obstacle occupancy BEV image from a cloud: `[B, N, 3]`, `[B, N]` -> `[B, H, W]` uint8 (255 = occupied).

    A cell is occupied when a return falls in it between `min_height` and
    `max_height` above the ground. Both envs use this same function, so the
    imagined and the true BEV mean the same thing.
    """
    p = np.asarray(points, dtype=np.float64)
    v = np.asarray(valid, bool)
    h = p[..., 2] + float(np.asarray(lidar_to_ego)[2, 3])
    i = np.floor((p[..., 0] + grid.xy_range) / grid.cell_xy).astype(np.int64)
    j = np.floor((p[..., 1] + grid.xy_range) / grid.cell_xy).astype(np.int64)
    keep = v & (h >= min_height) & (h <= max_height) & (i >= 0) & (i < grid.bev_size) & (j >= 0) & (j < grid.bev_size)
    B = p.shape[0]
    out = np.zeros((B, grid.bev_size * grid.bev_size), np.uint8)
    b = np.broadcast_to(np.arange(B)[:, None], keep.shape)
    out[b[keep], (i * grid.bev_size + j)[keep]] = 255
    return out.reshape(B, grid.bev_size, grid.bev_size)

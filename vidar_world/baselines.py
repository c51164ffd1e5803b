"""Non-learned baselines for the forecasting table (DESIGN.md section 6).

- LiDAR copy: the current LiDAR sweep moved into each future frame by the
  known ego-motion (with the LiDAR lever arm, `geometry.lidar_motion`). It is
  what a LiDAR-input model gets for free: static scene exact, only moving
  actors and newly visible surfaces wrong.
- Ground-plane prior: no learning and no input images; every ray is
  intersected with the flat ground at the LiDAR's mount height, rays at or
  above the horizon return nothing.
- Zero error: the ground truth itself, CD 0 (the limit; a sanity row).
"""
from __future__ import annotations

import numpy as np

from vidar_world.geometry import lidar_motion, transform_points


def future_lidar_transforms(actions: np.ndarray, lidar_to_ego: np.ndarray) -> np.ndarray:
    """`[F, 3]` future actions -> `[F, 4, 4]`: maps points of the current LiDAR frame into future frame t.

    `lidar_motion(a_t)` maps frame t's LiDAR into frame t-1's, so the current
    frame's points land in frame t through the inverse of the composed chain.
    """
    out, cur_from_t = [], np.eye(4)
    for a in np.asarray(actions, dtype=np.float64):
        cur_from_t = cur_from_t @ lidar_motion(a, lidar_to_ego)  # frame t -> current
        out.append(np.linalg.inv(cur_from_t))
    return np.stack(out) if out else np.zeros((0, 4, 4))


def lidar_copy(current_points: np.ndarray, current_valid: np.ndarray, actions: np.ndarray, lidar_to_ego: np.ndarray) -> list[np.ndarray]:
    """Current sweep `[N, 3]` (own LiDAR frame, `valid [N]`) -> one cloud `[M, 3]` per future action `[F, 3]`."""
    pts = np.asarray(current_points, dtype=np.float64)[np.asarray(current_valid, dtype=bool)]
    return [transform_points(T, pts) for T in future_lidar_transforms(actions, lidar_to_ego)]


def ground_plane_depth(directions: np.ndarray, mount_height: float, max_range: float = 70.0) -> tuple[np.ndarray, np.ndarray]:
    """Rays `[R, 3]` (LiDAR frame, axes as ego) hitting the plane `z = -mount_height`.

    Returns `(depth [R], hit [R] bool)`: `depth = -h / dz` for downward rays within
    `max_range`, 0 elsewhere. Directions need not be unit length; depth is along the unit ray.
    """
    d = np.asarray(directions, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise ValueError(f"ground_plane_depth: expected directions [R, 3], got {d.shape}")
    if mount_height <= 0:
        raise ValueError(f"ground_plane_depth: mount_height must be positive, got {mount_height}")
    unit = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    dz = unit[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dz < -1e-6, -mount_height / dz, np.inf)
    hit = t <= max_range
    return np.where(hit, t, 0.0), hit


def ground_plane_prior(directions: np.ndarray, lidar_to_ego: np.ndarray, max_range: float = 70.0) -> np.ndarray:
    """Ground-plane forecast along rays `[R, 3]` -> points `[M, 3]` (the hits only).

    The ego frame's origin is on the ground (z = 0), so the ground sits at
    `z = -lidar_to_ego[2, 3]` in LiDAR coordinates. The prior is the same for
    every future frame: it uses no history at all.
    """
    h = float(np.asarray(lidar_to_ego)[2, 3])
    depth, hit = ground_plane_depth(directions, h, max_range)
    d = np.asarray(directions, dtype=np.float64)
    unit = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return unit[hit] * depth[hit, None]

"""Rigid transforms, ego-motion actions and the forecast grid.

Conventions (DESIGN.md section 3):
- Ego frame: x forward, y left, z up. Poses are world-from-ego SE(3) matrices
  `[4, 4]` (float64); the world is flat, so poses are planar in practice.
- Action: the ego-motion from frame t-1 to frame t, `(dx, dy, dyaw)` expressed
  in frame t-1's ego coordinates, yaw wrapped to (-pi, pi]. One action per
  0.5 s keyframe step.
- The BEV grid and the occupancy volume live in the current frame's LiDAR
  coordinates (origin at the sensor), as the official code does.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KEYFRAME_DT = 0.5  # seconds between keyframes (nuScenes 2 Hz)
# Ego-frame heights (m above the ground) of what blocks the ego: the planners' obstacle map, the env's collision
# rule and the column BCE's labels all read this band.
OBSTACLE_BAND = (0.4, 2.5)


def wrap_angle(a):
    """Wrap angles to (-pi, pi]. Works on floats, numpy arrays and torch tensors."""
    two_pi = 2.0 * np.pi
    if hasattr(a, "remainder"):  # torch tensor
        import torch

        w = a - two_pi * torch.floor((a + np.pi) / two_pi)
        return torch.where(w <= -np.pi, w + two_pi, w)
    w = np.asarray(a, dtype=np.float64) - two_pi * np.floor((np.asarray(a, dtype=np.float64) + np.pi) / two_pi)
    w = np.where(w <= -np.pi, w + two_pi, w)  # [-pi, pi) -> (-pi, pi]
    return float(w) if w.ndim == 0 else w


def se2_matrix(x: float, y: float, yaw: float) -> np.ndarray:
    """Planar pose as an SE(3) matrix `[4, 4]` (float64), z = 0."""
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[0, 3], m[1, 3] = x, y
    return m


def se2_from_matrix(m: np.ndarray) -> np.ndarray:
    """`[..., 4, 4]` -> `[..., 3]` = (x, y, yaw) of the planar part."""
    m = np.asarray(m)
    yaw = np.arctan2(m[..., 1, 0], m[..., 0, 0])
    return np.stack([m[..., 0, 3], m[..., 1, 3], yaw], axis=-1)


def ego_motion(pose_prev: np.ndarray, pose_cur: np.ndarray) -> np.ndarray:
    """Action between two world-from-ego poses `[4, 4]` -> `(dx, dy, dyaw)` in prev's frame."""
    rel = np.linalg.inv(pose_prev) @ pose_cur
    out = se2_from_matrix(rel)
    out[2] = wrap_angle(out[2])
    return out


def actions_from_poses(poses: np.ndarray) -> np.ndarray:
    """`[T, 4, 4]` world-from-ego poses -> `[T-1, 3]` actions (float64)."""
    return np.stack([ego_motion(poses[i], poses[i + 1]) for i in range(len(poses) - 1)])


def apply_action(pose: np.ndarray, action) -> np.ndarray:
    """Compose a world-from-ego pose `[4, 4]` with an action -> the next pose `[4, 4]`."""
    dx, dy, dyaw = (float(v) for v in action)
    return pose @ se2_matrix(dx, dy, dyaw)


def substep_poses(pose_prev: np.ndarray, action, substeps: int) -> list[np.ndarray]:
    """Poses at fractions `1/substeps, ..., 1` of one action (a constant-twist arc's chord
    approximation: the action scaled), for collision checks between keyframes."""
    a = np.asarray(action, dtype=np.float64)
    return [apply_action(pose_prev, a * (s / substeps)) for s in range(1, substeps + 1)]


def chain_poses(pose: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """World-from-ego `pose [4, 4]` and `actions [K, T, 3]` -> poses after each step `[K, T, 4, 4]`."""
    actions = np.asarray(actions, dtype=np.float64)
    K, T, _ = actions.shape
    out = np.empty((K, T, 4, 4))
    for k in range(K):
        p = np.asarray(pose, dtype=np.float64)
        for t in range(T):
            p = apply_action(p, actions[k, t])
            out[k, t] = p
    return out


def lidar_motion(action, lidar_to_ego: np.ndarray) -> np.ndarray:
    """Transform `[4, 4]` mapping points of frame t's LiDAR into frame t-1's LiDAR.

    `T = L^-1 @ E(action) @ L`, with `L = lidar_to_ego`. The lever arm of a
    LiDAR mounted off the rear axle makes this differ from the raw ego-motion
    whenever the ego turns.
    """
    L = np.asarray(lidar_to_ego, dtype=np.float64)
    return np.linalg.inv(L) @ se2_matrix(*[float(v) for v in action]) @ L


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply `[4, 4]` to points `[..., 3]`."""
    return points @ T[:3, :3].T + T[:3, 3]


@dataclass(frozen=True)
class ForecastGrid:
    """The forecast volume around the LiDAR: x, y in [-51.2, 51.2] m, z in [-5, 3] m.

    `bev_size` cells per side in x and y (BEV `[H, W]` = `[bev_size, bev_size]`,
    row index i <-> x, column index j <-> y), `z_bins` height bins.
    Cell centres: `x_i = x_min + (i + 0.5) * cell_xy`.
    """

    bev_size: int = 64
    z_bins: int = 16
    xy_range: float = 51.2
    z_min: float = -5.0
    z_max: float = 3.0

    def __post_init__(self):
        if self.bev_size <= 0 or self.z_bins <= 0:
            raise ValueError(f"ForecastGrid: bev_size and z_bins must be positive, got {self.bev_size}, {self.z_bins}")
        if self.xy_range <= 0 or self.z_max <= self.z_min:
            raise ValueError(f"ForecastGrid: empty volume xy_range={self.xy_range}, z=[{self.z_min}, {self.z_max}]")

    @property
    def cell_xy(self) -> float:
        return 2.0 * self.xy_range / self.bev_size

    @property
    def cell_z(self) -> float:
        return (self.z_max - self.z_min) / self.z_bins

    @property
    def lower(self) -> np.ndarray:
        return np.array([-self.xy_range, -self.xy_range, self.z_min])

    @property
    def upper(self) -> np.ndarray:
        return np.array([self.xy_range, self.xy_range, self.z_max])

    def contains(self, points: np.ndarray) -> np.ndarray:
        """`[..., 3]` -> bool `[...]`: inside the volume (half-open upper bound)."""
        p = np.asarray(points)
        return np.all((p >= self.lower) & (p < self.upper), axis=-1)


# Physical bounds of one ego-motion action (per 0.5 s keyframe step), shared by
# the world's kinematic checks, the env's [-1, 1] action mapping and the planners.
# dx up to 10 m (20 m/s), a little reverse; dy for lane changes; dyaw for tight turns.
EGO_MOTION_LOW = np.array([-2.0, -2.0, -0.8])
EGO_MOTION_HIGH = np.array([10.0, 2.0, 0.8])


def check_action(action, where: str = "action") -> np.ndarray:
    """Validate one `(dx, dy, dyaw)` action: shape (3,), finite, within the kinematic bounds."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (3,):
        raise ValueError(f"{where}: expected shape (3,) = (dx, dy, dyaw), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: contains NaN or infinite values: {a.tolist()}")
    bad = (a < EGO_MOTION_LOW - 1e-9) | (a > EGO_MOTION_HIGH + 1e-9)
    if bad.any():
        names = [n for n, b in zip(("dx", "dy", "dyaw"), bad) if b]
        raise ValueError(
            f"{where}: {names} outside the kinematic bounds low={EGO_MOTION_LOW.tolist()} high={EGO_MOTION_HIGH.tolist()}: {a.tolist()}"
        )
    return a

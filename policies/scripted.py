"""Scripted baselines: constant actions and lane keeping from the LiDAR cloud.

All return ego-motion actions `(dx, dy, dyaw)` per 0.5 s (use the envs with
`action_mode="ego_motion"`, or map with `to_normalized`).
"""
from __future__ import annotations

import numpy as np

from vidar_world.geometry import EGO_MOTION_HIGH, EGO_MOTION_LOW, OBSTACLE_BAND, check_action

from .base import Policy


def to_normalized(action) -> np.ndarray:
    """Ego-motion `[..., 3]` -> the envs' default `Box(-1, 1)` action (linear map of EGO_MOTION_LOW/HIGH)."""
    a = np.asarray(action, dtype=np.float64)
    return 2.0 * (a - EGO_MOTION_LOW) / (EGO_MOTION_HIGH - EGO_MOTION_LOW) - 1.0


def from_normalized(action) -> np.ndarray:
    """Inverse of `to_normalized`; values outside [-1, 1] are clipped first."""
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    return EGO_MOTION_LOW + (a + 1.0) / 2.0 * (EGO_MOTION_HIGH - EGO_MOTION_LOW)


class ConstantPolicy(Policy):
    """Always the same ego-motion action `[3]`."""

    def __init__(self, action, name: str = "constant"):
        self.action = check_action(action, f"ConstantPolicy({name})")
        self.name = name

    def act(self, obs=None, env=None) -> np.ndarray:
        return self.action.copy()


def straight(speed: float = 4.0) -> ConstantPolicy:
    """`speed` metres per 0.5 s straight ahead (4 m = 8 m/s)."""
    return ConstantPolicy((speed, 0.0, 0.0), "straight")


def left(speed: float = 4.0, yaw: float = 0.15) -> ConstantPolicy:
    """A constant left arc (positive yaw: y is left, z up)."""
    return ConstantPolicy((speed, 0.0, yaw), "left")


def right(speed: float = 4.0, yaw: float = 0.15) -> ConstantPolicy:
    return ConstantPolicy((speed, 0.0, -yaw), "right")


def obstacle_points(obs: dict, lidar_height: float, obstacle_z=OBSTACLE_BAND) -> np.ndarray:
    """Valid points of an observation that stand above the ground: `[M, 2]` (x, y) in the LiDAR frame."""
    pts = np.asarray(obs["points"], dtype=np.float64)
    valid = np.asarray(obs["valid"]).astype(bool)
    if pts.ndim != 2 or pts.shape[1] != 3 or valid.shape != pts.shape[:1]:
        raise ValueError(f"obs: expected points [N, 3] and valid [N], got {pts.shape}, {valid.shape}")
    z = pts[:, 2] + lidar_height
    keep = valid & (z >= obstacle_z[0]) & (z <= obstacle_z[1])
    return pts[keep, :2]


class LaneKeepingPolicy(Policy):
    """Keep to the free corridor seen in the cloud (the cloud has no lane paint).

    For each candidate heading in `headings`, the free length of a corridor as
    wide as the ego plus `side_margin` is the distance to the nearest obstacle
    point inside it. The policy steers a fraction `gain` towards the heading
    with the longest free corridor (ties and near-ties, within `slack` metres,
    go to the heading closest to straight), centres itself between the nearest
    obstacles left and right within `lookahead` metres, and slows to stop
    `stop_distance` metres short of the first obstacle straight ahead.
    """

    name = "lane_keeping"

    def __init__(self, lidar_height: float = 1.8, speed: float = 4.0, width: float = 2.0, side_margin: float = 0.6,
                 headings=np.linspace(-0.6, 0.6, 13), gain: float = 0.5, slack: float = 3.0, lookahead: float = 12.0,
                 stop_distance: float = 6.0, max_range: float = 50.0):
        self.lidar_height, self.speed, self.width, self.side_margin = lidar_height, speed, width, side_margin
        self.headings, self.gain, self.slack, self.lookahead = np.asarray(headings, float), gain, slack, lookahead
        self.stop_distance, self.max_range = stop_distance, max_range

    def free_lengths(self, xy: np.ndarray) -> np.ndarray:
        """Obstacle points `[M, 2]` (LiDAR frame) -> free corridor length `[len(headings)]`, metres."""
        half = self.width / 2 + self.side_margin
        out = np.full(len(self.headings), self.max_range)
        for i, th in enumerate(self.headings):
            c, s = np.cos(th), np.sin(th)
            along = xy[:, 0] * c + xy[:, 1] * s
            across = -xy[:, 0] * s + xy[:, 1] * c
            hit = (along > 0) & (np.abs(across) < half)
            if hit.any():
                out[i] = min(self.max_range, along[hit].min())
        return out

    def act(self, obs: dict, env=None) -> np.ndarray:
        xy = obstacle_points(obs, self.lidar_height)
        free = self.free_lengths(xy)
        ok = free >= free.max() - self.slack
        heading = self.headings[ok][np.argmin(np.abs(self.headings[ok]))]
        # centre between side obstacles just ahead
        near = (xy[:, 0] > 0) & (xy[:, 0] < self.lookahead)
        lefts, rights = xy[near & (xy[:, 1] > 0), 1], -xy[near & (xy[:, 1] < 0), 1]
        dy = 0.0
        if len(lefts) and len(rights):
            dy = float(np.clip(0.25 * (lefts.min() - rights.min()), -0.5, 0.5))
        ahead = free[np.argmin(np.abs(self.headings))]
        dx = float(np.clip(min(self.speed, (ahead - self.stop_distance) / 2.0), 0.0, self.speed))
        dyaw = float(np.clip(self.gain * heading, EGO_MOTION_LOW[2], EGO_MOTION_HIGH[2]))
        return np.array([dx, dy, dyaw])


__all__ = ["ConstantPolicy", "LaneKeepingPolicy", "straight", "left", "right", "to_normalized", "from_normalized", "obstacle_points"]

"""The ego: a kinematic bicycle driven by a route-following policy with random perturbations.

Policy: a random route (left and right turns equally likely, some straights,
lane changes on straight parts), pure-pursuit steering with steering noise, a
target speed that jumps at random times (including occasional stops), slowed for
curvature and for moving cars ahead (car following). The kinematic model keeps
every 0.5 s ego-motion inside `geometry.EGO_MOTION_LOW/HIGH` by construction:
speed <= 14 m/s and yaw rate <= 1.2 rad/s.
"""
from __future__ import annotations

import numpy as np

from vidar_world.geometry import KEYFRAME_DT, se2_matrix
from vidar_world.world.actors import MovingCars
from vidar_world.world.routes import Route, random_route
from vidar_world.world.town import Town

WHEELBASE = 2.8
SIM_DT = 0.05  # integration step; 10 steps per keyframe
STEPS_PER_KEYFRAME = int(round(KEYFRAME_DT / SIM_DT))
SPEED_UPDATE_STEPS = 5  # target speed (curvature, car following) re-planned every 0.25 s
MAX_SPEED = 14.0
MAX_YAW_RATE = 1.2
FOOTPRINT_HALF = np.array([2.25, 0.95])  # ego box 4.5 x 1.9 m
FOOTPRINT_CENTER_X = 1.3  # box centre ahead of the ego origin (rear axle)


class EgoDriver:
    """Deterministic in its generator: the same rng state gives the same trajectory, for any length."""

    def __init__(self, town: Town, cars: MovingCars, rng: np.random.Generator, t0: float):
        self.town, self.cars, self.rng, self.t0 = town, cars, rng, float(t0)
        # Clip starts are biased so that clips often contain a turn (70 %: start 0-10 m before an
        # intersection) or a lane change (half of the rest): a model that never sees them cannot imagine them.
        mode = rng.random()
        gap = float(rng.uniform(0.0, 10.0)) if mode < 0.7 else None
        lane_change = float(rng.uniform(0.0, 8.0)) if mode >= 0.85 else None
        # Left turns get more weight: their wider arcs turn less per clip than the tight right turns.
        self.route: Route = random_route(town, rng, length=900.0, turn_probs=(0.55, 0.1, 0.35), lane_change_prob=0.4,
                                         start_frac=float(rng.uniform(0.0, 0.4)) if lane_change is not None else None,
                                         start_gap=gap, first_lane_change=lane_change)
        xy, yaw = self.route.at(0.0)
        # pre-drawn speed schedule (times, targets): independent of the clip length
        n = 16
        self.speed_times = np.cumsum(rng.exponential(3.0, n))
        targets = rng.uniform(4.0, 13.0, n + 1)
        targets[rng.random(n + 1) < 0.08] = 0.0  # occasional stops
        self.speed_targets = targets
        self.state = np.array([xy[0] + rng.normal(0, 0.15), xy[1] + rng.normal(0, 0.15), yaw + rng.normal(0, 0.03)])
        self.v = float(rng.uniform(2.0, 11.0))
        self.s_near = 0.0
        self.steer_noise = 0.0
        self.n_steps = 0
        self.v_target = self.v

    def start_pose(self) -> np.ndarray:
        return se2_matrix(*self.state)

    def _nearest_s(self, xy: np.ndarray) -> float:
        ss = np.arange(max(0.0, self.s_near - 2.0), self.s_near + 20.0, 0.25)
        pts, _ = self.route.at(ss)
        return float(ss[np.argmin(np.sum((pts - xy) ** 2, axis=1))])

    def _target_speed(self, t_rel: float) -> float:
        v_t = float(self.speed_targets[np.searchsorted(self.speed_times, t_rel)])
        kappa = self.route.curvature(self.s_near, self.s_near + max(10.0, 2.5 * self.v))
        if kappa > 1e-3:
            v_t = min(v_t, np.sqrt(2.0 / kappa))
        if len(self.cars):
            p = self.cars.poses(self.t0 + t_rel)
            c, s = np.cos(self.state[2]), np.sin(self.state[2])
            d = p[:, :2] - self.state[:2]
            fx, fy = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
            ahead = (fx > 0) & (fx < 35) & (np.abs(fy) < 2.2)
            if ahead.any():
                gap = fx[ahead].min() - 5.0
                v_t = min(v_t, max(0.0, (gap - 3.0) / 1.5))
        return min(v_t, MAX_SPEED)

    def step(self, t_rel: float) -> None:
        x, y, yaw = self.state
        self.s_near = self._nearest_s(self.state[:2])
        look = max(4.0, 0.9 * self.v + 2.0)
        (tx, ty), _ = self.route.at(self.s_near + look)
        dxw, dyw = tx - x, ty - y
        alpha = np.arctan2(dyw, dxw) - yaw
        ld = max(np.hypot(dxw, dyw), 1.0)
        self.steer_noise = 0.93 * self.steer_noise + self.rng.normal(0.0, 0.006)
        delta = np.arctan2(2.0 * WHEELBASE * np.sin(alpha), ld) + self.steer_noise
        max_delta = min(0.6, np.arctan(MAX_YAW_RATE * WHEELBASE / max(self.v, 1e-3)))
        delta = float(np.clip(delta, -max_delta, max_delta))
        if self.n_steps % SPEED_UPDATE_STEPS == 0:  # the driver re-plans its speed at 4 Hz
            self.v_target = self._target_speed(t_rel)
        self.n_steps += 1
        a = float(np.clip(1.2 * (self.v_target - self.v), -4.0, 2.0))
        self.state = np.array([x + self.v * np.cos(yaw) * SIM_DT, y + self.v * np.sin(yaw) * SIM_DT,
                               yaw + self.v * np.tan(delta) / WHEELBASE * SIM_DT])
        self.v = float(np.clip(self.v + a * SIM_DT, 0.0, MAX_SPEED))

    def run(self, num_frames: int) -> np.ndarray:
        """Keyframe poses `[num_frames, 4, 4]` (world-from-ego, float64), frame 0 = the start pose."""
        poses = [self.start_pose()]
        for k in range(1, num_frames):
            for i in range(STEPS_PER_KEYFRAME):
                self.step((k - 1) * KEYFRAME_DT + i * SIM_DT)
            poses.append(se2_matrix(*self.state))
        return np.stack(poses)


def footprint(ego_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Ego collision box in the world: (centre [2], half extents [2], yaw)."""
    yaw = float(np.arctan2(ego_pose[1, 0], ego_pose[0, 0]))
    c = ego_pose[:2, 3] + FOOTPRINT_CENTER_X * np.array([np.cos(yaw), np.sin(yaw)])
    return c, FOOTPRINT_HALF.copy(), yaw


def boxes_overlap(c0, h0, yaw0, c, h, yaw) -> np.ndarray:
    """Separating-axis test of one oriented box against many: centres [M, 2], half [M, 2], yaw [M] -> [M] bool."""
    c, h, yaw = np.atleast_2d(c), np.atleast_2d(h), np.atleast_1d(yaw)
    if len(c) == 0:
        return np.zeros(0, bool)
    a0 = np.array([[np.cos(yaw0), np.sin(yaw0)], [-np.sin(yaw0), np.cos(yaw0)]])  # [2 axes, 2]
    a1 = np.stack([np.stack([np.cos(yaw), np.sin(yaw)], -1), np.stack([-np.sin(yaw), np.cos(yaw)], -1)], 1)  # [M, 2, 2]
    d = c - np.asarray(c0)
    sep = np.zeros(len(c), bool)
    for k in range(2):
        for axis in (np.broadcast_to(a0[k], (len(c), 2)), a1[:, k]):
            r0 = h0[0] * np.abs(axis @ a0[0]) + h0[1] * np.abs(axis @ a0[1])
            r1 = h[:, 0] * np.abs(np.sum(axis * a1[:, 0], 1)) + h[:, 1] * np.abs(np.sum(axis * a1[:, 1], 1))
            sep |= np.abs(np.sum(d * axis, 1)) > r0 + r1
    return ~sep

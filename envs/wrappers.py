"""Action wrappers: a kinematic (speed, steering) action and a discrete left / straight / right one.

Both turn their action into the ego-motion `(dx, dy, dyaw)` of one 0.5 s step
on a circular arc (kinematic bicycle model, constant speed and steering over
the step), then into the wrapped env's own action units (normalised or
physical, whichever its `action_mode` is). Motions are clipped to
`geometry.EGO_MOTION_LOW/HIGH`, like any action of the base env, and the
step's `info["action_clipped"]` is True when the wrapper's own action was
outside its box or its motion outside those bounds (as in the base env).
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vidar_world.geometry import EGO_MOTION_HIGH, KEYFRAME_DT

from .spaces import _as_float, clip_ego_motion, ego_motion_to_normalized


def arc_motion(speed: float, yaw_change: float, dt: float = KEYFRAME_DT) -> np.ndarray:
    """Ego-motion of driving `speed * dt` metres along an arc that turns by `yaw_change` rad -> `(dx, dy, dyaw)`."""
    s = float(speed) * dt
    th = float(yaw_change)
    if abs(th) < 1e-9:
        return np.array([s, 0.0, 0.0])
    R = s / th
    return np.array([R * np.sin(th), R * (1.0 - np.cos(th)), th])


def bicycle_motion(speed: float, steering: float, wheelbase: float = 2.8, dt: float = KEYFRAME_DT) -> np.ndarray:
    """Kinematic bicycle (rear-axle reference): yaw rate = v tan(delta) / L -> `(dx, dy, dyaw)` over `dt`."""
    return arc_motion(speed, float(speed) * np.tan(float(steering)) / wheelbase * dt, dt)


def _to_env_units(env, motion: np.ndarray) -> tuple[np.ndarray, bool]:
    """-> (the wrapped env's action, whether the motion had to be clipped to the physical bounds)."""
    motion, out = clip_ego_motion(motion)
    mode = getattr(env.unwrapped, "action_mode", "normalized")
    a = ego_motion_to_normalized(motion) if mode == "normalized" else motion
    return np.clip(a, env.action_space.low, env.action_space.high).astype(np.float32), bool(out)


class _ReportsClipping(gym.ActionWrapper):
    """`step` ORs the wrapper's own clipping into `info["action_clipped"]` (the base env sees an in-bounds action)."""

    _clipped = False

    def step(self, action):
        self._clipped = False
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        if self._clipped:
            info = {**info, "action_clipped": True}
        return obs, reward, terminated, truncated, info


class KinematicAction(_ReportsClipping):
    """Action `Box(-1, 1, (2,))` = (speed, steering), mapped linearly onto
    `[min_speed, max_speed]` m/s and `[-max_steer, max_steer]` rad (or physical units with `normalized=False`)."""

    def __init__(self, env, *, min_speed: float = 0.0, max_speed: float = 20.0, max_steer: float = 0.5,
                 wheelbase: float = 2.8, normalized: bool = True):
        super().__init__(env)
        if not (max_speed > min_speed and max_steer > 0 and wheelbase > 0):
            raise ValueError(f"KinematicAction: need max_speed > min_speed, max_steer > 0, wheelbase > 0, got "
                             f"{min_speed}, {max_speed}, {max_steer}, {wheelbase}")
        self.low = np.array([min_speed, -max_steer])
        self.high = np.array([max_speed, max_steer])
        self.wheelbase = float(wheelbase)
        self.normalized = bool(normalized)
        if normalized:
            self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        else:
            self.action_space = spaces.Box(self.low.astype(np.float32), self.high.astype(np.float32), (2,), np.float32)

    def action(self, action):
        a = _as_float(action, "KinematicAction")
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"KinematicAction: expected a finite (speed, steering) of shape (2,), got {a.shape} {a.tolist()}")
        lo, hi = (self.action_space.low.astype(np.float64), self.action_space.high.astype(np.float64))
        tol = 1e-6 * np.maximum(1.0, np.abs(hi - lo))
        clipped = bool(np.any((a < lo - tol) | (a > hi + tol)))
        if self.normalized:
            a = self.low + (np.clip(a, -1, 1) + 1.0) * 0.5 * (self.high - self.low)
        a = np.clip(a, self.low, self.high)
        out, motion_clipped = _to_env_units(self.env, bicycle_motion(a[0], a[1], self.wheelbase))
        self._clipped = clipped or motion_clipped
        return out


class DiscreteAction(_ReportsClipping):
    """Action `Discrete(3)`: 0 = left, 1 = straight, 2 = right, at `speed` m/s turning `turn` rad per step."""

    LEFT, STRAIGHT, RIGHT = 0, 1, 2

    def __init__(self, env, *, speed: float = 8.0, turn: float = 0.25):
        super().__init__(env)
        if speed <= 0 or not 0 < turn <= EGO_MOTION_HIGH[2]:
            raise ValueError(f"DiscreteAction: need speed > 0 and 0 < turn <= {EGO_MOTION_HIGH[2]}, got {speed}, {turn}")
        self.action_space = spaces.Discrete(3)
        self.motions = np.stack([arc_motion(speed, turn), arc_motion(speed, 0.0), arc_motion(speed, -turn)])

    def action(self, action):
        try:
            a = int(np.asarray(action).item())
        except (ValueError, TypeError):
            raise ValueError(f"DiscreteAction: expected one of 0 (left), 1 (straight), 2 (right), got {action!r}") from None
        if a not in (0, 1, 2) or np.asarray(action).dtype.kind not in "iu":
            raise ValueError(f"DiscreteAction: expected one of 0 (left), 1 (straight), 2 (right), got {action!r}")
        out, self._clipped = _to_env_units(self.env, self.motions[a])
        return out

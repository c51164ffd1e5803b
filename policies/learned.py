"""A policy learned only in imagination (stable-baselines3 PPO), scored in the true world.

PPO sees a compact feature of the LiDAR cloud, not the raw `[N, 3]` points
(tens of thousands of inputs would make the MLP the slow part): the free range
in `sectors` angular sectors around the ego, from returns in the obstacle
height band. The same function reads imagined clouds (training, in
`ViDAR-Imagine-v0`) and true ones (scoring, in `SynthTown-v0`), and any rig
density, so the agent transfers without seeing a single true step.

`LaneKeepingResidual` is the residual form (residual policy learning, Silver et
al. 2018): PPO does not drive from scratch but scales lane keeping's speed and
nudges its steering, and sees lane keeping's action beside the sectors. A zero
residual is lane keeping (stable-baselines3 starts its action head near zero,
gain 0.01), the speed can change by at most half either way, and where lane
keeping stops (`dx = 0`) no residual can make it go forward (the lateral and
yaw nudges remain).
"""
from __future__ import annotations

import numpy as np
from gymnasium import spaces

from vidar_world.geometry import OBSTACLE_BAND

from .base import Policy
from .scripted import LaneKeepingPolicy, from_normalized, to_normalized


def sector_features(points, valid, lidar_height: float = 1.8, sectors: int = 16, max_range: float = 30.0,
                    obstacle_z=OBSTACLE_BAND) -> np.ndarray:
    """Clouds `[B, N, 3]` (or flat `[B, 3N]`), `valid [B, N]` -> `[B, sectors]` float32 in [0, 1].

    Entry s is the distance of the nearest obstacle return whose azimuth falls in
    sector s (sector 0 is centred straight ahead, counter-clockwise = left),
    divided by `max_range` and capped at 1 (no return: 1).
    """
    p = np.asarray(points, dtype=np.float32)
    v = np.asarray(valid).astype(bool)
    if p.ndim == 2 and v.ndim == 2 and p.shape[1] == 3 * v.shape[1]:
        p = p.reshape(p.shape[0], -1, 3)
    if p.ndim != 3 or p.shape[-1] != 3 or v.shape != p.shape[:2]:
        raise ValueError(f"sector_features: expected points [B, N, 3] and valid [B, N], got {p.shape}, {v.shape}")
    z = p[..., 2] + lidar_height
    r = np.hypot(p[..., 0], p[..., 1])
    keep = v & (z >= obstacle_z[0]) & (z <= obstacle_z[1]) & (r > 0.5)
    az = np.mod(np.arctan2(p[..., 1], p[..., 0]) + np.pi / sectors, 2 * np.pi)
    s = np.minimum((az / (2 * np.pi / sectors)).astype(np.int64), sectors - 1)
    out = np.full((p.shape[0], sectors), max_range, np.float32)
    b = np.broadcast_to(np.arange(p.shape[0])[:, None], keep.shape)
    np.minimum.at(out, (b[keep], s[keep]), np.minimum(r[keep], max_range))
    return out / max_range


def feature_space(sectors: int = 16) -> spaces.Box:
    return spaces.Box(0.0, 1.0, (sectors,), np.float32)


class LaneKeepingResidual:
    """Lane keeping plus a learned residual `r` in [-1, 1]^3 (the agent's normalised action).

    `dx = base_dx * (1 + speed_scale * r0)`, `dy = base_dy + dy_scale * r1`,
    `dyaw = base_dyaw + dyaw_scale * r2`, clipped to the ego-motion box. The
    agent observes `[sectors]` features followed by the base action, normalised.
    """

    def __init__(self, lidar_height: float = 1.8, sectors: int = 16, speed_scale: float = 0.5,
                 dy_scale: float = 0.25, dyaw_scale: float = 0.1):
        if not 0.0 <= speed_scale <= 1.0:
            raise ValueError(f"LaneKeepingResidual: speed_scale must be in [0, 1] (dx keeps its sign), got {speed_scale}")
        self.base = LaneKeepingPolicy(lidar_height=lidar_height)
        self.lidar_height, self.sectors = lidar_height, sectors
        self.scale = np.array([speed_scale, dy_scale, dyaw_scale])

    def space(self) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, (self.sectors + 3,), np.float32)

    def base_actions(self, points, valid) -> np.ndarray:
        """Clouds `[B, N, 3]` (or flat `[B, 3N]`), `valid [B, N]` -> lane keeping's ego-motions `[B, 3]`."""
        p, v = np.asarray(points, np.float32), np.asarray(valid)
        p = p.reshape(p.shape[0], -1, 3)
        return np.stack([self.base.act({"points": p[b], "valid": v[b]}) for b in range(p.shape[0])])

    def features(self, points, valid, base: np.ndarray) -> np.ndarray:
        """`[B, sectors + 3]` float32: the sectors, then the base action normalised to [-1, 1]."""
        f = sector_features(points, valid, self.lidar_height, self.sectors)
        return np.concatenate([2.0 * f - 1.0, np.clip(to_normalized(base), -1, 1)], axis=1).astype(np.float32)

    def observe(self, points, valid) -> tuple[np.ndarray, np.ndarray]:
        """Clouds -> `(base [B, 3], features [B, sectors + 3])`: what the agent sees and what its action modulates."""
        base = self.base_actions(points, valid)
        return base, self.features(points, valid, base)

    def combine(self, base: np.ndarray, residual: np.ndarray) -> np.ndarray:
        """Base ego-motions `[B, 3]` and residuals `[B, 3]` (clipped to [-1, 1]) -> ego-motions `[B, 3]`."""
        from vidar_world.geometry import EGO_MOTION_HIGH, EGO_MOTION_LOW

        r = np.clip(np.asarray(residual, np.float64).reshape(base.shape), -1.0, 1.0)
        out = base + self.scale * r  # steering: added
        out[:, 0] = base[:, 0] * (1.0 + self.scale[0] * r[:, 0])  # speed: scaled, so a stopped base stays at dx = 0
        return np.clip(out, EGO_MOTION_LOW, EGO_MOTION_HIGH)


def make_feature_vec_env(venv, lidar_height: float = 1.8, sectors: int = 16, residual: LaneKeepingResidual | None = None):
    """Wrap a stable-baselines3 VecEnv of the driving envs (normalised actions) so observations become `sector_features`.

    With `residual`, the agent's action is a residual on lane keeping (`LaneKeepingResidual`):
    the wrapper computes lane keeping's action from each env's last cloud and steps the
    combined one; observations gain the base action.
    """
    from stable_baselines3.common.vec_env import VecEnvWrapper

    if residual is not None:
        a = venv.action_space
        if not (isinstance(a, spaces.Box) and a.shape == (3,) and np.all(a.low == -1) and np.all(a.high == 1)):
            raise ValueError(f"make_feature_vec_env: the residual steps normalised actions Box(-1, 1, (3,)), the env has {a}")
        if (residual.lidar_height, residual.sectors) != (lidar_height, sectors):
            raise ValueError(f"make_feature_vec_env: lidar_height / sectors {lidar_height} / {sectors} differ from the "
                             f"residual's {residual.lidar_height} / {residual.sectors}")

    class SectorFeatures(VecEnvWrapper):
        def __init__(self, env):
            super().__init__(env, observation_space=residual.space() if residual else feature_space(sectors))
            self._base = None

        def _f(self, obs, remember: bool = True):
            if residual is None:
                return sector_features(obs["points"], obs["valid"], lidar_height, sectors)
            base, features = residual.observe(obs["points"], obs["valid"])
            if remember:
                self._base = base
            return features

        def reset(self):
            return self._f(self.venv.reset())

        def step_async(self, actions):
            if residual is not None:
                if self._base is None:
                    raise RuntimeError("make_feature_vec_env: step_async() before reset()")
                actions = to_normalized(residual.combine(self._base, actions)).astype(np.float32)
            self.venv.step_async(actions)

        def step_wait(self):
            obs, rew, done, infos = self.venv.step_wait()
            for info in infos:
                if "terminal_observation" in info:
                    t = info["terminal_observation"]
                    info["terminal_observation"] = self._f({k: np.asarray(t[k])[None] for k in ("points", "valid")}, False)[0]
            return self._f(obs), rew, done, infos

    return SectorFeatures(venv)


class SB3Policy(Policy):
    """A trained stable-baselines3 model acting on `sector_features`; outputs ego-motion (from its normalised action)."""

    def __init__(self, model, lidar_height: float = 1.8, sectors: int = 16, name: str = "ppo_imagined"):
        self.model, self.lidar_height, self.sectors, self.name = model, lidar_height, sectors, name

    def act(self, obs: dict, env=None) -> np.ndarray:
        f = sector_features(np.asarray(obs["points"])[None], np.asarray(obs["valid"])[None], self.lidar_height, self.sectors)
        a, _ = self.model.predict(f, deterministic=True)
        return from_normalized(np.asarray(a).reshape(-1, 3)[0])


class ResidualSB3Policy(Policy):
    """A trained stable-baselines3 model acting as a residual on lane keeping (`LaneKeepingResidual`)."""

    def __init__(self, model, residual: LaneKeepingResidual, name: str = "ppo_residual"):
        self.model, self.residual, self.name = model, residual, name

    def act(self, obs: dict, env=None) -> np.ndarray:
        base, features = self.residual.observe(np.asarray(obs["points"])[None], np.asarray(obs["valid"])[None])
        a, _ = self.model.predict(features, deterministic=True)
        return self.residual.combine(base, np.asarray(a).reshape(1, 3))[0]


__all__ = ["sector_features", "feature_space", "make_feature_vec_env", "SB3Policy", "LaneKeepingResidual", "ResidualSB3Policy"]

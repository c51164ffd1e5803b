"""A policy learned only in imagination (stable-baselines3 PPO), scored in the true world.

PPO sees a compact feature of the LiDAR cloud, not the raw `[N, 3]` points
(tens of thousands of inputs would make the MLP the slow part): the free range
in `sectors` angular sectors around the ego, from returns in the obstacle
height band. The same function reads imagined clouds (training, in
`ViDAR-Imagine-v0`) and true ones (scoring, in `SynthTown-v0`), and any rig
density, so the agent transfers without seeing a single true step.
"""
from __future__ import annotations

import numpy as np
from gymnasium import spaces

from .base import Policy
from .scripted import from_normalized


def sector_features(points, valid, lidar_height: float = 1.8, sectors: int = 16, max_range: float = 30.0,
                    obstacle_z=(0.4, 2.5)) -> np.ndarray:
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


def make_feature_vec_env(venv, lidar_height: float = 1.8, sectors: int = 16):
    """Wrap a stable-baselines3 VecEnv of the driving envs so observations become `sector_features`."""
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class SectorFeatures(VecEnvWrapper):
        def __init__(self, env):
            super().__init__(env, observation_space=feature_space(sectors))

        def _f(self, obs):
            return sector_features(obs["points"], obs["valid"], lidar_height, sectors)

        def reset(self):
            return self._f(self.venv.reset())

        def step_wait(self):
            obs, rew, done, infos = self.venv.step_wait()
            for info in infos:
                if "terminal_observation" in info:
                    t = info["terminal_observation"]
                    info["terminal_observation"] = self._f({k: np.asarray(t[k])[None] for k in ("points", "valid")})[0]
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


__all__ = ["sector_features", "feature_space", "make_feature_vec_env", "SB3Policy"]

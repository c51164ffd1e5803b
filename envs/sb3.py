"""A stable-baselines3 `VecEnv` over the batched driving env (one model forward for all N envs).

    from stable_baselines3 import PPO
    from vidar_world.envs.sb3 import make_sb3_vec_env
    venv = make_sb3_vec_env("ViDAR-Imagine-v0", num_envs=8, model=model)
    PPO("MultiInputPolicy", venv, n_steps=64).learn(2_000)

SB3 conventions: a finished env is reset in the same `step_wait`; its last
observation is in `infos[i]["terminal_observation"]` and
`infos[i]["TimeLimit.truncated"]` is True when the episode hit the horizon
(PPO then bootstraps from it). Rewards are float32, dones bool.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from .core import stack_obs
from .vector import DrivingVectorEnv


class SB3VecEnv(VecEnv):
    """Adapter: `DrivingVectorEnv` -> stable-baselines3 `VecEnv` (same-step autoreset)."""

    def __init__(self, venv: DrivingVectorEnv):
        if not isinstance(venv, DrivingVectorEnv):
            raise ValueError(f"SB3VecEnv wraps a vidar_world DrivingVectorEnv, got {type(venv).__name__}")
        self.venv = venv
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self._actions = None

    def reset(self):
        N = self.num_envs
        opts = [o or {} for o in self._options]
        hist = [o.get("history") for o in opts]
        _, infos = self.venv.reset_rows(np.arange(N), self._seeds, hist)
        self.reset_infos = [dict(i) for i in infos]
        self._reset_seeds()
        self._reset_options()
        return stack_obs(self.venv.core.last_obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        N = self.num_envs
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        a, self._actions = self._actions, None
        obs, rewards, terminated, truncated, infos = self.venv.step_rows(np.arange(N), a)
        infos = [dict(i) for i in infos]
        done = terminated | truncated
        for r in np.flatnonzero(done):
            infos[r]["terminal_observation"] = obs[r]
            infos[r]["TimeLimit.truncated"] = bool(truncated[r] and not terminated[r])
            _, rinfo = self.venv.reset_rows([r])
            self.reset_infos[r] = dict(rinfo[0])
        return stack_obs(self.venv.core.last_obs), rewards.astype(np.float32), done, infos

    def close(self) -> None:
        self.venv.close()

    def render(self, mode: str | None = None):
        frames = self.get_images()
        return None if frames[0] is None else frames

    def get_images(self):
        out = self.venv.render()
        return list(out) if out is not None else [None] * self.num_envs

    # attributes are shared by all rows of one batched env
    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(self.venv, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        fn = getattr(self.venv, method_name)
        return [fn(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]


def make_sb3_vec_env(env_id: str = "ViDAR-Imagine-v0", num_envs: int = 1, **kwargs) -> SB3VecEnv:
    """`gym.make_vec(env_id, num_envs, vectorization_mode="vector_entry_point", **kwargs)` wrapped for SB3.

    `flat=True` unless given: 1-D "points" and "range_image", which SB3's `MultiInputPolicy` takes as is.
    """
    import gymnasium as gym

    import vidar_world  # noqa: F401  (registers the ids)

    kwargs.setdefault("flat", True)

    venv = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", **kwargs)
    return SB3VecEnv(venv.unwrapped if hasattr(venv, "unwrapped") else venv)

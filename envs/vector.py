"""Batched vector envs: N driving envs in one model forward per step.

    envs = gym.make_vec("ViDAR-Imagine-v0", num_envs=8)      # vector_entry_point is the default mode
    obs, infos = envs.reset(seed=0)                          # env i is seeded with seed + i
    obs, rewards, terminated, truncated, infos = envs.step(envs.action_space.sample())

`DrivingVectorEnv` is the same `DrivingCore` as the single envs with N rows, so
row i behaves like a single env reset with `seed + i` (identical scene draws,
the same reward code; imagined clouds equal up to float round-off of a batched
forward). Autoreset: `metadata["autoreset_mode"]`, `AutoresetMode.NEXT_STEP` by
default (gymnasium's own convention: the step after an episode ends resets that
row, ignores its action and returns reward 0); `SAME_STEP` (the reset observation
comes back at once, the last one in `infos["final_obs"]`, its info in
`infos["final_info"]`) and `DISABLED` (reset rows yourself with
`reset(options={"reset_mask": mask})`) are available through `autoreset_mode=`.
"""
from __future__ import annotations

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .imagine import SharesModelInSpec
from .core import DEFAULT_HORIZON, DEFAULT_NUM_SCENES, DEFAULT_TOWN_SEEDS, DrivingCore, NotCopyable, parse_options, stack_obs


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def parse_seeds(seed, num: int) -> list[int | None]:
    """`reset(seed=...)` of a vector env -> one seed (int or None) per row, as gymnasium's sync / async vector envs:
    None -> all None; an int s -> s, s + 1, ..., s + num - 1; a list / tuple / array of `num` ints or None."""
    if seed is None:
        return [None] * num
    if _is_int(seed):
        if seed < 0:
            raise ValueError(f"reset: seed must be a non-negative integer, got {seed}")
        return [int(seed) + i for i in range(num)]
    if isinstance(seed, (str, bytes, dict)) or not hasattr(seed, "__len__"):
        raise ValueError(f"reset: seed must be None, an int or a list of {num} ints / None, got {type(seed).__name__} {seed!r:.80}")
    seeds = list(seed)
    if len(seeds) != num:
        raise ValueError(f"reset: expected {num} seeds (one per env), got {len(seeds)}")
    for i, s in enumerate(seeds):
        if s is not None and not (_is_int(s) and s >= 0):
            raise ValueError(f"reset: seed[{i}] must be a non-negative integer or None, got {type(s).__name__} {s!r:.80}")
    return [None if s is None else int(s) for s in seeds]


class DrivingVectorEnv(NotCopyable, SharesModelInSpec, VectorEnv):
    """N rows of one simulator (an `ImagineSimulator` or a `TruthSimulator`)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, simulator, *, world_config, town_seeds=DEFAULT_TOWN_SEEDS, num_scenes=DEFAULT_NUM_SCENES,
                 horizon=DEFAULT_HORIZON, action_mode="normalized", reward_fn=None, termination_fn=None, bev=False,
                 flat=False, render_mode=None, autoreset_mode=AutoresetMode.NEXT_STEP):
        try:
            autoreset_mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ValueError(f"autoreset_mode must be one of {[m.value for m in AutoresetMode]}, got {autoreset_mode!r}") from None
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"vector env render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.core = DrivingCore(simulator, world_config=world_config, town_seeds=town_seeds, num_scenes=num_scenes,
                                action_mode=action_mode, horizon=horizon, reward_fn=reward_fn,
                                termination_fn=termination_fn, bev=bev, flat=flat)
        self.num_envs = simulator.num_envs
        self.single_observation_space = self.core.observation_space()
        self.single_action_space = self.core.action_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.metadata = {**type(self).metadata, "autoreset_mode": autoreset_mode}
        self.autoreset_mode = autoreset_mode
        self.render_mode = render_mode
        self.action_mode = action_mode
        self.horizon = int(horizon)
        self.lidar_to_ego = np.asarray(simulator.lidar_to_ego, dtype=np.float64).copy()
        self.grid = simulator.grid
        self._rngs: list[np.random.Generator | None] = [None] * self.num_envs
        self._autoreset = np.zeros(self.num_envs, bool)

    @property
    def model(self):
        return getattr(self.core.sim, "model", None)

    # ------------------------------------------------------------------ row-level API (also used by sb3.py)
    def reset_rows(self, rows, seeds=None, histories=None):
        """Reset `rows`; `seeds[k]` (int or None) reseeds row k's generator. -> (obs list, info list)."""
        rows = np.asarray(rows, dtype=np.int64)
        seeds = [None] * len(rows) if seeds is None else list(seeds)
        histories = [None] * len(rows) if histories is None else list(histories)
        for k, r in enumerate(rows):
            if seeds[k] is not None or self._rngs[r] is None:
                self._rngs[r], _ = seeding.np_random(seeds[k])
        obs, infos = self.core.reset_rows(rows, [self._rngs[r] for r in rows], histories)
        self._autoreset[rows] = False
        return obs, infos

    def step_rows(self, rows, actions):
        """Step `rows` with `actions` `[len(rows), 3]` (validated first) -> (obs list, rewards, terminated, truncated, infos)."""
        return self.core.step_rows(rows, actions)

    def _pack(self, infos_by_row: dict[int, dict]) -> dict:
        out: dict = {}
        for r in sorted(infos_by_row):
            out = self._add_info(out, infos_by_row[r], r)
        return out

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed=None, options=None):
        N = self.num_envs
        seeds = parse_seeds(seed, N)
        # the base class seeds the vector env's own np_random from an int only (a list raised there)
        super().reset(seed=int(seed) if _is_int(seed) else None)
        hists, mask = parse_options(options, N)
        rows = np.arange(N) if mask is None else np.flatnonzero(mask)
        if mask is not None and not mask.any():
            raise ValueError(f"reset: options['reset_mask'] must contain at least one True value (the envs to reset), "
                             f"got all False {mask.tolist()}; to reset nothing, do not call reset")
        if mask is not None and not self.core.started.all() and not mask.all():
            raise ValueError("reset: the first reset must reset every env (no reset_mask)")
        _, infos = self.reset_rows(rows, [seeds[r] for r in rows], [hists[r] for r in rows])
        return stack_obs(self.core.last_obs), self._pack(dict(zip(rows.tolist(), infos)))

    def step(self, actions):
        N = self.num_envs
        if not self.core.started.all():
            raise RuntimeError("step() before reset(): call reset() first")
        checked = self.core.check_actions(np.arange(N), actions)  # bad input fails before any state changes
        rewards = np.zeros(N)
        terminated = np.zeros(N, bool)
        truncated = np.zeros(N, bool)
        infos: dict[int, dict] = {}
        if self.autoreset_mode == AutoresetMode.NEXT_STEP and self._autoreset.any():
            reset = np.flatnonzero(self._autoreset)
            _, rinfos = self.reset_rows(reset)
            infos.update(zip(reset.tolist(), rinfos))
        stepped = np.flatnonzero(~np.isin(np.arange(N), list(infos)))
        if len(stepped):
            sub = tuple(c[stepped] for c in checked)
            _, r, te, tr, sinfos = self.core.step_rows(stepped, None, checked=sub)
            rewards[stepped], terminated[stepped], truncated[stepped] = r, te, tr
            infos.update(zip(stepped.tolist(), sinfos))
        done = terminated | truncated
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._autoreset = done.copy()
        elif self.autoreset_mode == AutoresetMode.SAME_STEP and done.any():
            rows = np.flatnonzero(done)
            final_obs = {int(r): self.core.last_obs[r] for r in rows}
            _, rinfos = self.reset_rows(rows)
            for r, ri in zip(rows.tolist(), rinfos):
                infos[r] = {**ri, "final_obs": final_obs[r], "final_info": infos[r]}
        return stack_obs(self.core.last_obs), rewards, terminated, truncated, self._pack(infos)

    def render(self):
        if self.render_mode is None or any(o is None for o in self.core.last_obs):
            return None
        from .render import render_bev

        return tuple(render_bev(o, self.lidar_to_ego) for o in self.core.last_obs)

    def close_extras(self, **kwargs):
        pass


def _split(kwargs):
    vec_keys = {"autoreset_mode", "render_mode"}
    return {k: v for k, v in kwargs.items() if k in vec_keys}, {k: v for k, v in kwargs.items() if k not in vec_keys}


def imagine_vector_entry_point(num_envs: int = 1, *, model=None, world_config=None, collision_threshold: float | None = None,
                               observed_collisions: bool | str = False, rerun=None, **kwargs) -> DrivingVectorEnv:
    """`gym.make_vec("ViDAR-Imagine-v0", num_envs=N, **kwargs)`: the `ImagineEnv` keywords, plus `autoreset_mode`."""
    from .imagine import build_imagine

    if rerun is not None:
        raise ValueError("the vector env does not render to Rerun; use a single env with render_mode='rerun'")
    sim, world_config = build_imagine(model, world_config, num_envs, collision_threshold, observed_collisions)
    vec, rest = _split(kwargs)
    return DrivingVectorEnv(sim, world_config=world_config, **vec, **rest)


def synthtown_vector_entry_point(num_envs: int = 1, *, world_config=None, grid=None, rerun=None, **kwargs) -> DrivingVectorEnv:
    """`gym.make_vec("SynthTown-v0", num_envs=N, **kwargs)`: N true-world rows (ray casts one after another)."""
    from .synthtown_env import build_truth

    if rerun is not None:
        raise ValueError("the vector env does not render to Rerun; use a single env with render_mode='rerun'")
    sim, world_config = build_truth(world_config, num_envs, grid)
    vec, rest = _split(kwargs)
    return DrivingVectorEnv(sim, world_config=world_config, **vec, **rest)

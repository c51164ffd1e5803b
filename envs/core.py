"""Machinery shared by both driving envs and their vector forms.

A *simulator* produces the LiDAR of B rows at once (`ImagineSimulator`: one
batched model forward; `TruthSimulator`: ray casts). `DrivingCore` holds the
per-row episode bookkeeping (scene draw, action check, pose, step counter,
reward, termination, info) on top of one simulator. The single envs are a core
with one row; the vector env is the same core with N rows, so a batched env
and N single envs run exactly the same code.
"""
from __future__ import annotations

import dataclasses
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vidar_world.clip import Clip
from vidar_world.geometry import KEYFRAME_DT, ForecastGrid, apply_action, se2_from_matrix

from . import spaces as S
from .rewards import CollisionTermination, ProgressReward, StepContext, bev_from_points

# Towns the envs draw scenes from by default, and clip indices per town. A seed
# picks (town, index) through the env's np_random, identically in both envs.
# The first towns of the dataset's "val" split (seeds 1_000_000 + i): never trained on.
DEFAULT_TOWN_SEEDS = (1_000_000, 1_000_001, 1_000_002, 1_000_003)
DEFAULT_NUM_SCENES = 256
DEFAULT_HORIZON = 6  # 6 x 0.5 s = 3 s, the paper's forecast horizon


@dataclass
class Frame:
    """Simulator output for b rows (one step or one reset)."""

    points: np.ndarray  # [b, N, 3] float32, each row's own current LiDAR frame
    valid: np.ndarray  # [b, N] bool
    collision: np.ndarray  # [b] bool: predicted (imagination) or true (SynthTown)
    collision_prob: np.ndarray  # [b] float
    occupancy: torch.Tensor | None = None  # [b, Z, H, W] logits (imagination only)


@dataclass
class SceneStart:
    """What the true world needs of a drawn clip: its poses `[H, 4, 4]`, H and meta (no images)."""

    ego_poses: np.ndarray
    num_history: int
    meta: dict


# ----------------------------------------------------------------------------- worlds and scenes
_WORLDS: "OrderedDict[tuple, Any]" = OrderedDict()
_MAX_WORLDS = 8  # an embree scene per town is built once and shared by every env of the process


def get_world(town_seed: int, world_config) -> Any:
    """The `SynthTown(town_seed, world_config)` of this process (cached, LRU of 8)."""
    from vidar_world.config_utils import to_dict
    from vidar_world.world.synthtown import SynthTown

    key = (int(town_seed), repr(to_dict(world_config)) if world_config is not None else None)
    if key in _WORLDS:
        _WORLDS.move_to_end(key)
        return _WORLDS[key]
    world = SynthTown(int(town_seed), world_config)
    _WORLDS[key] = world
    while len(_WORLDS) > _MAX_WORLDS:
        _WORLDS.popitem(last=False)
    return world


def default_world_config(image_size: tuple[int, int] | None = None, lidar: dict | None = None):
    """`WorldConfig()` with the cameras set to `image_size` `(h, w)` and optional LiDAR overrides."""
    from vidar_world.world.config import WorldConfig

    cfg = WorldConfig()
    if image_size is not None:
        cfg.camera = dataclasses.replace(cfg.camera, height=int(image_size[0]), width=int(image_size[1]))
    if lidar:
        cfg.lidar = dataclasses.replace(cfg.lidar, **lidar)
    return cfg


def as_world_config(world_config):
    """`None` | `WorldConfig` | dict -> `WorldConfig` (dicts through `from_dict`, unknown keys -> ValueError)."""
    from vidar_world.config_utils import from_dict
    from vidar_world.world.config import WorldConfig

    if world_config is None or isinstance(world_config, WorldConfig):
        return world_config
    if isinstance(world_config, dict):
        return from_dict(WorldConfig, world_config, "world_config")
    raise ValueError(f"world_config must be a WorldConfig, a dict or None, got {type(world_config).__name__}")


def check_history(clip, where: str = "options['history']") -> Clip:
    """A caller's history clip: a `Clip` whose fields pass `Clip.validate` -> the clip; else ValueError."""
    if not isinstance(clip, Clip):
        raise ValueError(f"{where}: expected a vidar_world.clip.Clip, got {type(clip).__name__}")
    try:
        clip.validate()
    except (ValueError, AttributeError, IndexError, TypeError) as e:
        raise ValueError(f"{where}: malformed clip: {e}") from None
    return clip


def check_town_seeds(town_seeds) -> tuple[int, ...]:
    """`town_seeds` as a non-empty tuple of non-negative ints, else ValueError naming the bad entry."""
    if isinstance(town_seeds, (str, bytes, dict)) or not hasattr(town_seeds, "__iter__"):
        raise ValueError(f"town_seeds must be a sequence of integer town seeds, e.g. (1_000_000, 1_000_001), "
                         f"got {type(town_seeds).__name__} {town_seeds!r:.80}")
    seeds = tuple(town_seeds)
    if not seeds:
        raise ValueError("town_seeds must not be empty")
    for i, s in enumerate(seeds):
        if isinstance(s, (bool, np.bool_)) or not isinstance(s, (int, np.integer)) or s < 0:
            raise ValueError(f"town_seeds[{i}] must be a non-negative integer town seed, got {type(s).__name__} {s!r:.80}")
    return tuple(int(s) for s in seeds)


def frame_time(start_time: float, k: int) -> float:
    """Time of frame k of a clip starting at `start_time`: SynthTown's formula, so replays are exact."""
    return float(start_time) + k * KEYFRAME_DT


def now_time(clip: Clip) -> float:
    """Time (s) of a clip's current frame H-1, from its meta `start_time` (0 if absent)."""
    return frame_time(clip.meta.get("start_time", 0.0), clip.num_history - 1)


# ----------------------------------------------------------------------------- the per-row core
class DrivingCore:
    """Episode logic of `num_envs` rows over one simulator (see the module docstring)."""

    def __init__(self, simulator, *, world_config, town_seeds, num_scenes: int, action_mode: str, horizon: int,
                 reward_fn=None, termination_fn=None, bev: bool = False, flat: bool = False):
        S.check_action_mode(action_mode)
        if not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise ValueError(f"horizon must be a positive integer (steps of 0.5 s), got {horizon!r}")
        town_seeds = check_town_seeds(town_seeds)
        if int(num_scenes) < 1:
            raise ValueError(f"num_scenes must be positive, got {num_scenes}")
        for name, fn in (("reward_fn", reward_fn), ("termination_fn", termination_fn)):
            if fn is not None and not callable(fn):
                raise ValueError(f"{name} must be callable (see vidar_world.envs.rewards), got {type(fn).__name__}")
        self.sim = simulator
        self.num_envs = simulator.num_envs
        self.world_config = world_config
        self.town_seeds = town_seeds
        self.num_scenes = int(num_scenes)
        self.action_mode = action_mode
        self.horizon = int(horizon)
        self.reward_fn = reward_fn or ProgressReward()
        self.termination_fn = termination_fn or CollisionTermination()
        self.bev = bool(bev)
        self.flat = bool(flat)
        B = self.num_envs
        self.t = np.zeros(B, np.int64)
        self.poses = np.tile(np.eye(4), (B, 1, 1))
        self.times = np.zeros(B)
        self.start_times = np.zeros(B)  # clip start time; frame k of the episode's clip is at frame_time(start, k)
        self.frame0 = np.zeros(B, np.int64)  # index H-1 of "now" in the clip
        self.worlds: list[Any] = [None] * B
        self.started = np.zeros(B, bool)
        self.ended = np.zeros(B, bool)  # the row's episode terminated or truncated at its last step
        self.last_obs: list[dict | None] = [None] * B
        self.last_info: list[dict] = [{} for _ in range(B)]
        self.last_reward = np.zeros(B)
        self.last_occupancy: list[torch.Tensor | None] = [None] * B

    # -- spaces
    def observation_space(self):
        bev_shape = (self.sim.grid.bev_size, self.sim.grid.bev_size) if self.bev else None
        return S.observation_space(self.sim.num_rays, self.sim.rig_shape, bev_shape, self.flat)

    def action_space(self):
        return S.action_space(self.action_mode)

    # -- observations
    def _observations(self, frame: Frame) -> list[dict[str, np.ndarray]]:
        bev = bev_from_points(frame.points, frame.valid, self.sim.grid, self.sim.lidar_to_ego) if self.bev else None
        return [S.make_observation(frame.points[i], frame.valid[i], self.sim.rig_shape, None if bev is None else bev[i],
                                   self.flat)
                for i in range(len(frame.points))]

    # -- reset
    def draw_clip(self, rng: np.random.Generator) -> tuple[Clip, Any]:
        """A SynthTown history clip from `rng`: town = town_seeds[rng.integers(...)], index = rng.integers(num_scenes)."""
        town = self.town_seeds[int(rng.integers(len(self.town_seeds)))]
        index = int(rng.integers(self.num_scenes))
        world = get_world(town, self.world_config)
        H = self.world_config.num_history if self.world_config else None
        if not getattr(self.sim, "needs_images", True):
            # the true world needs the start pose and time only: skip rendering the history cameras
            H = H or world.config.num_history
            poses, _, t0 = world.ego_trajectory(index, H)
            return SceneStart(poses, H, {"source": "synthtown", "town_seed": world.seed, "index": index,
                                         "start_time": t0}), world
        return world.clip(index, num_history=H, num_future=0), world

    def reset_rows(self, rows, rngs, histories) -> tuple[list[dict], list[dict]]:
        """Start new episodes in `rows` (one rng and one history clip or None per row)."""
        rows = np.asarray(rows, dtype=np.int64)
        clips, worlds = [], []
        for rng, hist in zip(rngs, histories):
            if hist is None:
                clip, world = self.draw_clip(rng)
            else:
                clip, world = self.sim.prepare_history(check_history(hist)), None
            clips.append(clip)
            worlds.append(world)
        frame = self.sim.start(rows, clips, worlds)
        obs = self._observations(frame)
        infos = []
        for k, r in enumerate(rows):
            c = clips[k]
            self.t[r] = 0
            self.poses[r] = np.asarray(c.ego_poses[c.num_history - 1], dtype=np.float64)
            self.start_times[r] = float(c.meta.get("start_time", 0.0))
            self.frame0[r] = c.num_history - 1
            self.times[r] = now_time(c)
            self.worlds[r] = worlds[k]
            self.started[r] = True
            self.ended[r] = False
            info = {
                "town_seed": int(c.meta.get("town_seed", -1)),
                "scene_index": int(c.meta.get("index", -1)),
                "ego_pose": se2_from_matrix(self.poses[r]).astype(np.float64),
                "time": float(self.times[r]),
            }
            self.last_obs[r], self.last_info[r], self.last_reward[r] = obs[k], info, 0.0
            self.last_occupancy[r] = None if frame.occupancy is None else frame.occupancy[k]
            infos.append(dict(info))
        return obs, infos

    # -- step
    def check_actions(self, rows, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows = np.asarray(rows, dtype=np.int64)
        if not self.started[rows].all():
            raise RuntimeError("step() before reset(): call reset() first")
        return S.process_actions(actions, self.action_mode, len(rows))

    def step_rows(self, rows, actions, checked=None):
        """One 0.5 s step of `rows` with `actions` `[b, 3]` (env units) -> obs list, rewards, terminated, truncated, infos."""
        rows = np.asarray(rows, dtype=np.int64)
        motion, clipped, requested = checked if checked is not None else self.check_actions(rows, actions)
        new_poses = np.stack([apply_action(self.poses[r], motion[k]) for k, r in enumerate(rows)]) if len(rows) else np.zeros((0, 4, 4))
        new_times = np.array([frame_time(self.start_times[r], self.frame0[r] + self.t[r] + 1) for r in rows])
        frame = self.sim.advance(rows, motion, new_poses, new_times, steps=self.t[rows] + 1)
        obs = self._observations(frame)
        rewards = np.zeros(len(rows))
        terminated = np.zeros(len(rows), bool)
        truncated = np.zeros(len(rows), bool)
        infos = []
        for k, r in enumerate(rows):
            self.t[r] += 1
            self.poses[r], self.times[r] = new_poses[k], new_times[k]
            occ = None if frame.occupancy is None else frame.occupancy[k]
            ctx = StepContext(
                step=int(self.t[r]), horizon=self.horizon, ego_motion=motion[k].copy(), ego_pose=self.poses[r].copy(),
                points=obs[k]["points"].reshape(-1, 3).copy(), valid=obs[k]["valid"].astype(bool), collision=bool(frame.collision[k]),
                collision_prob=float(frame.collision_prob[k]), occupancy=occ, grid=self.sim.grid,
                lidar_to_ego=self.sim.lidar_to_ego, imagined=self.sim.imagined,
            )
            out = self.reward_fn(ctx)
            if not (isinstance(out, tuple) and len(out) == 2 and isinstance(out[1], dict)):
                raise ValueError(f"reward_fn must return (reward, terms dict), got {type(out).__name__}: {out!r:.80}")
            reward, terms = out
            rewards[k] = float(reward)
            terminated[k] = bool(self.termination_fn(ctx))
            truncated[k] = (not terminated[k]) and self.t[r] >= self.horizon
            self.ended[r] = terminated[k] or truncated[k]
            info = {
                "step": int(self.t[r]),
                "ego_motion": motion[k].copy(),
                "action_clipped": bool(clipped[k]),
                "action_requested": requested[k].copy(),
                "ego_pose": se2_from_matrix(self.poses[r]).astype(np.float64),
                "time": float(self.times[r]),
                "collision": bool(frame.collision[k]),
                "collision_prob": float(frame.collision_prob[k]),
            }
            if self.sim.imagined:
                info["predicted_collision"] = bool(frame.collision[k])
            for name, value in terms.items():
                info[name] = float(value)
            self.last_obs[r], self.last_info[r], self.last_reward[r], self.last_occupancy[r] = obs[k], info, rewards[k], occ
            infos.append(dict(info))
        return obs, rewards, terminated, truncated, infos


def stack_obs(obs_list: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """List of observation dicts -> dict of stacked arrays `[b, ...]`."""
    return {k: np.stack([o[k] for o in obs_list]) for k in obs_list[0]}


def parse_options(options, num: int) -> tuple[list, np.ndarray | None]:
    """reset `options` -> (history clip or None per row, reset_mask or None).

    Known keys: ``"history"`` (a `Clip`, or a list of `num` clips / None for the
    vector env) and ``"reset_mask"`` (vector env, bool `[num]`).
    """
    if options is None:
        return [None] * num, None
    if not isinstance(options, dict):
        raise ValueError(f"reset options must be a dict, got {type(options).__name__}")
    unknown = sorted(set(options) - {"history", "reset_mask"})
    if unknown:
        raise ValueError(f"reset options: unknown key(s) {unknown}; known: ['history', 'reset_mask']")
    hist = options.get("history")
    if isinstance(hist, (list, tuple)):
        if len(hist) != num:
            raise ValueError(f"options['history']: expected {num} clips (one per env), got {len(hist)}")
        hists = list(hist)
    else:
        hists = [hist] * num
    mask = options.get("reset_mask")
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != (num,) or mask.dtype != np.bool_:
            raise ValueError(f"options['reset_mask']: expected a bool array of shape ({num},), got {mask.dtype} {mask.shape}")
    return hists, mask


class NotCopyable:
    """Mixin: pickling or copying an env raises a `TypeError` that says what to do instead.

    An env holds a live simulator (the world model and its BEV state, or embree scenes)
    that neither pickles nor copies; build another env instead.
    """

    def _not_copyable(self, *_):
        name = type(self).__name__
        spec = getattr(self, "spec", None)
        env_id = getattr(spec, "id", None) or "..."
        how = (f"gym.make_vec({env_id!r}, num_envs=N, ...)" if hasattr(self, "num_envs") else f"gym.make({env_id!r}, ...)")
        raise TypeError(
            f"{name} cannot be pickled or copied: it holds a live simulator (world model state or ray-casting scenes). "
            f"Build another env with {how}; for subprocess vector envs pass the env id or a constructor "
            f"(gym.make_vec(..., vectorization_mode='async')), not an env object")

    __reduce_ex__ = _not_copyable
    __reduce__ = _not_copyable
    __deepcopy__ = _not_copyable
    __copy__ = _not_copyable


class DrivingEnv(NotCopyable):
    """Mixin body of `ImagineEnv` and `SynthTownEnv` (both `gymnasium.Env`): one row of a `DrivingCore`."""

    metadata = {"render_modes": ["rgb_array", "rerun"], "render_fps": 2}

    def _setup(self, simulator, *, world_config, town_seeds, num_scenes, action_mode, horizon, reward_fn,
               termination_fn, bev, flat, render_mode, rerun):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.core = DrivingCore(simulator, world_config=world_config, town_seeds=town_seeds, num_scenes=num_scenes,
                                action_mode=action_mode, horizon=horizon, reward_fn=reward_fn,
                                termination_fn=termination_fn, bev=bev, flat=flat)
        self.observation_space = self.core.observation_space()
        self.action_space = self.core.action_space()
        self.render_mode = render_mode
        self.action_mode = action_mode
        self.horizon = int(horizon)
        self.lidar_to_ego = np.asarray(simulator.lidar_to_ego, dtype=np.float64).copy()  # [4, 4] LiDAR mount in the ego frame
        self.grid: ForecastGrid = simulator.grid
        from .render import RerunHook

        self._rerun = RerunHook(rerun, grid=self.grid) if render_mode == "rerun" else None

    @property
    def ego_pose(self) -> np.ndarray:
        """World-from-ego `[4, 4]` of the current frame."""
        return self.core.poses[0].copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        hists, mask = parse_options(options, 1)
        if mask is not None:
            raise ValueError("reset options: 'reset_mask' is for the vector env only")
        obs, infos = self.core.reset_rows([0], [self.np_random], hists)
        if self._rerun is not None:
            self._rerun.new_episode()
        return obs[0], infos[0]

    def step(self, action):
        if not self.core.started[0]:
            raise RuntimeError("step() before reset(): call reset() first")
        if self.core.ended[0]:
            raise RuntimeError(f"step() after the episode ended (terminated or truncated at step {int(self.core.t[0])}, "
                               f"horizon {self.horizon}): call reset() first")
        motion, clipped, requested = S.process_action(action, self.action_mode)
        checked = (motion[None], np.array([clipped]), requested[None])
        obs, rewards, terminated, truncated, infos = self.core.step_rows([0], None, checked=checked)
        return obs[0], float(rewards[0]), bool(terminated[0]), bool(truncated[0]), infos[0]

    def render(self):
        if self.render_mode is None or self.core.last_obs[0] is None:
            return None
        from .render import render_bev

        if self.render_mode == "rgb_array":
            return render_bev(self.core.last_obs[0], self.lidar_to_ego, title=self._render_title())
        self._rerun.log(self, 0)
        return None

    def _render_title(self) -> str:
        info = self.core.last_info[0]
        return f"{type(self).__name__} step {int(self.core.t[0])} r={self.core.last_reward[0]:+.2f}" + (
            " COLLISION" if info.get("collision") else "")

    def close(self):
        if getattr(self, "_rerun", None) is not None:
            self._rerun.close()
        super().close()

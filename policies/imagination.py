"""Planning in imagination while driving in the true world.

`CameraHistory` keeps the last H camera frames the ego saw in `SynthTown-v0`
(the clip's history at reset, then one `render_cameras` per step) and encodes
them with the ViDAR model into the BEV state "now". `ImaginationObjective`
turns that state into the planner's objective through the env's branching call
(`branch_rollout`: K sequences x T steps in one batch), so the planner sees only
what the model imagines from the cameras, never the true future.

With `observed_frames`, the objective also keeps the ego's own last true LiDAR sweeps
(`vidar_world.envs.observed.OwnSweeps`) and plans on the union of the imagined map and the returns that
stood still over them: the sweeps catch the poles the model's 1.6 m grid loses.

`TruthObjective` is the same interface over the true simulator (`truth.py`):
swap one for the other and the planner, its cost and its settings stay the same.
"""
from __future__ import annotations

import numpy as np
import torch

from vidar_world.envs.observed import OwnSweeps, check_frames
from vidar_world.geometry import ego_motion

from .costs import CostConfig, Footprint, OccupancyCost
from .rollouts import imagination_rollout, make_objective
from .truth import synthtown_rollout


def _env_now(env) -> tuple[np.ndarray, float]:
    """World-from-ego pose `[4, 4]` and time (s) of a `SynthTown-v0` env's current frame."""
    u = env.unwrapped
    return np.asarray(u.ego_pose, dtype=np.float64), float(u.core.times[0])


class CameraHistory:
    """The last `num_history` camera frames of the ego in a true-world env, encoded on demand."""

    def __init__(self, model, num_history: int = 2):
        self.model, self.num_history = model, int(num_history)
        cfg = getattr(model, "config", None) or getattr(model, "cfg")
        self.image_size = tuple(cfg.image_size)
        self.frames: list[tuple[np.ndarray, np.ndarray, float]] = []  # (images [6, h, w, 3], pose [4, 4], time)

    def start_episode(self, env, info: dict):
        """Seed the history with the reset clip's frames (same town seed and scene index as the env drew);
        returns that clip."""
        world = env.unwrapped.world
        if (world.config.camera.height, world.config.camera.width) != self.image_size:
            raise ValueError(f"CameraHistory: the env renders {world.config.camera.height}x{world.config.camera.width} "
                             f"images, the model expects {self.image_size}; build SynthTown-v0 with the model's world config")
        clip = world.clip(int(info["scene_index"]), num_history=self.num_history, num_future=0)
        st = float(clip.meta.get("start_time", 0.0))
        self.frames = [(clip.images[k], clip.ego_poses[k], st + 0.5 * k) for k in range(self.num_history)]
        return clip

    def observe(self, env) -> None:
        """Add the env's current frame if it is new (one camera render per step)."""
        pose, t = _env_now(env)
        if self.frames and abs(self.frames[-1][2] - t) < 1e-6:
            return
        images = env.unwrapped.world.render_cameras(pose, t)
        self.frames = (self.frames + [(images, pose, t)])[-self.num_history:]

    @torch.no_grad()
    def encode(self, env):
        """BEVState (batch 1) of the current history."""
        world = env.unwrapped.world
        imgs = np.stack([f[0] for f in self.frames])  # [H, 6, h, w, 3]
        poses = [f[1] for f in self.frames]
        hist = np.array([ego_motion(poses[k], poses[k + 1]) for k in range(len(poses) - 1)], np.float32).reshape(1, -1, 3)
        device = next(self.model.parameters()).device
        t = lambda x: torch.as_tensor(np.asarray(x, np.float32), device=device)[None]
        images = torch.from_numpy(imgs).permute(0, 1, 4, 2, 3).float().div_(255.0)[None].contiguous().to(device)
        return self.model.encode(images, t(world.intrinsics), t(world.cam_to_ego), t(world.lidar_to_ego),
                                 torch.as_tensor(hist, device=device))


class ImaginationObjective:
    """`make_objective(obs, env)` for `RecedingHorizon`: plan in the ViDAR model's imagination.

    `observed_frames` (None: off): also keep that many of the ego's true sweeps and plan on the union of the
    imagined map with the returns that stood still over them (`OwnSweeps`, within `observed_radius` m);
    with `observed_moving`, also with the objects that moved between the last two, carried on at their velocity;
    with `observed_free`, the imagined map counts only where the newest sweep did not see the cell empty.
    """

    def __init__(self, model, cost_cfg: CostConfig | None = None, footprint: Footprint | None = None, num_history: int = 2,
                 source: str = "points", calibration=None, observed_frames: int | None = None,
                 observed_radius: float = 0.5, observed_moving: bool = False, observed_free: bool = False):
        cfg = getattr(model, "config", None) or getattr(model, "cfg")
        self.model, self.grid, self.source, self.calibration = model, cfg.grid, source, calibration
        self.cost_cfg, self.footprint = cost_cfg or CostConfig(), footprint or Footprint()
        self.history = CameraHistory(model, num_history)
        self.observed_frames, self.observed_radius = observed_frames, float(observed_radius)
        self.observed_moving, self.observed_free = bool(observed_moving), bool(observed_free)
        if observed_frames is not None:
            check_frames(observed_frames)
        if observed_free and (observed_frames is None or source != "calibrated"):
            raise ValueError("ImaginationObjective: observed_free clears the calibrated map where the sweeps saw empty "
                             "cells; it needs observed_frames and source='calibrated'")
        self.observed: OwnSweeps | None = None
        self.cost = None

    def start_episode(self, env, info: dict) -> None:
        clip = self.history.start_episode(env, info)
        self.cost = OccupancyCost(self.grid, env.unwrapped.lidar_to_ego, self.cost_cfg, self.footprint)
        if self.observed_frames is not None:
            self.observed = OwnSweeps.of_clip(clip, self.grid, self.observed_frames, radius=self.observed_radius,
                                                   obstacle_z=self.cost_cfg.obstacle_z, moving=self.observed_moving)

    def observe(self, env) -> None:
        self.history.observe(env)
        if self.observed is not None:
            self.observed.add_env_frame(env)

    def rollout(self, env):
        """The rollout function the planner scores its sequences with, from the current history: the imagined map,
        with the sweeps' where `observed_frames` is set."""
        rollout = imagination_rollout(self.model, self.history.encode(env), self.source, calibration=self.calibration)
        return rollout if self.observed is None else _with_observed(rollout, self.observed, self.observed_free)

    def __call__(self, obs, env):
        self.observe(env)
        return make_objective(self.rollout(env), self.cost)


def _with_observed(rollout, observed: OwnSweeps, free: bool = False):
    """The rollout with the sweeps' returns or-ed into its map (`occupancy`: cell-wise max); with `free`, the
    rollout's map is first cleared where the newest sweep saw the cell empty."""

    def wrapped(actions):
        out = dict(rollout(actions))
        seen = observed.maps(actions)
        if out.get("occupancy") is None:  # a map of points or logits: on their device
            out["occupancy"] = seen.to(next((v.device for v in out.values() if torch.is_tensor(v)), seen.device))
            return out
        occ = out["occupancy"].float()
        if free:
            occ = occ * (1.0 - observed.free_maps(actions).to(occ.device))
        out["occupancy"] = torch.maximum(occ, seen.to(occ.device))
        return out

    return wrapped


class ObservedObjective:
    """`make_objective(obs, env)` for `RecedingHorizon`: plan on the ego's own standing-still returns alone, no
    model (`OwnSweeps`): the baseline that says what the imagined map adds. Unseen cells read as free."""

    def __init__(self, grid, cost_cfg: CostConfig | None = None, footprint: Footprint | None = None, frames: int = 3,
                 radius: float = 0.5, moving: bool = False):
        check_frames(frames)
        self.grid, self.cost_cfg, self.footprint = grid, cost_cfg or CostConfig(), footprint or Footprint()
        self.frames, self.radius, self.moving = int(frames), float(radius), bool(moving)
        self.observed: OwnSweeps | None = None
        self.cost = None

    def start_episode(self, env, info: dict) -> None:
        world = env.unwrapped.world
        clip = world.clip(int(info["scene_index"]), num_history=world.config.num_history, num_future=0)
        self.observed = OwnSweeps.of_clip(clip, self.grid, self.frames, radius=self.radius,
                                               obstacle_z=self.cost_cfg.obstacle_z, moving=self.moving)
        self.cost = OccupancyCost(self.grid, env.unwrapped.lidar_to_ego, self.cost_cfg, self.footprint)

    def observe(self, env) -> None:
        if self.observed is None:
            raise RuntimeError("ObservedObjective: start_episode(env, info) first (it reads the episode's history sweeps)")
        self.observed.add_env_frame(env)

    def __call__(self, obs, env):
        self.observe(env)
        return make_objective(lambda actions: {"occupancy": self.observed.maps(actions)}, self.cost)


class TruthObjective:
    """`make_objective(obs, env)` for `RecedingHorizon`: plan with the true SynthTown world (the upper bound)."""

    def __init__(self, grid, cost_cfg: CostConfig | None = None, footprint: Footprint | None = None, **rollout_kwargs):
        self.grid, self.cost_cfg, self.footprint, self.kw = grid, cost_cfg or CostConfig(), footprint or Footprint(), rollout_kwargs
        self.cost = None

    def start_episode(self, env, info: dict) -> None:
        self.cost = OccupancyCost(self.grid, env.unwrapped.lidar_to_ego, self.cost_cfg, self.footprint)

    def __call__(self, obs, env):
        pose, t = _env_now(env)
        return make_objective(synthtown_rollout(env.unwrapped.world, pose, t, self.grid, env.unwrapped.lidar_to_ego, **self.kw), self.cost)


__all__ = ["CameraHistory", "ImaginationObjective", "ObservedObjective", "TruthObjective"]

"""SynthTown-v0: the same spaces as ViDAR-Imagine-v0, with the ground truth by ray casting.

A seed draws the same (town, clip index) as in the imagined env, so a policy
trained in imagination can be scored here on the same scenes. Each step moves
the ego by the action (`geometry.apply_action`), advances the town's clock by
0.5 s (moving actors follow their scripted, ego-independent paths), ray-casts
the rig from the new pose and checks the ego footprint with `SynthTown.collides`.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from vidar_world.clip import Clip
from vidar_world.geometry import ForecastGrid

from .core import (DEFAULT_HORIZON, DEFAULT_NUM_SCENES, DEFAULT_TOWN_SEEDS, DrivingEnv, Frame, as_world_config,
                   default_world_config, get_world, now_time)


class TruthSimulator:
    """B rows of true LiDAR: SynthTown ray casts, one row after another."""

    imagined = False
    needs_images = False  # a drawn scene is its start pose and time (core.SceneStart)

    def __init__(self, world_config, num_envs: int, grid: ForecastGrid | None = None):
        from vidar_world.world.sensors import LidarRig

        self.world_config = world_config
        self.rig = LidarRig(world_config.lidar)
        self.num_envs = int(num_envs)
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be positive, got {num_envs}")
        self.num_rays = self.rig.num_rays
        self.rig_shape = tuple(self.rig.shape)
        self.lidar_to_ego = np.asarray(self.rig.lidar_to_ego, dtype=np.float64)
        self.grid = grid or ForecastGrid()
        self.worlds = [None] * self.num_envs

    def prepare_history(self, clip: Clip) -> Clip:
        if "town_seed" not in clip.meta:
            raise ValueError("options['history']: SynthTown-v0 can only continue a SynthTown clip "
                             "(clip.meta needs 'town_seed' and 'start_time')")
        return clip

    def _frame(self, rows, poses, times) -> Frame:
        b = len(rows)
        pts = np.zeros((b, self.num_rays, 3), np.float32)
        val = np.zeros((b, self.num_rays), bool)
        coll = np.zeros(b, bool)
        for k, r in enumerate(rows):
            world = self.worlds[r]
            pts[k], val[k] = world.render_lidar(poses[k], float(times[k]))
            coll[k] = bool(world.collides(poses[k], float(times[k])))
        return Frame(pts, val, coll, coll.astype(np.float64), None)

    def start(self, rows, clips, worlds) -> Frame:
        rows = np.asarray(rows, dtype=np.int64)
        for k, r in enumerate(rows):
            w = worlds[k]
            self.worlds[r] = w if w is not None else get_world(int(clips[k].meta["town_seed"]), self.world_config)
        poses = np.stack([c.ego_poses[c.num_history - 1] for c in clips]).astype(np.float64)
        times = np.array([now_time(c) for c in clips])
        f = self._frame(rows, poses, times)
        f.collision[:] = False  # a reset is never a collision step
        f.collision_prob[:] = 0.0
        return f

    def advance(self, rows, motions, poses, times, steps=None) -> Frame:  # steps: the imagined sim's; the truth needs none
        return self._frame(np.asarray(rows, dtype=np.int64), poses, times)


def build_truth(world_config, num_envs: int, grid=None):
    world_config = as_world_config(world_config) or default_world_config()
    return TruthSimulator(world_config, num_envs, grid), world_config


class SynthTownEnv(DrivingEnv, gym.Env):
    """``SynthTown-v0``. Same keywords as `ImagineEnv` minus the model ones, plus
    grid: the `ForecastGrid` of the "bev" image (pass the model's `config.grid` to match
    the imagined env's BEV shape; default `ForecastGrid()`).
    The default world config is `WorldConfig()`; pass the imagined env's to compare on one rig.
    """

    def __init__(self, world_config=None, *, town_seeds=DEFAULT_TOWN_SEEDS, num_scenes: int = DEFAULT_NUM_SCENES,
                 horizon: int = DEFAULT_HORIZON, action_mode: str = "normalized", reward_fn=None, termination_fn=None,
                 bev: bool = False, flat: bool = False, grid: ForecastGrid | None = None, render_mode: str | None = None,
                 rerun: dict | None = None):
        sim, world_config = build_truth(world_config, 1, grid)
        self._setup(sim, world_config=world_config, town_seeds=town_seeds, num_scenes=num_scenes,
                    action_mode=action_mode, horizon=horizon, reward_fn=reward_fn, termination_fn=termination_fn,
                    bev=bev, flat=flat, render_mode=render_mode, rerun=rerun)

    @property
    def world(self):
        """The `SynthTown` of the current episode."""
        return self.core.sim.worlds[0]

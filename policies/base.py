"""Shared parts of the sampling planners (CEM, MPPI) and the policy interface.

A planner searches action sequences `[T, 3]` in ego-motion units
`(dx, dy, dyaw)` per 0.5 s, inside `[low, high]` (default: the shared
kinematic bounds `EGO_MOTION_LOW/HIGH` with no reversing). Each iteration
draws K sequences from a Gaussian around the current mean, clamps them to the
bounds and scores all of them with **one** call of the objective
`actions [K, T, 3] -> (costs [K], terms)` (one batched rollout). Randomness
comes only from the planner's own `torch.Generator`, so the same seed and the
same objective give the same plan.

Policies (`act(obs, env=None) -> action [3]` in ego-motion units) are what
`examples/mbrl_rollouts.py` drives an env with; `RecedingHorizon` turns a
planner plus an objective factory into one (plan T steps, execute the first,
warm-start the next plan with the rest).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from vidar_world.geometry import EGO_MOTION_HIGH, EGO_MOTION_LOW


@dataclass
class PlannerConfig:
    horizon: int = 6  # T steps of 0.5 s
    num_samples: int = 64  # K sequences per iteration (one batched rollout)
    iterations: int = 3
    num_elites: int = 8  # CEM
    temperature: float = 2.0  # MPPI, in cost units
    init_std: tuple[float, float, float] = (2.5, 0.6, 0.2)
    min_std: tuple[float, float, float] = (0.3, 0.05, 0.02)
    momentum: float = 0.1  # CEM: share of the old mean/std kept per iteration
    nominal: tuple[float, float, float] = (4.0, 0.0, 0.0)  # initial mean action (4 m per 0.5 s = 8 m/s)
    low: tuple[float, float, float] = (0.0, float(EGO_MOTION_LOW[1]), float(EGO_MOTION_LOW[2]))
    # dx up to 7 m per step = 14 m/s, SynthTown's ego top speed: faster motion is outside what the model saw
    high: tuple[float, float, float] = (7.0, float(EGO_MOTION_HIGH[1]), float(EGO_MOTION_HIGH[2]))
    include_mean: bool = True  # sample 0 is the current mean (never worse than the warm start)
    include_stop: bool = True  # sample 1 is standing still (a safe fallback when everything ahead is blocked)
    # Further anchors: the mean's path (its dy, dyaw) driven at each of these constant speeds dx (m per step).
    # Random samples with a 2.5 m spread rarely hold one speed for T steps, so without them a cautious
    # cost finds "slow everywhere" and standing still, not the fastest speed whose risk it accepts.
    anchor_speeds: tuple[float, ...] = ()
    seed: int = 0

    def __post_init__(self):
        for name in ("horizon", "num_samples", "iterations", "num_elites"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"PlannerConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.num_elites > self.num_samples:
            raise ValueError(f"PlannerConfig.num_elites={self.num_elites} exceeds num_samples={self.num_samples}")
        if self.temperature <= 0:
            raise ValueError(f"PlannerConfig.temperature must be > 0, got {self.temperature}")
        if not 0 <= self.momentum < 1:
            raise ValueError(f"PlannerConfig.momentum must be in [0, 1), got {self.momentum}")
        anchors = int(self.include_mean) + int(self.include_stop) + len(self.anchor_speeds)
        if anchors > self.num_samples:
            raise ValueError(f"PlannerConfig: {anchors} anchor sequences (mean, stop, anchor_speeds) exceed num_samples={self.num_samples}")
        if any(not np.isfinite(v) or v < 0 for v in self.anchor_speeds):
            raise ValueError(f"PlannerConfig.anchor_speeds must be finite speeds >= 0, got {self.anchor_speeds}")
        for name in ("init_std", "min_std", "nominal", "low", "high"):
            if len(getattr(self, name)) != 3:
                raise ValueError(f"PlannerConfig.{name} must have 3 entries (dx, dy, dyaw), got {getattr(self, name)}")
        low, high = np.asarray(self.low, float), np.asarray(self.high, float)
        if np.any(low < EGO_MOTION_LOW - 1e-9) or np.any(high > EGO_MOTION_HIGH + 1e-9) or np.any(low > high):
            raise ValueError(
                f"PlannerConfig: bounds low={list(self.low)} high={list(self.high)} must satisfy "
                f"EGO_MOTION_LOW={EGO_MOTION_LOW.tolist()} <= low <= high <= EGO_MOTION_HIGH={EGO_MOTION_HIGH.tolist()}"
            )


@dataclass
class PlanResult:
    actions: np.ndarray  # [T, 3] the chosen sequence, ego-motion units
    cost: float  # its cost
    terms: dict = field(default_factory=dict)  # its cost terms (floats)
    mean: np.ndarray | None = None  # [T, 3] final sampling mean (the warm start of the next plan)
    evaluations: int = 0  # sequences scored
    seconds: float = 0.0  # wall time of plan()


class SamplingPlanner:
    """Base of CEM and MPPI: sampling, bounds, warm start, bookkeeping. Subclasses define `_update`."""

    def __init__(self, cfg: PlannerConfig | None = None):
        self.cfg = cfg or PlannerConfig()
        self.low = torch.tensor(self.cfg.low, dtype=torch.float32)
        self.high = torch.tensor(self.cfg.high, dtype=torch.float32)
        self.reset(self.cfg.seed)

    def reset(self, seed: int | None = None) -> None:
        """Forget the warm start; reseed the generator (default: the config's seed)."""
        self.generator = torch.Generator().manual_seed(int(self.cfg.seed if seed is None else seed))
        self.warm: torch.Tensor | None = None

    def nominal(self) -> torch.Tensor:
        T = self.cfg.horizon
        return torch.tensor(self.cfg.nominal, dtype=torch.float32).clamp(self.low, self.high).expand(T, 3).clone()

    def clamp(self, actions: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(actions, self.high), self.low)

    def sample(self, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        """`[K, T, 3]` clamped samples around `mean [T, 3]` with `std [T, 3]`; the first rows are the anchors."""
        K, T = self.cfg.num_samples, self.cfg.horizon
        noise = torch.randn((K, T, 3), generator=self.generator)
        samples = self.clamp(mean + std * noise)
        anchors = ([mean] if self.cfg.include_mean else []) + ([torch.zeros(T, 3)] if self.cfg.include_stop else [])
        for v in self.cfg.anchor_speeds:  # the mean's path at speed v
            anchors.append(torch.cat([torch.full((T, 1), float(v)), mean[:, 1:]], 1))
        if anchors:  # PlannerConfig checks that they fit in K
            samples[: len(anchors)] = self.clamp(torch.stack(anchors))
        return samples

    def _update(self, samples, costs, mean, std):  # -> (mean, std)
        raise NotImplementedError

    def _final(self, mean, best):  # -> the sequence to return
        return best

    def plan(self, objective: Callable, init: torch.Tensor | np.ndarray | None = None) -> PlanResult:
        """Search `[T, 3]` sequences minimising `objective`; `init` (or the warm start, or the nominal) seeds the mean."""
        t0 = time.perf_counter()
        cfg = self.cfg
        mean = torch.as_tensor(init, dtype=torch.float32).clone() if init is not None else (
            self.warm.clone() if self.warm is not None else self.nominal())
        if mean.shape != (cfg.horizon, 3):
            raise ValueError(f"plan: init must be [T={cfg.horizon}, 3], got {tuple(mean.shape)}")
        std = torch.tensor(cfg.init_std, dtype=torch.float32).expand(cfg.horizon, 3).clone()
        best, best_cost, best_terms, evals = None, float("inf"), {}, 0
        for _ in range(cfg.iterations):
            samples = self.sample(mean, std)
            costs, terms = objective(samples)
            costs = torch.as_tensor(costs, dtype=torch.float32)
            if costs.shape != (cfg.num_samples,):
                raise ValueError(f"objective returned costs of shape {tuple(costs.shape)}, expected [{cfg.num_samples}]")
            costs = torch.nan_to_num(costs, nan=float("inf"))
            evals += cfg.num_samples
            k = int(torch.argmin(costs))
            if float(costs[k]) < best_cost:
                best, best_cost = samples[k].clone(), float(costs[k])
                best_terms = {n: float(v[k]) for n, v in terms.items()}
            mean, std = self._update(samples, costs, mean, std)
        chosen = self._final(mean, best)
        # warm start: shift by one step, repeat the last action
        self.warm = torch.cat([chosen[1:], chosen[-1:]], 0).clone()
        return PlanResult(chosen.numpy().astype(np.float64), best_cost if chosen is best else float("nan"), best_terms,
                          mean.numpy().astype(np.float64), evals, time.perf_counter() - t0)


class Policy:
    """`act(obs, env=None) -> np.ndarray [3]` ego-motion `(dx, dy, dyaw)`; `reset(seed)` between episodes."""

    name = "policy"

    def reset(self, seed: int | None = None) -> None:
        pass

    def start_episode(self, env, info: dict) -> None:
        """Called after `env.reset` with its info (planners seed their history here)."""

    def act(self, obs: dict, env=None) -> np.ndarray:
        raise NotImplementedError


class RecedingHorizon(Policy):
    """Model-predictive control with a sampling planner.

    `make_objective(obs, env) -> objective` builds the objective from the current
    situation (for imagination: encode the current camera history; for the true
    simulator: the env's world, pose and time). Each `act` plans T steps and
    returns the first action; the rest warm-starts the next plan. With
    `replan_every = n` the first n actions of a plan are executed before the
    next plan (n times cheaper; the camera history is still recorded every step).
    """

    def __init__(self, planner: SamplingPlanner, make_objective: Callable, name: str = "planner", replan_every: int = 1):
        if int(replan_every) < 1 or int(replan_every) > planner.cfg.horizon:
            raise ValueError(f"RecedingHorizon: replan_every must be in [1, horizon={planner.cfg.horizon}], got {replan_every}")
        self.planner, self.make_objective, self.name = planner, make_objective, name
        self.replan_every = int(replan_every)
        self.last: PlanResult | None = None
        self.plan_seconds: list[float] = []
        self._queue: list[np.ndarray] = []

    def reset(self, seed: int | None = None) -> None:
        self.planner.reset(seed)
        self.last = None
        self._queue = []

    def start_episode(self, env, info: dict) -> None:
        if hasattr(self.make_objective, "start_episode"):
            self.make_objective.start_episode(env, info)

    def act(self, obs: dict, env=None) -> np.ndarray:
        if hasattr(self.make_objective, "observe"):  # e.g. record this step's cameras, planned or not
            self.make_objective.observe(env)
        if self._queue:  # replan_every > 1: keep executing the last plan
            return self._queue.pop(0)
        t0 = time.perf_counter()
        objective = self.make_objective(obs, env)
        self.last = self.planner.plan(objective)
        self.plan_seconds.append(time.perf_counter() - t0)
        if self.replan_every > 1:
            self._queue = [a.copy() for a in self.last.actions[1:self.replan_every]]
            # the warm start must begin after the executed actions
            w = self.planner.warm
            self.planner.warm = torch.cat([w[self.replan_every - 1:], w[-1:].expand(self.replan_every - 1, 3)], 0)
        return self.last.actions[0].copy()

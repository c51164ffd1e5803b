"""Policies and planners (installed as vidar_world.policies).

- `scripted`: constant / left / straight / right actions, lane keeping from the cloud.
- `costs`: the planning cost from a BEV obstacle map (from logits or point clouds).
- `rollouts`: rollout functions (imagination via the env's `branch_rollout`,
  the true SynthTown simulator, an analytic box world) and `make_objective`.
- `truth`: the true SynthTown simulator as the planner's model (the upper bound).
- `cem`, `mppi`: sampling planners over ego-motion sequences `[K, T, 3]`,
  one batched rollout per iteration; `base.RecedingHorizon` makes one an MPC policy.
- `imagination`: objectives for driving the true world while planning in the model
  (`ImaginationObjective`) or in the true simulator (`TruthObjective`).
- `learned`: sector features and a stable-baselines3 policy wrapper (PPO trained in imagination).
"""
from .base import PlannerConfig, PlanResult, Policy, RecedingHorizon, SamplingPlanner
from .cem import CEMPlanner
from .costs import CostConfig, Footprint, OccupancyCost, occupancy_from_logits, occupancy_from_points
from .mppi import MPPIPlanner
from .rollouts import Box, BoxWorld, imagination_rollout, make_objective, simulator_rollout
from .scripted import ConstantPolicy, LaneKeepingPolicy, left, right, straight
from .truth import synthtown_rollout

__all__ = [
    "PlannerConfig", "PlanResult", "Policy", "RecedingHorizon", "SamplingPlanner", "CEMPlanner", "MPPIPlanner",
    "CostConfig", "Footprint", "OccupancyCost", "occupancy_from_logits", "occupancy_from_points",
    "Box", "BoxWorld", "imagination_rollout", "make_objective", "simulator_rollout",
    "ConstantPolicy", "LaneKeepingPolicy", "left", "right", "straight", "synthtown_rollout",
]

"""Cross-entropy method over ego-motion sequences `[T, 3]` (see base.py for the loop).

Per iteration: K clamped Gaussian samples, one batched objective call, the
`num_elites` cheapest refit the mean and std (with `momentum` of the old
ones kept, and `min_std` as a floor). Returns the cheapest sequence seen in
any iteration, not the last mean: with 2-3 iterations the mean of the elites
can straddle an obstacle (half the elites pass left, half right).
"""
from __future__ import annotations

import torch

from .base import PlannerConfig, SamplingPlanner


class CEMPlanner(SamplingPlanner):
    def _update(self, samples: torch.Tensor, costs: torch.Tensor, mean: torch.Tensor, std: torch.Tensor):
        """`samples [K, T, 3]`, `costs [K]` -> new `(mean [T, 3], std [T, 3])`."""
        cfg = self.cfg
        # stable tie-break (torch.topk's order among equal costs is unspecified)
        idx = torch.argsort(costs, stable=True)[: cfg.num_elites]
        elites = samples[idx]
        m = cfg.momentum
        new_mean = m * mean + (1 - m) * elites.mean(0)
        new_std = m * std + (1 - m) * elites.std(0, unbiased=False)
        return new_mean, torch.maximum(new_std, torch.tensor(cfg.min_std, dtype=torch.float32))


__all__ = ["CEMPlanner", "PlannerConfig"]

"""Model-predictive path integral control over ego-motion sequences `[T, 3]`.

Per iteration: K clamped Gaussian samples around the mean (fixed std, as MPPI
does), one batched objective call, then the mean becomes the exponentially
weighted average `sum_k w_k a_k` with `w = softmax(-(c - min c) / temperature)`.
Returns that mean (the MPPI control), clamped to the bounds.
"""
from __future__ import annotations

import torch

from .base import PlannerConfig, SamplingPlanner


def mppi_weights(costs: torch.Tensor, temperature: float) -> torch.Tensor:
    """`costs [K]` -> weights `[K]` summing to 1; infinite costs get weight 0."""
    c = torch.as_tensor(costs, dtype=torch.float32)
    finite = torch.isfinite(c)
    if not finite.any():
        return torch.full_like(c, 1.0 / c.numel())
    z = torch.where(finite, -(c - c[finite].min()) / temperature, torch.tensor(float("-inf")))
    return torch.softmax(z, dim=0)


class MPPIPlanner(SamplingPlanner):
    def _update(self, samples: torch.Tensor, costs: torch.Tensor, mean: torch.Tensor, std: torch.Tensor):
        w = mppi_weights(costs, self.cfg.temperature)
        return (w[:, None, None] * samples).sum(0), std

    def _final(self, mean: torch.Tensor, best: torch.Tensor) -> torch.Tensor:
        return self.clamp(mean)


__all__ = ["MPPIPlanner", "PlannerConfig", "mppi_weights"]

"""Training clips whose future was driven differently: SynthTown renders the truth of any action sequence.

A logged drive mostly keeps its lane, so in logged data the action and the scene go together (the ego
turns where the road turns) and a model can forecast well without reading its action at all. A world
model that planners query with turns the log never drove must learn what the action does. SynthTown can
render the true future of any ego-motion from a clip's "now" (`SynthTown.true_future`: same town, same
moving cars at the same times), so a share of the training clips get a counterfactual future:

    speed   the last history step's dx times U(0.6, 1.2), reached linearly over the future steps
    yaw     a constant yaw rate U(-0.15, 0.15) rad per 0.5 s step (evaluate's turns use +-0.12), at most
            the mean dx / 6 m (a car does not turn on the spot: at least a 6 m radius when slow)
    dy      0 (the ego is a car: no side-slip)

`CounterfactualClips(ds, share, seed)` wraps a `SynthTownDataset`. Whether item i is counterfactual, and
its actions, are a pure function of (seed, i), so every epoch, worker and resume sees the same clip.
The history (cameras, LiDAR, history actions) is the logged one; only the future actions and the future
LiDAR change. A drive whose ego box hits a building, pole, tree or car at a future keyframe is redrawn (up to
`TRIES` draws, then the clip keeps its logged future): the LiDAR from inside an obstacle is no target.
Cost: one town build when the worker's town LRU misses (0.5 s) plus F LiDAR frames (8 ms each), in the
DataLoader workers.
"""
from __future__ import annotations

import numpy as np
from torch.utils.data import Dataset

from vidar_world.clip import Clip
from vidar_world.geometry import EGO_MOTION_HIGH

SPEED_FACTOR = (0.6, 1.2)
YAW_RATE = 0.15  # rad per step, either way
MIN_TURN_RADIUS = 6.0  # m
TRIES = 4


def random_drive(clip: Clip, rng: np.random.Generator) -> np.ndarray:
    """A random plausible drive from the clip's now: `[F, 3]` float32 (see the module docstring)."""
    F = clip.num_future
    dx0 = float(np.clip(clip.current_speed(), 0.0, EGO_MOTION_HIGH[0]))
    target = float(np.clip(dx0 * rng.uniform(*SPEED_FACTOR), 0.0, EGO_MOTION_HIGH[0]))
    dx = dx0 + (target - dx0) * np.arange(1, F + 1) / F
    yaw = rng.uniform(-1.0, 1.0) * min(YAW_RATE, float(dx.mean()) / MIN_TURN_RADIUS)
    return np.stack([dx, np.zeros(F), np.full(F, yaw)], axis=1).astype(np.float32)


def drive_collides(town, clip: Clip, actions: np.ndarray) -> bool:
    """Does the ego box hit anything at one of the future keyframes of driving `actions` from the clip's now?"""
    return any(town.collides(pose, t) for pose, t in town.drive(clip, actions))


class CounterfactualClips(Dataset):
    """A `SynthTownDataset` whose items are counterfactual drives with probability `share` (fixed per item)."""

    def __init__(self, base, share: float, seed: int = 0):
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"CounterfactualClips: share must lie in [0, 1], got {share}")
        if not hasattr(base, "town"):
            raise ValueError(f"CounterfactualClips: counterfactual futures need SynthTown clips (a dataset with "
                             f".town(seed)), got {type(base).__name__}")
        self.base, self.share, self.seed = base, float(share), int(seed)

    def __len__(self) -> int:
        return len(self.base)

    def is_counterfactual(self, item: int) -> bool:
        return bool(self._rng(item).uniform() < self.share)

    def _rng(self, item: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, 7919, int(item)])  # 7919: apart from the other streams of `seed`

    def __getitem__(self, item: int) -> Clip:
        clip = self.base[item]
        rng = self._rng(item)
        if not rng.uniform() < self.share:
            return clip
        town = self.base.town(int(clip.meta["town_seed"]))
        for _ in range(TRIES):
            acts = random_drive(clip, rng)
            if not drive_collides(town, clip, acts):
                points, valid = town.true_future(clip, acts)
                return clip.with_future(acts, points, valid)
        return clip

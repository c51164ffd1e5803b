"""Does the imagined env predict the collisions the true world has?

Drives the same constant action in ViDAR-Imagine-v0 (the shipped checkpoint) and in
SynthTown-v0 for the same seeds, and prints, per episode, the step of the first
predicted and of the first true collision. The default reward's collision flag is
`sigmoid(logit) > collision_threshold` over the ego footprint; this shows how that
uncalibrated score behaves for a checkpoint (tune `collision_threshold` with it).

    python examples/collision_agreement.py --episodes 6 --dx 5
"""
from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import vidar_world  # noqa: F401  (registers the ids)


def first_collision(env, seed: int, action: np.ndarray, horizon: int) -> tuple[int | None, float]:
    """Step of the first collision flag (None if none) and the largest collision score seen."""
    env.reset(seed=seed)
    worst = 0.0
    for t in range(horizon):
        _, _, terminated, truncated, info = env.step(action)
        worst = max(worst, float(info.get("collision_prob", float(info["collision"]))))
        if info["collision"] or info.get("predicted_collision", False):
            return t + 1, worst
        if terminated or truncated:
            break
    return None, worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--dx", type=float, default=5.0, help="metres forward per 0.5 s step")
    ap.add_argument("--horizon", type=int, default=6)
    ap.add_argument("--collision-threshold", type=float, default=0.5)
    args = ap.parse_args()
    action = np.array([args.dx, 0.0, 0.0])
    imagined = gym.make("ViDAR-Imagine-v0", action_mode="ego_motion", collision_threshold=args.collision_threshold)
    true = gym.make("SynthTown-v0", action_mode="ego_motion")
    print("| seed | first predicted collision (step) | max collision score | first true collision (step) |")
    print("|---|---|---|---|")
    agree = 0
    for seed in range(args.episodes):
        p, score = first_collision(imagined, seed, action, args.horizon)
        q, _ = first_collision(true, seed, action, args.horizon)
        agree += (p is None) == (q is None)
        print(f"| {seed} | {p or '-'} | {score:.2f} | {q or '-'} |")
    print(f"\nepisodes where imagination and truth agree on whether a collision happens: {agree}/{args.episodes}")


if __name__ == "__main__":
    main()

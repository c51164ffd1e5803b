"""How right are the column BCE's targets? `losses.seen_obstacle_map` of true sweeps against SynthTown's obstacle boxes.

    .venv/bin/python benchmarks/occupancy_targets.py --clips 8

The column BCE (`ModelConfig.occupancy_weight`, docs/model.md) labels a BEV column 1 where the true sweep has a
return in the obstacle band and 0 where that sweep's rays crossed it, from the sweep alone. Here those labels
are checked against the obstacle map SynthTown knows (`policies.truth.synthtown_rollout`: buildings, poles, trunks
and cars as boxes, their interiors included) for clips of the envs' default towns along their logged futures:
how many 1-labels lie in a box, how many 0-labels do not, and how much of the box map the labels cover.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clips", type=int, default=8)
    ap.add_argument("--steps", type=int, default=6, help="future sweeps per clip")
    ap.add_argument("--range", type=float, default=20.0, help="metres from the LiDAR (ModelConfig.occupancy_range)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.clips < 1 or args.steps < 1 or args.range <= 0:
        ap.error("--clips, --steps and --range must be positive")

    from vidar_world.checkpoints import DEFAULT_CHECKPOINT, load_model
    from vidar_world.demo import world_config_of_checkpoint
    from vidar_world.envs.core import DEFAULT_TOWN_SEEDS, default_world_config, get_world
    from vidar_world.model.losses import seen_obstacle_map
    from vidar_world.policies.calibration import near_mask
    from vidar_world.policies.truth import synthtown_rollout

    t0 = time.perf_counter()
    grid = load_model(DEFAULT_CHECKPOINT).config.grid
    wc = world_config_of_checkpoint(DEFAULT_CHECKPOINT) or default_world_config()  # the shipped model's world
    near = near_mask(grid, args.range)
    rng = np.random.default_rng(args.seed)
    n = {"one_in_box": 0, "one": 0, "zero_in_box": 0, "zero": 0, "box": 0, "box_labelled_one": 0, "cells": 0}
    for i in range(args.clips):
        world = get_world(DEFAULT_TOWN_SEEDS[i % len(DEFAULT_TOWN_SEEDS)], wc)
        clip = world.clip(int(rng.integers(256)), num_history=2, num_future=args.steps)
        acts = torch.as_tensor(np.asarray(clip.future_actions[: args.steps]), dtype=torch.float32)[None]
        now = clip.now
        box = synthtown_rollout(world, clip.ego_poses[clip.num_history - 1], now, grid, world.lidar_to_ego,
                                exact_collision=False)(acts)["occupancy"][0] > 0.5
        L = torch.as_tensor(np.asarray(world.lidar_to_ego), dtype=torch.float32)[None].expand(args.steps, 4, 4)
        target, labelled = seen_obstacle_map(torch.as_tensor(np.asarray(clip.future_points[: args.steps])),
                                             torch.as_tensor(np.asarray(clip.future_valid[: args.steps])), L, grid,
                                             max_range=args.range)
        for t in range(args.steps):
            y, lab, b = target[t][near] > 0.5, labelled[t][near], box[t][near]
            n["one"] += int((y & lab).sum())
            n["one_in_box"] += int((y & lab & b).sum())
            n["zero"] += int((~y & lab).sum())
            n["zero_in_box"] += int((~y & lab & b).sum())
            n["box"] += int(b.sum())
            n["box_labelled_one"] += int((b & y & lab).sum())
            n["cells"] += int(near.sum())
    share = lambda a, b: a / max(b, 1)
    print(f"Column BCE targets of {args.clips} clips x {args.steps} true sweeps (default towns, logged futures), "
          f"columns within {args.range:g} m, against SynthTown's obstacle boxes:\n")
    print("| labels | columns | share of all | in an obstacle box |\n|---|---:|---:|---:|")
    print(f"| 1 (a band return) | {n['one']} | {share(n['one'], n['cells']):.1%} | {share(n['one_in_box'], n['one']):.1%} |")
    print(f"| 0 (seen free) | {n['zero']} | {share(n['zero'], n['cells']):.1%} | {share(n['zero_in_box'], n['zero']):.2%} |")
    print(f"\nBox columns labelled 1: {share(n['box_labelled_one'], n['box']):.1%} of {n['box']} (the rest are interiors, "
          f"occluded faces and columns behind obstacles, left unlabelled). {time.perf_counter() - t0:.0f} s.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

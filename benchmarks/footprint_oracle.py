"""Would a perfect occupancy map end the true drives? The env's collision rule applied to the true sweep itself.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/footprint_oracle.py --clips 16 --grids 64 128 \\
        --out docs/results/footprint_oracle.md

`ViDAR-Imagine-v0` flags a predicted collision when the occupancy in any voxel the ego box touches
(`envs.rewards.footprint_indices`: every BEV cell the 4.5 x 1.9 m box overlaps, the height bins 0.3-1.8 m
above the ground) is high. Here the occupancy is the truth's: a voxel is occupied where the true LiDAR sweep
of that future step has a return. For the test clips of `vidar-world evaluate` (the same clips, the logged
drives and the never-driven left / right turns) the table counts the drives on which that rule fires at some
step, and how many of them the world does not collide on (`SynthTown.collides` along `SynthTown.drive`). A
false flag here is the grid's and the rule's, not the model's: no model whose map matches the true returns on that
grid could avoid it (a map of what the LiDAR does not see could only fire more). A drive counts as flagged when the
rule fires at some step, as `evaluate` counts the model's. The last
column applies the box itself (a return inside the 4.5 x 1.9 m box, `envs.rewards.points_in_footprint`).
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np


def fires(points: np.ndarray, valid: np.ndarray, footprint: set, grid) -> bool:
    """Does a return of `points [N, 3]` (LiDAR frame, `valid [N]`) fall in a voxel of `footprint` (flat indices)?"""
    p = np.asarray(points, np.float64)[np.asarray(valid, bool)]
    i = np.floor((p[:, 0] + grid.xy_range) / grid.cell_xy).astype(np.int64)
    j = np.floor((p[:, 1] + grid.xy_range) / grid.cell_xy).astype(np.int64)
    k = np.floor((p[:, 2] - grid.z_min) / grid.cell_z).astype(np.int64)
    ok = (i >= 0) & (i < grid.bev_size) & (j >= 0) & (j < grid.bev_size) & (k >= 0) & (k < grid.z_bins)
    flat = (k[ok] * grid.bev_size + i[ok]) * grid.bev_size + j[ok]
    return bool(np.isin(flat, np.fromiter(footprint, np.int64)).any())


def table(counts: dict, sizes: list[int], grid) -> list[str]:
    """Markdown rows from `counts[mode] = {"drives", "true", "cells": {S: (fires, false)}, "box": (fires, false)}`."""
    head = ["| actions | drives | truly collide |"
            + "".join(f" {2 * grid.xy_range / s:.1f} m cells: rule fires / of them false |" for s in sizes)
            + " return inside the box itself: fires / false |",
            "|---|---:|---:|" + "---:|" * (len(sizes) + 1)]
    rows = [f"| {mode} | {c['drives']} | {c['true']} |" + "".join(f" {c['cells'][s][0]} / {c['cells'][s][1]} |" for s in sizes)
            + f" {c['box'][0]} / {c['box'][1]} |" for mode, c in counts.items()]
    return head + rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clips", type=int, default=16, help="test clips (evaluate's first N)")
    ap.add_argument("--grids", nargs="+", type=int, default=[64, 128], help="BEV cells per side over the same volume")
    ap.add_argument("--history", type=int, default=6,
                    help="history frames of the clips (evaluate draws its clips with its longest history, 6 by default)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--cache-dir", default="cache")
    ap.add_argument("--out", default=None, help="also write the table to this Markdown file")
    args = ap.parse_args(argv)
    if args.clips < 1 or min(args.grids) < 1 or args.history < 1:
        ap.error("--clips, --grids and --history must be positive")

    from vidar_world.checkpoints import DEFAULT_CHECKPOINT, load_model
    from vidar_world.envs.rewards import footprint_indices, points_in_footprint
    from vidar_world.evaluate import SIMULATOR_ACTIONS, _town_getter, _world_of_checkpoint, counterfactual_actions
    from vidar_world.train import make_dataset

    t0 = time.perf_counter()
    model = load_model(DEFAULT_CHECKPOINT)  # for its world (cameras do not matter here) and its grid's volume
    grid = model.config.grid
    wcfg = dataclasses.replace(_world_of_checkpoint(DEFAULT_CHECKPOINT, model), num_history=args.history)
    ds = make_dataset("synthtown", args.split, args.clips, wcfg, args.cache_dir)
    clips = [ds[i] for i in range(len(ds))]
    town_of = _town_getter(wcfg)
    L = clips[0].lidar_to_ego
    grids = {s: dataclasses.replace(grid, bev_size=s) for s in args.grids}
    prints = {s: set(footprint_indices(g, L).tolist()) for s, g in grids.items()}
    counts = {}
    for mode in SIMULATOR_ACTIONS:
        c = counts[mode] = {"drives": 0, "true": 0, "cells": {s: [0, 0] for s in args.grids}, "box": [0, 0]}
        for clip in clips:
            town = town_of(clip)
            acts = np.asarray(clip.future_actions) if mode == "logged" else counterfactual_actions(clip, mode)
            pts, val = (clip.future_points, clip.future_valid) if mode == "logged" else town.true_future(clip, acts)
            hit = bool(town.drive_collisions(clip, acts).any())
            c["drives"] += 1
            c["true"] += int(hit)
            for s, g in grids.items():
                f = any(fires(pts[t], val[t], prints[s], g) for t in range(len(pts)))
                c["cells"][s][0] += int(f)
                c["cells"][s][1] += int(f and not hit)
            f = bool(points_in_footprint(np.asarray(pts), np.asarray(val), L).any())
            c["box"][0] += int(f)
            c["box"][1] += int(f and not hit)
    lines = [f"The env's collision rule on the true sweep ({len(clips)} {args.split} clips of `vidar-world evaluate`, "
             f"{clips[0].num_future} future steps of 0.5 s; a voxel is occupied where the true sweep has a return):", "",
             *table(counts, args.grids, grid), "",
             f"{time.perf_counter() - t0:.0f} s. Command: `python benchmarks/footprint_oracle.py --clips {args.clips} "
             f"--grids {' '.join(map(str, args.grids))} --history {args.history}`."]
    md = "\n".join(lines) + "\n"
    print(md)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

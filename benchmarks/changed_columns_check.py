"""Where `losses.changed_columns` (the columns `ModelConfig.moving_weight` weighs) lie: near moving cars?

On training clips (the `cpu-v8` recipe's data, from the clip cache when present), for each of the first three
futures: the changed columns between the current sweep and the future sweep, how many lie within one column of
a moving car of the true map at that future or of where one stood at the last history frame (the places cars
leave; `map_errors_by_kind.kind_maps`, `stale_car_map`), and how many of the columns
where the future sweep sees an obstacle on a moving car's cell are changed. fidelity.md, "Weighing moving
traffic in the BCE".

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/changed_columns_check.py --clips 24 --json docs/results/changed_columns_check.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from map_errors_by_kind import KINDS, cell_kind, kind_maps, stale_car_map  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=int, default=24)
    ap.add_argument("--cache-dir", default="cache/synthtown")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from vidar_world.clip import collate
    from vidar_world.data.dataset import SynthTownDataset
    from vidar_world.model.losses import changed_columns, seen_obstacle_map, within_one_column
    from vidar_world.train import get_preset, model_config, world_config

    cfg = get_preset("cpu-v8")
    mc = model_config(cfg)
    ds = SynthTownDataset("train", cfg.train_clips, world_config(cfg, mc), args.cache_dir)
    items = np.linspace(0, cfg.train_clips - 1, args.clips).astype(int)
    n = {"labelled": 0, "changed": 0, "changed near a moving car or its last place": 0, "moving-car obstacles seen": 0, "of them changed": 0}
    for item in items:
        clip = ds[int(item)]
        world = ds.town(ds.locate(int(item))[0])
        b = collate([clip])
        now = clip.now
        acts = torch.from_numpy(clip.future_actions[None, :3].astype(np.float32))
        pose = clip.ego_poses[clip.num_history - 1]
        moving = cell_kind(kind_maps(world, pose, now, mc.grid, acts)[0]) == KINDS.index("moving car")  # [3, H, W]
        stood = stale_car_map(world, pose, now, mc.grid, acts)[0]
        seen0 = seen_obstacle_map(b.history_points[:, -1], b.history_valid[:, -1], b.lidar_to_ego, mc.grid, max_range=mc.occupancy_range)
        for t in range(3):
            target, labeled = seen_obstacle_map(b.future_points[:, t], b.future_valid[:, t], b.lidar_to_ego, mc.grid,
                                                max_range=mc.occupancy_range)
            ch = changed_columns(*seen0, target, labeled, b.future_actions[:, :t + 1], b.lidar_to_ego, mc.grid)[0]
            near = within_one_column((moving[t] | stood[t])[None])[0]
            obstacle = moving[t] & labeled[0] & (target[0] > 0.5)
            n["labelled"] += int(labeled.sum())
            n["changed"] += int(ch.sum())
            n["changed near a moving car or its last place"] += int((ch & near).sum())
            n["moving-car obstacles seen"] += int(obstacle.sum())
            n["of them changed"] += int((obstacle & ch).sum())
    print(f"{len(items)} training clips x 3 futures (items {items.tolist()}):")
    for k, v in n.items():
        print(f"  {k}: {v}")
    print(f"changed columns: {n['changed'] / max(n['labelled'], 1):.1%} of the labelled ones, "
          f"{n['changed near a moving car or its last place'] / max(n['changed'], 1):.0%} of them near a moving car or where one stood; "
          f"they hold {n['of them changed'] / max(n['moving-car obstacles seen'], 1):.0%} of the moving-car obstacle columns")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "items": items.tolist(), "counts": n}, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

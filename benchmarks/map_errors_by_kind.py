"""Which obstacles the imagined map misses: recall of the calibrated map within 12 m per kind of obstacle.

The true map the planners and `calibrate_occupancy.py` score against (`policies/truth.py`) holds every
collision box: buildings, parked cars, moving cars, tree trunks (0.5 m) and poles (0.3 m); each cell touched
by a box counts as an obstacle. This splits the true cells by what occupies them (in that order of
precedence: moving car, parked car, building, trunk or pole, so a trunk or pole cell holds nothing else)
and reports, per horizon and kind: the share of the true cells, the map's recall at the fit clips' best
threshold and the mean calibrated probability on the kind's cells (against the mean on free cells); and the
map's F1 with the trunk and pole cells left out of the score (neither an obstacle to find nor a false alarm
where the map marks one). Two more mean probabilities: on "vacated" free cells, where a moving car stood at
the last history frame (a map that keeps the cars where they were marks these), and, as the control for a
merely blurred map, on the other free cells next to (within one cell of) a true obstacle. As a check of the truth's timing: the share of each kind's cells on the logged
branches that hold a return of the clip's true future sweep in the planners' obstacle band ("seen").

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/map_errors_by_kind.py --towns 2000000,2000001,2000002,2000003 \
        --json docs/results/map_errors_by_kind_v8_testtowns.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from calibrate_occupancy import FIT_TOWNS, best_threshold, collect, map_f1  # noqa: E402
from mbrl_rollouts import load_model, parse_town_seeds, world_config_for  # noqa: E402

KINDS = ("moving car", "parked car", "building", "trunk or pole")


class _NoCars:
    def footprints(self, time):
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)


class _FrozenCars:
    """The moving cars standing still where they were at `time` (the last history frame)."""

    def __init__(self, cars, time):
        self.at = cars.footprints(time)

    def footprints(self, time):
        return self.at


def box_map(world, keep: np.ndarray, cars, pose, now, grid, acts) -> torch.Tensor:
    """Bool `[B, T, H, W]`: the true map of `acts [B, T, 3]` (policies/truth.py) with only the town's obstacles
    `keep` (bool per box) and the cars `cars` (anything with `footprints(time)`)."""
    from vidar_world.policies.truth import synthtown_rollout
    from vidar_world.world.town import Obstacles

    ob = world.town.obstacles
    proxy = SimpleNamespace(town=SimpleNamespace(obstacles=Obstacles(ob.center[keep], ob.half[keep], ob.yaw[keep])),
                            cars=cars, lidar_to_ego=world.lidar_to_ego)
    return synthtown_rollout(proxy, pose, now, grid, world.lidar_to_ego, exact_collision=False)(acts)["occupancy"].bool()


def stale_car_map(world, pose, now, grid, acts) -> torch.Tensor:
    """Bool `[B, T, H, W]`: where the moving cars stood at `now`, seen from each future pose of `acts`."""
    return box_map(world, np.zeros(len(world.town.obstacles.half), bool), _FrozenCars(world.cars, now), pose, now, grid, acts)


def kind_maps(world, pose, now, grid, acts) -> torch.Tensor:
    """Bool `[B, T, len(KINDS), H, W]`: the true map of `acts [B, T, 3]` with one kind of box each."""
    from vidar_world.world.town import obstacle_kinds

    kind_of = obstacle_kinds(world.town.obstacles.half)
    groups = {"moving car": (np.zeros(len(kind_of), bool), world.cars),
              "trunk or pole": (np.isin(kind_of, ["trunk", "pole"]), _NoCars()),
              "parked car": (kind_of == "parked car", _NoCars()), "building": (kind_of == "building", _NoCars())}
    return torch.stack([box_map(world, *groups[kind], pose, now, grid, acts) for kind in KINDS], 2)


def returns_map(points: np.ndarray, valid: np.ndarray, grid, lidar_to_ego, band=None) -> np.ndarray:
    """Bool `[H, W]`: cells holding a valid return of one sweep (`points [N, 3]`, LiDAR frame) at a height above
    the ground (ego frame z) within `band` (default: the planners' obstacle band, `CostConfig.obstacle_z`)."""
    from vidar_world.policies.costs import CostConfig

    lo, hi = CostConfig().obstacle_z if band is None else band
    pts = points[valid]
    z = pts[:, 2] + float(lidar_to_ego[2, 3])
    pts = pts[(z >= lo) & (z <= hi)]
    ij = np.floor((pts[:, :2] + grid.xy_range) / grid.cell_xy).astype(np.int64)
    ij = ij[((ij >= 0) & (ij < grid.bev_size)).all(1)]
    out = np.zeros((grid.bev_size, grid.bev_size), bool)
    out[ij[:, 0], ij[:, 1]] = True
    return out


def cell_kind(K: torch.Tensor) -> torch.Tensor:
    """Kind maps `[..., len(KINDS), H, W]` -> each cell's kind `[..., H, W]`: the index of the first kind in KINDS
    that occupies it, -1 for a free cell."""
    return torch.where(K.any(-3), K.float().argmax(-3), -1)  # argmax returns the first of equal maxima


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="pretrained")
    ap.add_argument("--towns", default="2000000,2000001,2000002,2000003")
    ap.add_argument("--fit-clips", type=int, default=32)
    ap.add_argument("--clips", type=int, default=16)
    ap.add_argument("--history", type=int, default=None, help="camera frames of history (default: the env's 2)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from vidar_world.model.losses import within_one_column
    from vidar_world.policies.calibration import fit_calibration, near_mask

    t0 = time.perf_counter()
    model = load_model(args.checkpoint)
    if args.history is not None and args.history < 1:
        ap.error("--history must be >= 1")
    wc, grid = world_config_for(args.checkpoint, model, args.history), model.config.grid
    towns = parse_town_seeds(args.towns)
    fit = collect(model, wc, FIT_TOWNS, args.fit_clips, 0, "fit clips")
    cal = fit_calibration(fit[0], fit[1], grid, 12.0)
    m = near_mask(grid, 12.0)
    thr = best_threshold(cal.probability(fit[0], grid)[:, :, m].numpy().ravel(), fit[1][:, :, m].numpy().ravel())
    kinds, seen, stale = [], [], []

    def on_clip(world, clip, now, acts):
        kinds.append(kind_maps(world, clip.ego_poses[clip.num_history - 1], now, grid, acts))
        stale.append(stale_car_map(world, clip.ego_poses[clip.num_history - 1], now, grid, acts))
        seen.append(np.stack([returns_map(clip.future_points[t], clip.future_valid[t], grid, world.lidar_to_ego)
                              for t in range(acts.shape[1])]))  # the logged branch's true sweeps, [T, H, W]

    S, Y = collect(model, wc, towns, args.clips, 1, "clips", on_clip=on_clip)[:2]  # calibrate_occupancy.py's seed
    K, seen = torch.cat(kinds), torch.from_numpy(np.stack(seen))  # [N, T, K, H, W], [clips, T, H, W]
    stale = torch.cat(stale)  # [N, T, H, W]
    first_logged = cell_kind(K[0::3])  # the logged branch of each clip: the first of its 3
    seen_rows = {}
    for k, kind in enumerate(KINDS):
        sel = (first_logged == k) & m
        seen_rows[kind] = float(seen[sel].float().mean()) if sel.any() else None
    if not torch.equal(K.any(2), Y):
        raise RuntimeError("the kind maps do not add up to the true map")
    prob = cal.probability(S, grid)
    pred = prob > thr
    first = cell_kind(K)
    rows = []
    print(f"\nMap within 12 m at p > {thr:.2f} (the fit clips' best), {args.clips} clips x 3 branches of towns {list(towns)}, "
          f"{wc.num_history}-frame histories\n")
    print("| horizon | " + " | ".join(f"{k}: share / recall / mean p" for k in KINDS)
          + " | free cells: mean p | vacated cells: mean p | free next to an obstacle: mean p | F1 | F1 without trunk and pole cells |")
    print("|---|" + "---|" * (len(KINDS) + 5))
    for t in range(S.shape[1]):
        f, p, y, q = first[:, t][:, m], pred[:, t][:, m], Y[:, t][:, m], prob[:, t][:, m]
        row = {"horizon_s": 0.5 * (t + 1), "free_mean_p": float(q[f == -1].mean())}
        # Free cells where a moving car stood at the last history frame: a map that copies the last frame
        # instead of moving the cars marks these.
        left = stale[:, t][:, m] & (f == -1)
        # the control: free cells next to (within one cell of) a true obstacle, where a blurred map reads high too
        edge = within_one_column(Y[:, t])[:, m] & (f == -1) & ~left
        row["next_to_obstacle_mean_p"] = float(q[edge].mean()) if edge.any() else None
        row["vacated"] = {"share_of_free": float(left.sum() / max(int((f == -1).sum()), 1)), "cells": int(left.sum()), "mean_p": float(q[left].mean()) if left.any() else None}
        cells = []
        for k, kind in enumerate(KINDS):
            sel = f == k
            nan = None  # no cell of this kind (JSON null)
            row[kind] = {"share": float(sel.sum() / max(y.sum(), 1)), "recall": float(p[sel].float().mean()) if sel.any() else nan,
                         "mean_p": float(q[sel].mean()) if sel.any() else nan}
            cells.append(f"{row[kind]['share']:.2f} / " + " / ".join("-" if row[kind][c] is None else f"{row[kind][c]:.2f}"
                                                                     for c in ("recall", "mean_p")))
        cells.append(f"{row['free_mean_p']:.3f}")
        cells += ["-" if v is None else f"{v:.3f}" for v in (row["vacated"]["mean_p"], row["next_to_obstacle_mean_p"])]
        row["f1"] = map_f1(p.numpy(), y.numpy())[2]
        keep = f != KINDS.index("trunk or pole")
        row["f1_without_thin"] = map_f1(p[keep].numpy(), y[keep].numpy())[2]
        rows.append(row)
        print(f"| {row['horizon_s']:.1f} s | " + " | ".join(cells) + f" | {row['f1']:.2f} | {row['f1_without_thin']:.2f} |")
    print("\nSeen: of each kind's cells on the logged branches, the share holding a return of the true sweep in the band: "
          + ", ".join(f"{k} {'-' if v is None else f'{v:.2f}'}" for k, v in seen_rows.items()) + ".")
    seconds = time.perf_counter() - t0
    print(f"\n{seconds:.0f} s, 1 torch thread.")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "threshold": thr, "horizons": rows, "seen": seen_rows,
                                               "seconds": seconds}, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The map the `*_risk_obs` planners plan on: the imagined map, the ego's standing-still returns, their union.

On the clips and branches of `calibrate_occupancy.py`'s test set (3 branches a clip: logged, left, right),
cells within 12 m, per horizon: precision / recall / F1 against the true map (policies/truth.py) of

- the calibrated imagined map at the fit clips' best threshold (what `cem_risk` plans on);
- the standing-still returns of the ego's own sweeps (`envs/observed.py`), carried into each branch's
  frames: with the clip's 2 history sweeps (what the first plan of an episode has) and with 3 (what every
  later plan has; the third sweep here is rendered from the first history frame's pose 0.5 s before it,
  since a clip starts at its first frame);
- the union of the imagined map and the 3-sweep returns (what `cem_risk_obs` plans on);
- the same two with the objects that moved between the last two sweeps carried on at their velocity
  (`OwnSweeps(moving=True)`, what `--observed-moving` adds);

and the recall on trunk and pole cells and on moving-car cells of each.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/observed_map_check.py --json docs/results/observed_map_v8_testtowns.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from calibrate_occupancy import FIT_TOWNS, best_threshold, collect, map_f1  # noqa: E402
from map_errors_by_kind import KINDS, cell_kind, kind_maps  # noqa: E402
from mbrl_rollouts import load_model, parse_town_seeds, world_config_for  # noqa: E402


def observed_maps(world, clip, acts, grid, frames: int, radius: float, moving: bool = False) -> torch.Tensor:
    """`[B, T, H, W]` standing-still returns of the clip's history sweeps (and, with `frames` = H + 1, one more
    rendered from the first history pose 0.5 s earlier) in the frames of `acts [B, T, 3]`."""
    from vidar_world.geometry import KEYFRAME_DT
    from vidar_world.envs.observed import OwnSweeps

    obs = OwnSweeps(grid, world.lidar_to_ego, frames=frames, radius=radius, moving=moving)
    H, t_first = clip.num_history, clip.now - KEYFRAME_DT * (clip.num_history - 1)
    if frames > H:
        obs.add(*world.render_lidar(clip.ego_poses[0], t_first - KEYFRAME_DT), clip.ego_poses[0], t_first - KEYFRAME_DT)
    for k in range(H):
        obs.add(clip.history_points[k], clip.history_valid[k], clip.ego_poses[k], t_first + KEYFRAME_DT * k)
    return obs.maps(acts).bool()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="pretrained")
    ap.add_argument("--towns", default="2000000,2000001,2000002,2000003")
    ap.add_argument("--fit-clips", type=int, default=32)
    ap.add_argument("--clips", type=int, default=16)
    ap.add_argument("--radius", type=float, default=0.5, help="OwnSweeps.radius (m)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from vidar_world.policies.calibration import fit_calibration, near_mask

    t0 = time.perf_counter()
    model = load_model(args.checkpoint)
    wc, grid = world_config_for(args.checkpoint, model), model.config.grid
    if wc.num_history != 2:
        raise ValueError(f"expected the env's 2-frame histories, the world config has {wc.num_history}")
    fit = collect(model, wc, FIT_TOWNS, args.fit_clips, 0, "fit clips")
    cal = fit_calibration(fit[0], fit[1], grid, 12.0)
    m = near_mask(grid, 12.0)
    thr = best_threshold(cal.probability(fit[0], grid)[:, :, m].numpy().ravel(), fit[1][:, :, m].numpy().ravel())
    kinds, seen2, seen3, moved = [], [], [], []

    def on_clip(world, clip, now, acts):
        kinds.append(kind_maps(world, clip.ego_poses[clip.num_history - 1], now, grid, acts))
        seen2.append(observed_maps(world, clip, acts, grid, 2, args.radius))
        seen3.append(observed_maps(world, clip, acts, grid, 3, args.radius))
        moved.append(observed_maps(world, clip, acts, grid, 3, args.radius, moving=True))

    S, Y = collect(model, wc, parse_town_seeds(args.towns), args.clips, 1, "clips", on_clip=on_clip)[:2]
    kind, seen2, seen3, moved = (cell_kind(torch.cat(kinds)), torch.cat(seen2), torch.cat(seen3),
                                 torch.cat(moved))  # [N, T, H, W] each
    imagined = cal.probability(S, grid) > thr
    maps = {"imagined": imagined, "returns, 2 sweeps": seen2, "returns, 3 sweeps": seen3, "union": imagined | seen3,
            "returns + moving, 3 sweeps": moved, "union + moving": imagined | moved}
    thin, moving = KINDS.index("trunk or pole"), KINDS.index("moving car")
    rows = []
    print(f"\nMaps within 12 m, {args.clips} clips x 3 branches of towns {args.towns}; imagined at p > {thr:.2f} "
          f"(the fit clips' best), returns within {args.radius:g} m\n")
    print("| horizon | " + " | ".join(f"{n}: P / R / F1" for n in maps) + " | trunk and pole recall: "
          + " / ".join(maps) + " | moving-car recall: " + " / ".join(maps) + " |")
    print("|---|" + "---|" * (len(maps) + 2))
    for t in range(S.shape[1]):
        y, f = Y[:, t][:, m], kind[:, t][:, m]
        row = {"horizon_s": 0.5 * (t + 1)}
        for name, mp in maps.items():
            p = mp[:, t][:, m]
            row[name] = dict(zip(("precision", "recall", "f1"), map_f1(p.numpy(), y.numpy())))
            row[name]["thin_recall"] = float(p[f == thin].float().mean()) if (f == thin).any() else None
            row[name]["moving_recall"] = float(p[f == moving].float().mean()) if (f == moving).any() else None
        rows.append(row)
        cells = [" / ".join(f"{row[n][c]:.2f}" for c in ("precision", "recall", "f1")) for n in maps]
        recall = lambda key: " / ".join("-" if row[n][key] is None else f"{row[n][key]:.2f}" for n in maps)
        print(f"| {row['horizon_s']:.1f} s | " + " | ".join(cells)
              + f" | {recall('thin_recall')} | {recall('moving_recall')} |")
    seconds = time.perf_counter() - t0
    print(f"\n{seconds:.0f} s, 1 torch thread.")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "threshold": thr, "horizons": rows, "seconds": seconds},
                                              indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

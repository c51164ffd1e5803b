"""What the forecast grid and the env's read-out cost by themselves: a volume fitted to the true sweep.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/grid_oracle.py --clips 4 --grids 64x16 128x16 \\
        --out docs/results/grid_oracle.md

For each validation clip, a logits volume `[Z, H, W]` and a null logit are fitted by Adam to the ray
cross-entropy of the true sweep 0.5 s ahead (the training loss, every ray of the sweep, no model, no
forecasting), then read out on the rig's rays exactly as `ViDAR-Imagine-v0` reads a model's occupancy
(argmax, soft-argmax window 2, a return where the peak beats the null). What is left of the simulator
CD, of the return recall and of the near obstacles read through (`cd_by_range.py`'s count) is the
floor that the grid and the read-out put under any model on that grid.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch


def fit_volume(points, valid, grid, iters: int, lr: float = 0.3, seed: int = 0):
    """The ray CE of one sweep (`points [N, 3]`, `valid [N]`, sensor frame) minimised over a free volume
    `[1, Z, H, W]` and null logit -> `(logits minus the null [1, Z, H, W], final loss)`."""
    from vidar_world.model.losses import ray_ce_loss, sample_gt_rays

    P, V = torch.as_tensor(points)[None].float(), torch.as_tensor(valid)[None]
    rays, mask, inside = sample_gt_rays(P, V, grid, P.shape[1], torch.Generator().manual_seed(seed), "uniform",
                                        outside=True)
    logits = torch.zeros(1, grid.z_bins, grid.bev_size, grid.bev_size, requires_grad=True)
    null = torch.zeros((), requires_grad=True)
    opt = torch.optim.Adam([logits, null], lr=lr)
    for _ in range(iters):
        loss = ray_ce_loss(logits, rays, mask, grid, 1.0, null, inside)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return (logits - null).detach(), float(loss.detach())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clips", type=int, default=4, help="validation clips")
    ap.add_argument("--grids", nargs="+", default=["64x16", "128x16"], help="BEVxZ over the same volume")
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    from cd_by_range import clips_and_rig, frame_stats  # a sibling script: benchmarks/ is on the path when run as one

    from vidar_world.checkpoints import V4_CHECKPOINT, load_model
    from vidar_world.envs.readout import RigReadout
    from vidar_world.evaluate import truth_on_rig

    torch.set_num_threads(1)
    # only for the world its clips come from and its grid's volume: v4's, whose 64 x 112 cameras render fastest
    # (the LiDAR, all this uses, is the same for v6)
    model = load_model(V4_CHECKPOINT)
    clips, rig = clips_and_rig(V4_CHECKPOINT, model, "val", args.clips, 2)
    lines = [f"`benchmarks/grid_oracle.py {' '.join(argv if argv is not None else sys.argv[1:])}`: volumes fitted to "
             f"the true sweep 0.5 s ahead ({args.iters} Adam steps), {len(clips)} val clips, read out on the rig's rays", "",
             "| grid | cell | final loss | simulator CD | return recall | near hits read through |", "|---|---:|---:|---:|---:|---:|"]
    for spec in args.grids:
        bev, zb = (int(x) for x in spec.split("x"))
        grid = dataclasses.replace(model.config.grid, bev_size=bev, z_bins=zb)
        ro = RigReadout(rig.directions(), grid, 1.0, 0.0, window=2)
        acc, cds, losses, t0 = None, [], [], time.time()
        for c in clips:
            tp, tv, _ = truth_on_rig(c.future_points[0], c.future_valid[0], rig)
            logits, loss = fit_volume(tp, tv, grid, args.iters)
            pts, _, val = ro(logits)
            s = frame_stats(pts[0].numpy(), val[0].numpy(), tp, tv, grid, -float(c.lidar_to_ego[2, 3]))
            acc = s if acc is None else {k: acc[k] + s[k] for k in s}
            cds.append(s["pred_to_gt"].sum() + s["gt_to_pred"].sum())
            losses.append(loss)
        lines.append(f"| {bev}^2 x {zb} | {grid.cell_xy:.1f} x {grid.cell_z:.2f} m | {np.mean(losses):.3f} | {np.mean(cds):.3f} | "
                     f"{acc['recalled'].sum() / acc['true'].sum():.3f} | {acc['obj_through'][0] / max(acc['obj'][0], 1):.0%} |")
        print(f"  {spec}: {time.time() - t0:.0f} s", file=sys.stderr)
    print("\n".join(lines))
    if args.out:
        Path(args.out).write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Other read-outs of the same occupancy, scored as the simulator CD (validation clips, logged actions).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/readout_variants.py --clips 16 \\
        --out docs/results/readout_variants_v4.md

`benchmarks/cd_by_range.py` shows where the env's clouds are far from the truth: rays whose true point
lies beyond 40 m (2 % of the returns, 44 % of them missing, more than half of the CD) and near
obstacles that the read-out goes through to the ground behind. Both could be the read-out's doing
rather than the occupancy's. This scores, on the env's own rollouts (`ImagineSimulator`, the rig's
rays), three ways of turning a ray's logits into a return:

- `argmax`: the env's: the peak waypoint (soft-argmax refined); a return where the peak beats
  the null logit + the checkpoint's offset;
- `far O`: the same, with offset O instead for rays whose peak lies beyond 40 m (are the far
  rays missing because the model is unsure of them?);
- `first T`: the first waypoint where the ray's softmax (null included, as in training) has
  gathered T of its mass: the first surface rather than the strongest one (is the mass of a near
  obstacle's ray in front of the ground it reads out?).

Each row: simulator CD per horizon and its mean, return recall over the horizons, and the share of
the above-ground hits within 10 m read through at 0.5 s (as cd_by_range.py counts them).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

FAR = 40.0  # metres, horizontal: cd_by_range.py's last band


def first_crossing(lw: torch.Tensor, tau: float) -> tuple[torch.Tensor, torch.Tensor]:
    """`lw [..., M]` waypoint logits minus the null logit (-inf outside the volume) -> `(idx [...], ok [...])`:
    the first waypoint where the cumulative softmax over the M waypoints and the null (logit 0) reaches
    `tau`; `ok` where it does."""
    full = torch.cat([lw, torch.zeros_like(lw[..., :1])], -1)
    cdf = torch.softmax(full, -1)[..., :-1].cumsum(-1)
    idx = (cdf < tau).sum(-1).clamp(max=lw.shape[-1] - 1)
    return idx, cdf[..., -1] >= tau


def variant_readout(lw, last, depth, dirs, window: int, variant: tuple) -> tuple[torch.Tensor, torch.Tensor]:
    """`lw [B, N, M]` (minus the null), `last [N]` last in-volume waypoint, `depth [N, M]`, `dirs [N, 3]` ->
    `(points [B, N, 3], valid [B, N])` for `variant` = ("argmax", offset), ("far", near offset, far offset)
    or ("first", tau)."""
    from vidar_world import raycast

    best, idx = lw.max(-1)
    if variant[0] == "first":
        idx, ok = first_crossing(lw, variant[1])
    else:
        off = torch.full_like(best, variant[1])
        if variant[0] == "far":
            peak = depth.gather(-1, idx.T).T * dirs[:, :2].norm(dim=-1)  # horizontal range of the peak [B, N]
            off = torch.where(peak >= FAR, torch.full_like(off, variant[2]), off)
        ok = torch.isfinite(best) & (best >= off)
    ok &= idx != last
    d = raycast.refined_depth(depth.expand(lw.shape[0], -1, -1), idx, raycast.soft_offset(lw, idx, window))
    return d[..., None] * dirs, ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="vidar_world/assets/vidar_default.pt")
    ap.add_argument("--clips", type=int, default=16)
    ap.add_argument("--split", default="val", choices=["val", "test"])
    ap.add_argument("--far-offsets", type=float, nargs="*", default=[-1.0, -2.0, -3.0])
    ap.add_argument("--taus", type=float, nargs="*", default=[0.2, 0.3, 0.4, 0.5])
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    from cd_by_range import clips_and_rig, frame_stats  # a sibling script: benchmarks/ is on the path when run as one

    from vidar_world.checkpoints import load_model
    from vidar_world.envs.imagine import ImagineSimulator
    from vidar_world.envs.readout import rig_readout
    from vidar_world.evaluate import truth_on_rig

    torch.set_num_threads(1)
    model = load_model(args.checkpoint)
    cfg, grid = model.config, model.config.grid
    if not cfg.null_logit or isinstance(cfg.readout_null_offset, tuple):
        ap.error("needs a model with a null logit and one read-out offset")
    off = float(cfg.readout_null_offset)
    clips, rig = clips_and_rig(args.checkpoint, model, args.split, args.clips, 2)
    B = len(clips)
    ro = rig_readout(rig.directions(), grid, cfg.ray_step, None, "cpu", cfg.readout_window)
    A, last, depth, dirs = ro._matrix(), ro.last, ro.depth, ro.dirs
    variants = [("argmax", off)] + [("far", off, o) for o in args.far_offsets] + [("first", t) for t in args.taus]
    names = [f"argmax (offset {off:g}, the env's)"] + [f"far offset {o:g}" for o in args.far_offsets] + \
            [f"first surface, {t:g} of the mass" for t in args.taus]
    sim = ImagineSimulator(model, rig, B, rig.lidar_to_ego)
    rows = np.arange(B)
    sim.start(rows, [sim.prepare_history(c) for c in clips], [None] * B)
    acts = np.stack([np.asarray(c.future_actions, np.float32) for c in clips])
    F = clips[0].num_future
    sums = [[None] * F for _ in variants]
    for t in range(F):
        frame = sim.advance(rows, acts[:, t], steps=np.full(B, t + 1))
        lg = frame.occupancy.float()  # logits minus the null
        lw = (A @ lg.reshape(B, -1).T).T.reshape(B, ro.N, ro.M).masked_fill(~ro.inside, float("-inf"))
        truth = [truth_on_rig(c.future_points[t], c.future_valid[t], rig)[:2] for c in clips]
        for v, variant in enumerate(variants):
            pts, ok = variant_readout(lw, last, depth, dirs, cfg.readout_window, variant)
            for k, c in enumerate(clips):
                s = frame_stats(pts[k].numpy(), ok[k].numpy(), *truth[k], grid, -float(c.lidar_to_ego[2, 3]))
                sums[v][t] = s if sums[v][t] is None else {n: sums[v][t][n] + s[n] for n in s}
        print(f"  {0.5 * (t + 1):g} s done", file=sys.stderr)
    hz = " | ".join(f"{0.5 * (t + 1):g} s" for t in range(F))
    md = [f"`benchmarks/readout_variants.py {' '.join(argv if argv is not None else sys.argv[1:])}`: {args.checkpoint}, "
          f"{B} {args.split} clips, 1 s of history, logged actions; simulator CD (m^2)", "",
          f"| read-out | {hz} | mean | return recall | near hits read through (0.5 s) |", "|---|" + "---:|" * (F + 3)]
    table = []
    for name, per_t in zip(names, sums):
        cd = [(s["pred_to_gt"].sum() + s["gt_to_pred"].sum()) / B for s in per_t]
        rec = sum(s["recalled"].sum() for s in per_t) / sum(s["true"].sum() for s in per_t)
        through = per_t[0]["obj_through"][0] / max(per_t[0]["obj"][0], 1)
        table.append({"readout": name, "cd": cd, "recall": rec, "near_through": through})
        md.append(f"| {name} | " + " | ".join(f"{x:.3f}" for x in cd) + f" | {np.mean(cd):.3f} | {rec:.3f} | {through:.0%} |")
    print("\n".join(md))
    if args.out:
        Path(args.out).write_text("\n".join(md) + "\n")
        Path(args.out).with_suffix(".json").write_text(json.dumps({"args": vars(args), "rows": table}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

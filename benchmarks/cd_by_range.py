"""Where the simulator CD comes from: its two terms, the return recall and the depth error, by range.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/cd_by_range.py --clips 16 --histories 2 6 \\
        --model v4=vidar_world/assets/vidar_v4.pt fast=vidar_world/assets/vidar_fast.pt \\
        --out docs/results/cd_by_range.md

For each checkpoint and history length, what `ViDAR-Imagine-v0` returns on the LiDAR rig's rays
(`evaluate.imagine_on_rig`, the clips' logged actions; the test clips of `vidar-world evaluate --histories H`
run with that history alone: `evaluate --histories 2 6` scores its 1 s rows on the last frames of the 6-frame
clips instead),
and the LiDAR copy on the same rays, are scored against the true sweep as the simulator table does,
and each frame's squared Chamfer distance is split by the horizontal range of the point each
nearest-neighbour distance is charged to (`metrics.chamfer_terms_by_range`): "pred -> true" is what
the returned points far from any true point cost, "true -> pred" what true points with no returned
point near them cost. Beside it, per range bin of the true point: its share of the true returns, the
share of those rays that return in the prediction too (recall), and the mean signed depth error of the
rays that hit something above the ground (>= 0.4 m: cars, trunks, facades) and return on both sides
(positive: the prediction reads through the object).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

EDGES = (0.0, 10.0, 20.0, 30.0, 40.0, 80.0)  # metres, horizontal; the volume's corners are at 72 m
ABOVE_GROUND = 0.4  # metres above the ground plane under the ego: the planners' obstacle band starts here
THROUGH = 2.0  # metres: a predicted return this far beyond an above-ground hit has read through the object


def frame_stats(pred_pts, pred_val, true_pts, true_val, grid, ground_z: float, edges=EDGES) -> dict:
    """One frame on the rig's N rays (`[N, 3]` points, `[N]` validity, sensor frame) -> per-bin arrays `[K]`:
    the CD terms (0 where one cloud is empty, with `frames` 0 instead of 1), true returns, true returns that
    also return in the prediction, and the summed signed depth error, count and count read through
    (error > 2 m) of the above-ground true hits (z > `ground_z` + 0.4 m) returning on both sides."""
    from vidar_world.evaluate import _returns
    from vidar_world.metrics import chamfer_terms_by_range

    pred_pts, true_pts = np.asarray(pred_pts, np.float64), np.asarray(true_pts, np.float64)
    pm, tm = _returns(pred_pts, pred_val, grid), _returns(true_pts, true_val, grid)
    terms = chamfer_terms_by_range(pred_pts[pm], true_pts[tm], edges, grid)
    K = len(edges) - 1
    b = np.digitize(np.hypot(true_pts[:, 0], true_pts[:, 1]), edges) - 1
    ok = tm & (b >= 0) & (b < K)
    both = ok & pm
    obj = both & (true_pts[:, 2] > ground_z + ABOVE_GROUND)
    err = np.linalg.norm(pred_pts, axis=1) - np.linalg.norm(true_pts, axis=1)
    count = lambda m, w=None: np.bincount(b[m], weights=None if w is None else w[m], minlength=K)
    scored = bool(np.isfinite(terms["pred_to_gt"]).all())  # one cloud empty: no CD, as the simulator table
    return {"pred_to_gt": np.nan_to_num(terms["pred_to_gt"]), "gt_to_pred": np.nan_to_num(terms["gt_to_pred"]),
            "frames": np.array([float(scored)]), "true": count(ok),
            "recalled": count(both), "obj_err": count(obj, err), "obj": count(obj), "obj_through": count(obj & (err > THROUGH))}


def clips_and_rig(path, model, split: str, n: int, history: int):
    """The first `n` SynthTown clips of `split` in the world `path` was trained on, with `history` frames, and
    the env's LiDAR rig for that world -> `(clips, rig)`."""
    from vidar_world.evaluate import _world_of_checkpoint, lidar_rig
    from vidar_world.train import make_dataset

    wcfg = dataclasses.replace(_world_of_checkpoint(path, model), num_history=history)
    ds = make_dataset("synthtown", split, n, wcfg, None)
    return [ds[i] for i in range(len(ds))], lidar_rig(wcfg)


def score(model, clips, rig, grid, horizons) -> dict:
    """Sums of `frame_stats` over clips, per source ("ViDAR", "LiDAR copy") and horizon index."""
    from vidar_world import baselines
    from vidar_world.envs.imagine import resample_to_rig
    from vidar_world.evaluate import imagine_on_rig, truth_on_rig

    acts = np.stack([np.asarray(c.future_actions, np.float32) for c in clips])
    pp, pv = imagine_on_rig(model, rig, clips, acts)
    sums = {}
    for k, c in enumerate(clips):
        copies = baselines.lidar_copy(c.history_points[-1], c.history_valid[-1], acts[k], c.lidar_to_ego)
        ground_z = -float(c.lidar_to_ego[2, 3])
        for t in horizons:
            tp, tv, _ = truth_on_rig(c.future_points[t], c.future_valid[t], rig)
            cp, cv = resample_to_rig(copies[t], np.ones(len(copies[t]), bool), rig)
            for src, (p, v) in (("ViDAR", (pp[k, t], pv[k, t])), ("LiDAR copy", (cp, cv))):
                s = frame_stats(p, v, tp, tv, grid, ground_z)
                acc = sums.setdefault((src, t), {key: np.zeros_like(val, dtype=np.float64) for key, val in s.items()})
                for key, val in s.items():
                    acc[key] += val
    return {key: {**{n: v.tolist() for n, v in acc.items()}, "clips": len(clips)} for key, acc in sums.items()}


def _frames(row: dict) -> float:
    """Frames with a CD in a row (older result files: every clip had one)."""
    return max(float(np.sum(row.get("frames", [row["clips"]]))), 1.0)


def markdown(rows: list[dict], edges=EDGES) -> str:
    """`rows`: dicts with label, history, source, horizon (s) and `score`'s sums -> three Markdown tables."""
    bins = [f"{edges[i]:g}-{edges[i + 1]:g} m" for i in range(len(edges) - 1)]
    key = "| model | history | source | horizon | "
    far = f"{edges[-2]:g} m"
    out = [f"Summary: the CD within {far} and beyond it (its share of the CD), the share of the true returns beyond "
           f"{far} and their recall, and the share of the above-ground hits within {edges[1]:g} m read through:", "",
           key + f"CD | within {far} | beyond {far} | true returns beyond | their recall | near hits read through |",
           "|" + "---|" * 4 + "---:|" * 6]
    for r in rows:
        n, true = _frames(r), np.asarray(r["true"])
        near = (sum(r["pred_to_gt"][:-1]) + sum(r["gt_to_pred"][:-1])) / n
        beyond = (r["pred_to_gt"][-1] + r["gt_to_pred"][-1]) / n
        out.append(f"| {r['label']} | {r['history']} | {r['source']} | {r['horizon']:g} s | {near + beyond:.3f} | {near:.3f} | "
                   f"{beyond:.3f} ({beyond / (near + beyond):.0%}) | {true[-1] / max(true.sum(), 1):.3f} | "
                   f"{r['recalled'][-1] / max(true[-1], 1):.2f} | {r['obj_through'][0] / max(r['obj'][0], 1):.0%} |")
    head = key + " | ".join(bins) + " | CD |"
    out += ["", "CD terms by range (m^2, mean over clips; pred -> true + true -> pred, charged to the point's range):", "",
            head, "|" + "---|" * 4 + "---:|" * (len(bins) + 1)]
    for r in rows:
        n = _frames(r)
        pg, gp = np.asarray(r["pred_to_gt"]) / n, np.asarray(r["gt_to_pred"]) / n
        cells = [f"{a:.3f} + {b:.3f}" for a, b in zip(pg, gp)]
        out.append(f"| {r['label']} | {r['history']} | {r['source']} | {r['horizon']:g} s | " + " | ".join(cells)
                   + f" | {pg.sum() + gp.sum():.3f} |")
    out += ["", "Per range bin of the true point: share of the true returns / recall / mean signed depth error (m) of "
            f"the above-ground hits (>= {ABOVE_GROUND} m) returning on both sides (the share of them read through, "
            f"> {THROUGH:g} m beyond):", "", head[:-5],
            "|" + "---|" * 4 + "---:|" * len(bins)]
    for r in rows:
        true, rec = np.asarray(r["true"]), np.asarray(r["recalled"])
        obj, err, thr = np.asarray(r["obj"]), np.asarray(r["obj_err"]), np.asarray(r["obj_through"])
        cells = [f"{t / max(true.sum(), 1):.3f} / {c / max(t, 1):.2f} / " + (f"{e / o:+.1f} ({h / o:.0%})" if o else "-")
                 for t, c, o, e, h in zip(true, rec, obj, err, thr)]
        out.append(f"| {r['label']} | {r['history']} | {r['source']} | {r['horizon']:g} s | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", nargs="+", default=["shipped=vidar_world/assets/vidar_default.pt"],
                    help="LABEL=PATH (or PATH) of each checkpoint")
    ap.add_argument("--clips", type=int, default=16)
    ap.add_argument("--histories", type=int, nargs="+", default=[2, 6], help="history frames (2 Hz: 2 = 1 s, 6 = 3 s)")
    ap.add_argument("--horizons", type=float, nargs="+", default=[0.5, 3.0], help="seconds ahead")
    ap.add_argument("--split", default="test", choices=["train", "val", "test"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None, help="also write the tables here (and a .json beside it)")
    args = ap.parse_args(argv)
    import torch

    from vidar_world.checkpoints import load_model
    torch.set_num_threads(args.threads)
    rows = []
    for spec in args.model:
        label, path = spec.split("=", 1) if "=" in spec else (Path(spec).stem, spec)
        model = load_model(path)
        for H in args.histories:
            clips, rig = clips_and_rig(path, model, args.split, args.clips, H)
            hz = [int(round(h / 0.5)) - 1 for h in args.horizons]
            if min(hz) < 0 or max(hz) >= clips[0].num_future:
                ap.error(f"--horizons must lie in 0.5 .. {0.5 * clips[0].num_future:g} s, got {args.horizons}")
            res = score(model, clips, rig, model.config.grid, hz)
            for (src, t), acc in sorted(res.items(), key=lambda kv: (kv[0][0] != "ViDAR", kv[0][1])):
                if src == "LiDAR copy" and spec != args.model[0]:
                    continue  # the copy does not depend on the model
                rows.append({"label": label if src == "ViDAR" else "-", "history": f"{0.5 * H:g} s", "source": src,
                             "horizon": 0.5 * (t + 1), **acc})
            print(f"  {label}, {0.5 * H:g} s of history: done", file=sys.stderr)
    md = markdown(rows)
    print(md)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(f"`{' '.join(['benchmarks/cd_by_range.py', *(argv if argv is not None else sys.argv[1:])])}`, "
                       f"{args.clips} {args.split} clips, logged actions\n\n" + md)
        out.with_suffix(".json").write_text(json.dumps({"args": vars(args), "edges": EDGES, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

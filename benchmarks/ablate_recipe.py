"""Rank training-recipe options from matched short runs: simulator and paper-protocol CD on val clips.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/ablate_recipe.py runs/ab/a_v1 runs/ab/b_v2 ... \\
        --clips 16 --windows 2 --out docs/results/ablation_400steps.md

Each run folder holds a `last.pt` trained with the same data, steps and seeds (see
docs/fidelity.md for the commands). Every checkpoint is scored on the same validation
clips (val towns, never used to train or to pick the shipped checkpoint's test numbers):
the simulator CD (what `ViDAR-Imagine-v0` returns on the rig's rays, logged actions,
`evaluate.evaluate_simulator`) at 0.5 / 1 / 3 s and its return precision / recall, and the
paper-protocol CD (read out along the true rays, `evaluate.evaluate_models`) at 0.5 s and
averaged over the horizons; `--windows` re-scores each checkpoint with other soft-argmax
read-out windows (no retraining).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="run folders with last.pt")
    ap.add_argument("--clips", type=int, default=8, help="validation clips")
    ap.add_argument("--history", type=int, default=2, help="history frames of the val clips")
    ap.add_argument("--windows", type=int, nargs="+", default=[None], help="soft-argmax windows to score (default: the checkpoint's)")
    ap.add_argument("--out", default=None, help="also write the markdown table (and a .json beside it) here")
    args = ap.parse_args()

    import torch

    from vidar_world.checkpoints import load_model
    from vidar_world.evaluate import _world_of_checkpoint, evaluate_models, evaluate_simulator
    from vidar_world.train import make_dataset

    torch.set_num_threads(1)
    rows, clips = [], None
    for run in args.runs:
        ckpt = Path(run) / "last.pt" if Path(run).is_dir() else Path(run)
        model = load_model(ckpt)
        if clips is None:
            wcfg = dataclasses.replace(_world_of_checkpoint(ckpt, model), num_history=args.history)
            ds = make_dataset("synthtown", "val", args.clips, wcfg, None)
            clips = [ds[i] for i in range(len(ds))]
        for w in args.windows:
            if w is not None:
                model.config.readout_window = int(w)
            sim = evaluate_simulator(model, clips, wcfg, model.config.grid, actions=("logged",))
            paper = evaluate_models({"m": model}, clips, model.config.grid)["m"]
            r = sim["ViDAR, logged"]
            rows.append({"run": Path(run).name, "window": model.config.readout_window, "sim_cd": r["cd"],
                         "precision": r["precision_all"], "recall": r["recall_all"], "paper_cd": paper["cd"],
                         "copy_cd": sim["LiDAR copy, logged"]["cd"]})
            print(f"  {rows[-1]['run']} w={rows[-1]['window']}: sim {np.mean(r['cd']):.3f}", file=sys.stderr)
    F = len(rows[0]["sim_cd"])
    pick = [i for i in (0, 1, F - 1) if i < F]
    head = " | ".join(f"sim {0.5 * (i + 1):g} s" for i in pick)
    lines = [f"Validation clips: {len(clips)} ({args.history}-frame histories), logged actions; CD in m^2.", "",
             f"| run | read-out window | {head} | sim mean | return precision | return recall | paper 0.5 s | paper mean |",
             "|---|---:|" + "---:|" * (len(pick) + 5)]
    for r in rows:
        cells = " | ".join(f"{r['sim_cd'][i]:.3f}" for i in pick)
        lines.append(f"| {r['run']} | {r['window']} | {cells} | {np.mean(r['sim_cd']):.3f} | {r['precision']:.3f} | "
                     f"{r['recall']:.3f} | {r['paper_cd'][0]:.3f} | {np.mean(r['paper_cd']):.3f} |")
    copy = rows[0]["copy_cd"]
    lines.append(f"| LiDAR copy (reference) | - | " + " | ".join(f"{copy[i]:.3f}" for i in pick)
                 + f" | {np.mean(copy):.3f} | | | | |")
    md = "\n".join(lines)
    print(md)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(md + "\n")
        Path(args.out).with_suffix(".json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()

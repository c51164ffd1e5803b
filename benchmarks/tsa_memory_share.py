"""How much the encoder's temporal self-attention reads its memory (the previous frame's BEV).

Each encoder layer's TSA spreads, per head, softmax weights over the points of two maps: the previous
frame's BEV (ego-warped) and the current queries. This hooks the weights of the last history frame's
encoding and prints, per layer, the mean share on the memory map: over all cells, on the cells of moving
cars, of parked cars and of free cells at the last history frame (the true map, `policies/truth.py`'s
boxes, as `map_errors_by_kind.py` splits it). 0.5 is an even split; a memory the model weighs by what it
holds would read differently where something moves. fidelity.md, "Weighing moving traffic in the BCE".

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/tsa_memory_share.py --clips 16
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from map_errors_by_kind import KINDS, cell_kind, kind_maps  # noqa: E402
from mbrl_rollouts import load_model, parse_town_seeds, world_config_for  # noqa: E402


def memory_shares(model, batch) -> torch.Tensor:
    """`[layers, B, H, W]`: each encoder layer's TSA weight on the memory map (mean over heads), last history frame."""
    calls = []

    def hook(module, args, out):
        calls.append(out.detach())

    enc = model.encoder
    hooks = [layer.tsa.weights.register_forward_hook(hook) for layer in enc.layers]
    try:
        with torch.no_grad():
            model.encode_batch(batch)
    finally:
        for h in hooks:
            h.remove()
    tsa = enc.layers[0].tsa
    M, L, P = tsa.heads, tsa.maps, tsa.points
    S = model.config.grid.bev_size
    last = calls[-len(enc.layers):]  # the last frame's layers, in order
    out = []
    for w in last:
        B, N, _ = w.shape
        p = w.float().view(B, N, M, L * P).softmax(-1).view(B, N, M, L, P)
        out.append(p[:, :, :, 0].sum(-1).mean(-1).view(B, S, S))  # map 0: the memory
    return torch.stack(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="pretrained")
    ap.add_argument("--towns", default="2000000,2000001,2000002,2000003")
    ap.add_argument("--clips", type=int, default=16)
    ap.add_argument("--history", type=int, default=None, help="camera frames of history (default: the env's 2)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from vidar_world.clip import collate
    from vidar_world.envs.core import get_world

    model = load_model(args.checkpoint)
    wc, grid = world_config_for(args.checkpoint, model, args.history), model.config.grid
    if wc.num_history < 2:
        ap.error("the memory exists from the second history frame on: --history >= 2")
    towns = parse_town_seeds(args.towns)
    rng = np.random.default_rng(1)
    sums = {k: None for k in ("all", "moving car", "parked car", "free")}
    counts = dict.fromkeys(sums, 0)
    for i in range(args.clips):
        world = get_world(towns[i % len(towns)], wc)
        clip = world.clip(int(rng.integers(256)), num_history=wc.num_history, num_future=1)
        share = memory_shares(model, collate([clip]))[:, 0]  # [layers, H, W]
        now = clip.now
        # the true boxes at the last history frame, seen from there (one standing step from 0.5 s before it)
        kind = cell_kind(kind_maps(world, clip.ego_poses[clip.num_history - 1], now - 0.5, grid, torch.zeros(1, 1, 3))[0, 0])
        sel = {"all": torch.ones_like(kind, dtype=torch.bool), "moving car": kind == KINDS.index("moving car"),
               "parked car": kind == KINDS.index("parked car"), "free": kind == -1}
        for k, m in sel.items():
            s = share[:, m].sum(-1)
            sums[k] = s if sums[k] is None else sums[k] + s
            counts[k] += int(m.sum())
    rows = {k: (sums[k] / max(counts[k], 1)).tolist() for k in sums}
    print(f"\nTSA weight on the memory map, last history frame, {args.clips} clips of towns {list(towns)}, "
          f"{wc.num_history}-frame histories\n")
    print("| cells | cells counted | " + " | ".join(f"layer {i + 1}" for i in range(len(rows['all']))) + " |")
    print("|---|---:|" + "---:|" * len(rows["all"]))
    for k, v in rows.items():
        print(f"| {k} | {counts[k]} | " + " | ".join(f"{x:.3f}" for x in v) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "share": rows, "cells": counts}, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Does spatial context in the occupancy calibration raise the obstacle map's F1? (fidelity.md, v8)

The shipped calibration (`policies/calibration.py`) reads each BEV column alone: `p = sigmoid(a s + b + c o)`
from its score `s` and occlusion `o`. Obstacles span several 1.6 m cells, so a cell's neighbours might say more.
This fits richer read-outs on the same fit clips (towns 5000, 5001) and scores the map within 12 m, at the fit
clips' best threshold, on the default (validation) towns and on the test split's towns:

- `base`: the shipped features `[s, 1, o]`;
- `+pool3`, `+pool5`: the 3x3 (5x5) max and mean of `s` around the cell;
- `+pool3+range`: and the cell's distance from the LiDAR (and `s` times it);
- `+persist`: and the cell's persistent score: the max of its own score and of every earlier horizon's score
  carried into this horizon's frame by the branch's ego-motions (what a static street keeps; `persistent_scores`);
- `conv`: a small CNN (3x3, 16 channels, two layers) on `[s, o, horizon one-hot]`, trained by BCE on the fit cells.

It also prints the shipped read-out's F1 per town, to show how much of the gap between the two sets of towns
is one town.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/map_calibration_features.py --json docs/results/map_calibration_features_v8.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from calibrate_occupancy import FIT_TOWNS, best_threshold, collect, map_f1  # noqa: E402
from mbrl_rollouts import load_model, world_config_for  # noqa: E402

TEST_TOWNS = (2000000, 2000001, 2000002, 2000003)


def persistent_scores(S: torch.Tensor, actions: torch.Tensor, lidar_to_ego, grid) -> torch.Tensor:
    """`P_t = max(S_t, P_{t-1} carried into frame t by action t)`, `P_0 = S_0`: scores `[N, T, H, W]`, `actions
    [N, T, 3]` -> `[N, T, H, W]`. Cells carried in from outside the grid keep their own score."""
    from vidar_world.model.attention import carry_bev

    N, T, H, W = S.shape
    L = torch.as_tensor(np.asarray(lidar_to_ego), dtype=torch.float32).expand(N, 4, 4)
    lift = float(S.max() - S.min()) + 1.0  # carry S + lift: zeros from outside stay below every score
    P = [S[:, 0]]
    for t in range(1, T):
        carried = carry_bev((P[-1] + lift)[:, None], actions[:, t:t + 1].float(), L, grid)[:, 0] - lift
        P.append(torch.maximum(S[:, t], carried))
    return torch.stack(P, 1)


def features(S, cal, grid, kind: str, P=None) -> torch.Tensor:
    """Scores `[N, T, H, W]` -> features `[N, T, H, W, d]` of the read-out `kind` (`P`: `persistent_scores`)."""
    _, occ = cal.probability(S, grid, with_occlusion=True)
    N, T, H, W = S.shape
    x = S.reshape(N * T, 1, H, W)
    pooled = lambda k: [F.max_pool2d(x, k, 1, k // 2).view(N, T, H, W),
                        F.avg_pool2d(x, k, 1, k // 2, count_include_pad=False).view(N, T, H, W)]
    fs = [S, torch.ones_like(S), occ]
    if "pool3" in kind:
        fs += pooled(3)
    if "pool5" in kind:
        fs += pooled(5)
    if "range" in kind:
        c = -grid.xy_range + (torch.arange(H) + 0.5) * grid.cell_xy
        r = ((c[:, None] ** 2 + c[None, :] ** 2).sqrt() / 12.0).expand(N, T, H, W)
        fs += [r, S * r]
    if "persist" in kind:
        if P is None:
            raise ValueError(f"features: read-out {kind!r} needs the persistent scores (P)")
        fs += [P]
    return torch.stack(fs, -1)


def logistic_readout(data, cal, grid, mask, kind: str) -> dict:
    """Per-horizon logistic regression on `features(kind)` fitted on data["fit"] -> probabilities per split."""
    from vidar_world.policies.calibration import fit_logistic

    X, Y = features(data["fit"][0], cal, grid, kind, data["fit"][2]), data["fit"][1]
    w = torch.tensor([fit_logistic(X[:, t][:, mask].reshape(-1, X.shape[-1]).numpy(), Y[:, t][:, mask].numpy().ravel())
                      for t in range(X.shape[1])], dtype=torch.float32)  # [T, d]
    return {k: torch.sigmoid((features(S, cal, grid, kind, P) * w.view(1, -1, 1, 1, w.shape[-1])).sum(-1))
            for k, (S, _, P) in data.items()}


def conv_readout(data, cal, grid, mask, steps: int = 300, seed: int = 0) -> dict:
    torch.manual_seed(seed)

    def inputs(S):
        _, occ = cal.probability(S, grid, with_occlusion=True)
        N, T, H, W = S.shape
        hz = torch.eye(T).view(1, T, T, 1, 1).expand(N, T, T, H, W)
        return torch.cat([S.unsqueeze(2) / 5, occ.unsqueeze(2), hz], 2).reshape(N * T, 2 + T, H, W)

    T = data["fit"][0].shape[1]
    net = torch.nn.Sequential(torch.nn.Conv2d(2 + T, 16, 3, padding=1), torch.nn.ReLU(),
                              torch.nn.Conv2d(16, 16, 3, padding=1), torch.nn.ReLU(), torch.nn.Conv2d(16, 1, 1))
    X, Y = inputs(data["fit"][0]), data["fit"][1].reshape(-1, 1, *mask.shape).float()
    m = mask.view(1, 1, *mask.shape).expand_as(Y)
    opt = torch.optim.Adam(net.parameters(), 3e-3)
    for _ in range(steps):
        i = torch.randint(0, X.shape[0], (64,))
        loss = F.binary_cross_entropy_with_logits(net(X[i])[m[i]], Y[i][m[i]])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return {k: torch.sigmoid(net(inputs(S))).view(S.shape) for k, (S, _, _) in data.items()}


def f1_rows(probs: dict, data: dict, mask) -> dict:
    """The fit clips' best threshold (one for all horizons), and F1 per horizon on val and test."""
    thr = best_threshold(probs["fit"][:, :, mask].numpy().ravel(), data["fit"][1][:, :, mask].numpy().ravel())
    row = {"threshold": thr}
    for split in ("val", "test"):
        p, y = probs[split][:, :, mask], data[split][1][:, :, mask]
        row[split] = [map_f1(p[:, t].numpy().ravel() > thr, y[:, t].numpy().ravel())[2] for t in range(p.shape[1])]
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="pretrained")
    ap.add_argument("--fit-clips", type=int, default=32)
    ap.add_argument("--test-clips", type=int, default=16, help="clips of each of the two sets of towns")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from vidar_world.envs.core import DEFAULT_TOWN_SEEDS as VAL_TOWNS
    from vidar_world.policies.calibration import fit_calibration, near_mask

    t0 = time.perf_counter()
    model = load_model(args.checkpoint)
    wc, grid = world_config_for(args.checkpoint, model), model.config.grid
    # the seeds calibrate_occupancy.py uses: fit clips seed 0, measured clips seed 1
    data = {}
    for split, towns, n, seed, desc in (("fit", FIT_TOWNS, args.fit_clips, 0, "fit clips"),
                                        ("val", VAL_TOWNS, args.test_clips, 1, "default towns"),
                                        ("test", TEST_TOWNS, args.test_clips, 1, "test towns")):
        S, Y, _, _, A, L = collect(model, wc, towns, n, seed, desc)
        data[split] = (S, Y, persistent_scores(S, A, L, grid))  # [N, T, H, W] each
    mask = near_mask(grid, 12.0)
    cal = fit_calibration(data["fit"][0], data["fit"][1], grid, 12.0)
    rows = {kind: f1_rows(logistic_readout(data, cal, grid, mask, kind), data, mask)
            for kind in ("base", "+pool3", "+pool5", "+pool3+range", "+persist", "+pool3+persist")}
    rows["conv"] = f1_rows(conv_readout(data, cal, grid, mask), data, mask)
    T = data["fit"][0].shape[1]
    hz = " / ".join(f"{0.5 * (t + 1):g}" for t in range(T))
    print(f"\nmap F1 within 12 m at {hz} s ({args.test_clips} clips x 3 branches per set of towns)\n")
    print("| read-out | threshold (fit clips) | default (validation) towns | test towns |\n|---|---:|---|---|")
    for kind, r in rows.items():
        print(f"| {kind} | {r['threshold']:.2f} | " + " | ".join(" / ".join(f"{v:.2f}" for v in r[s]) for s in ("val", "test")) + " |")
    # per town, the shipped read-out (refitted on the shipped file's fit clips): clip i is of town i % 4, and each clip has 3 branches
    base = {k: cal.probability(S, grid) for k, (S, _, _) in data.items()}
    thr = rows["base"]["threshold"]
    per_town = {}
    print(f"\nThe shipped read-out, refitted as shipped (p > {thr:.2f}), per town, all horizons:\n\n| town | obstacle rate | precision | recall | F1 |\n|---|---:|---:|---:|---:|")
    for split, towns in (("val", VAL_TOWNS), ("test", TEST_TOWNS)):
        town_of = (torch.arange(data[split][0].shape[0]) // 3) % len(towns)
        for k, town in enumerate(towns):
            sel = town_of == k
            p, y = base[split][sel][:, :, mask].numpy().ravel(), data[split][1][sel][:, :, mask].numpy().ravel()
            prec, rec, f1 = map_f1(p > thr, y)
            per_town[town] = {"rate": float(y.mean()), "precision": prec, "recall": rec, "f1": f1}
            print(f"| {town} | {y.mean():.3f} | {prec:.2f} | {rec:.2f} | {f1:.2f} |")
    seconds = time.perf_counter() - t0
    print(f"\n{seconds:.0f} s, 1 torch thread.")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "readouts": rows, "per_town": per_town, "seconds": seconds},
                                              indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

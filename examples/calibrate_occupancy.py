"""Fit and measure the occupancy calibration of a checkpoint (policies/calibration.py).

Fits `p = sigmoid(a_t s + b_t + c_t o)` per horizon on clips of validation towns the
scored episodes never use, then measures on clips of `--test-towns` (default: the envs' default
towns, the first four of the validation split; the dataset's test split starts at 2000000):
expected calibration error per horizon against the raw `sigmoid(logit - null)`,
a reliability diagram, how well the uncertainty (entropy, occlusion) predicts where the
imagined map is wrong (AUROC), and predicted-vs-true collisions of constant-action
branches (precision / recall of `P_crash > 0.5` and of the env's present rule).

    python examples/calibrate_occupancy.py --fit-clips 32 --test-clips 16 \
        --save vidar_world/assets/vidar_default.calibration.json --out docs/results/calibration_v2
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mbrl_rollouts import checkpoint_path, load_model, parse_town_seeds, world_config_for  # noqa: E402

FIT_TOWNS = (5000, 5001)  # not training, not test towns (the same as mbrl_rollouts --calibrate)
HORIZON = 6


def branch_actions(clip) -> torch.Tensor:
    """`[3, 6, 3]`: the logged future, and the logged speed held straight / with a gentle left / right yaw."""
    logged = torch.as_tensor(clip.future_actions[:HORIZON], dtype=torch.float32)
    dx = float(logged[:, 0].mean())
    steady = lambda yaw: torch.tensor([[dx, 0.0, yaw]] * HORIZON)
    return torch.stack([logged, steady(0.08), steady(-0.08)])


@torch.no_grad()
def collect(model, world_config, towns, num_clips: int, seed: int, desc: str, on_clip=None):
    """Scores `[N, T, H, W]`, true maps `[N, T, H, W]`, raw footprint probabilities `[N, T]` (the env's rule),
    true collisions `[N, T]` and actions `[N, T, 3]` of `num_clips` clips x 3 branches.
    `on_clip(world, clip, now, actions [3, T, 3])`, if given, is called for each clip (benchmarks that need
    more of the same clips)."""
    from tqdm import tqdm

    from vidar_world.clip import collate
    from vidar_world.envs.core import get_world
    from vidar_world.envs.imagine import branch_rollout
    from vidar_world.policies.calibration import column_scores
    from vidar_world.policies.truth import synthtown_rollout

    grid = model.config.grid
    rng = np.random.default_rng(seed)
    S, Y, P, C, A = [], [], [], [], []
    for i in tqdm(range(num_clips), desc=desc, unit="clip"):
        world = get_world(towns[i % len(towns)], world_config)
        clip = world.clip(int(rng.integers(256)), num_history=world_config.num_history, num_future=HORIZON)
        batch = collate([clip])
        batch.images = batch.images.contiguous()
        state = model.encode_batch(batch)
        acts = branch_actions(clip)
        out = branch_rollout(model, state, acts, directions=np.array([[1.0, 0.0, 0.0]]))
        now = clip.now
        truth = synthtown_rollout(world, clip.ego_poses[clip.num_history - 1], now, grid, world.lidar_to_ego)(acts)
        if on_clip is not None:
            on_clip(world, clip, now, acts)
        S.append(column_scores(out["logits"], grid, world.lidar_to_ego))
        Y.append(truth["occupancy"])
        P.append(out["collision_prob"])
        C.append(truth["collision"])
        A.append(acts)
    return torch.cat(S), torch.cat(Y).bool(), torch.cat(P), torch.cat(C).bool(), torch.cat(A), world.lidar_to_ego


def checkpoint_file_id(spec: str) -> str:
    """The calibration's checkpoint id: the file's hash ("" for the untrained random models)."""
    from vidar_world.policies.calibration import checkpoint_id

    return "" if spec.startswith("random") else checkpoint_id(checkpoint_path(spec))


def reliability_png(curves: dict, path: Path, bins: int, towns: str = "test towns") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vidar_world.policies.calibration import reliability

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for name, (p, y) in curves.items():
        conf, freq, count = reliability(p, y, bins)
        ok = count > 0
        axes[0].plot(conf[ok], freq[ok], "o-", label=name)
        axes[1].bar(np.arange(bins)[ok] + (0.4 if "calibrated" in name else 0.0), count[ok], width=0.4, label=name)
    axes[0].plot([0, 1], [0, 1], "k--", lw=0.8)
    axes[0].set(xlabel="predicted obstacle probability", ylabel="observed obstacle frequency", xlim=(0, 1), ylim=(0, 1),
                title=f"reliability, {towns}, cells within 12 m, all horizons")
    axes[0].legend(fontsize=8)
    axes[1].set(yscale="log", xlabel=f"probability bin (of {bins})", ylabel="cells", title="cells per bin")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def map_f1(pred: np.ndarray, true: np.ndarray) -> tuple[float, float, float]:
    """Precision, recall and F1 of a thresholded obstacle map `pred` against the true one (bool arrays)."""
    t = true > 0.5
    tp, fp, fn = int((pred & t).sum()), int((pred & ~t).sum()), int((~pred & t).sum())
    prec, rec = tp / max(tp + fp, 1), tp / max(tp + fn, 1)
    return prec, rec, 2 * prec * rec / max(prec + rec, 1e-9)


def best_threshold(p: np.ndarray, y: np.ndarray) -> float:
    """The map threshold (0.1-0.9 by 0.05) with the best F1 of `p > threshold` against `y` (one for all horizons:
    with 5-8 % obstacle cells, p > 0.5 is not where precision and recall balance)."""
    return round(float(max(np.arange(0.1, 0.91, 0.05), key=lambda q: map_f1(np.asarray(p) > q, np.asarray(y))[2])), 2)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="pretrained")
    ap.add_argument("--fit-clips", type=int, default=32)
    ap.add_argument("--test-clips", type=int, default=16)
    ap.add_argument("--near", type=float, default=12.0, help="cells within this many metres of the LiDAR count")
    ap.add_argument("--bins", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--history", type=int, default=None,
                    help="camera frames of history per clip (default: the env's 2, what the planners encode)")
    ap.add_argument("--test-towns", default=None,
                    help="comma list of the towns the calibration is measured on (default: the envs' default towns, the "
                         "first four of the validation split; the test split's are 2000000,2000001,2000002,2000003)")
    ap.add_argument("--save", default=None, help="write the fitted calibration JSON here")
    ap.add_argument("--out", default="out/calibration")
    ap.add_argument("--threads", type=int, default=int(os.environ.get("OMP_NUM_THREADS", "2")))
    args = ap.parse_args(argv)
    if args.fit_clips < 1 or args.test_clips < 1:
        ap.error("--fit-clips and --test-clips must be >= 1")
    if args.history is not None and args.history < 1:
        ap.error("--history must be >= 1")
    torch.set_num_threads(max(1, args.threads))
    from vidar_world.envs.core import DEFAULT_TOWN_SEEDS
    from vidar_world.envs.imagine import resolve_collision_threshold
    from vidar_world.policies.calibration import (auroc, binary_entropy, expected_calibration_error, fit_calibration,
                                                  near_mask)
    from vidar_world.policies.costs import CostConfig, OccupancyCost
    from vidar_world.policies.scoring import precision_recall

    t0 = time.perf_counter()
    model = load_model(args.checkpoint)
    wc = world_config_for(args.checkpoint, model, args.history)
    grid = model.config.grid
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fit = collect(model, wc, FIT_TOWNS, args.fit_clips, args.seed, "fit clips")
    cal = fit_calibration(fit[0], fit[1], grid, args.near,
                          fitted_on=f"{args.fit_clips} clips x 3 branches of towns {list(FIT_TOWNS)}, {args.checkpoint}",
                          checkpoint=checkpoint_file_id(args.checkpoint))
    if args.save:
        cal.save(args.save)
    test_towns = parse_town_seeds(args.test_towns) if args.test_towns else DEFAULT_TOWN_SEEDS
    S, Y, P, C, A, L = collect(model, wc, test_towns, args.test_clips, args.seed + 1, "test clips")
    m = near_mask(grid, args.near)
    # the map threshold with the best F1 on the fit clips, applied to the test clips
    thr = best_threshold(cal.probability(fit[0], grid)[:, :, m].numpy().ravel(), fit[1][:, :, m].numpy().ravel())
    p_cal, occ = cal.probability(S, grid, with_occlusion=True)
    p_raw = torch.sigmoid(S)
    p0 = torch.sigmoid(torch.tensor([r[0] for r in cal.score_only]).view(-1, 1, 1) * S
                       + torch.tensor([r[1] for r in cal.score_only]).view(-1, 1, 1))
    sel = lambda x, t: x[:, t][:, m].numpy().ravel()
    lines = [f"Occupancy calibration of `{args.checkpoint}` ({wc.num_history}-frame histories): fitted on {cal.fitted_on}; "
             f"measured on {args.test_clips} clips x 3 branches (logged, steady left, steady right) of the towns {list(test_towns)}, cells within "
             f"{args.near:.0f} m; ECE over {args.bins} equal-width bins.", "",
             "| horizon | obstacle rate | ECE raw sigmoid(logit - null) | ECE score only | ECE calibrated | Brier calibrated |"
             " AUROC error: entropy | AUROC error: occlusion | map F1 at p > 0.5 (precision / recall) |"
             f" map F1 at p > {thr:.2f} (best on the fit clips) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---|---|"]
    rows = []
    for t in range(S.shape[1]):
        y = sel(Y.float(), t)
        pc = sel(p_cal, t)
        wrong = (pc > 0.5) != (y > 0.5)
        prec, rec, f1 = map_f1(pc > 0.5, y)
        prec_t, rec_t, f1_t = map_f1(pc > thr, y)
        row = {"horizon_s": 0.5 * (t + 1), "rate": float(y.mean()),
               "ece_raw": expected_calibration_error(sel(p_raw, t), y, args.bins),
               "ece_score_only": expected_calibration_error(sel(p0, t), y, args.bins),
               "ece": expected_calibration_error(pc, y, args.bins), "brier": float(((pc - y) ** 2).mean()),
               "auroc_entropy": auroc(sel(binary_entropy(p_cal), t), wrong), "auroc_occlusion": auroc(sel(occ, t), wrong),
               "map_precision": prec, "map_recall": rec, "map_f1": f1,
               "map_threshold": float(thr), "map_f1_at_threshold": f1_t, "map_precision_at_threshold": prec_t,
               "map_recall_at_threshold": rec_t}
        rows.append(row)
        lines.append(f"| {row['horizon_s']:.1f} s | {row['rate']:.3f} | {row['ece_raw']:.3f} | {row['ece_score_only']:.3f} | "
                     f"{row['ece']:.3f} | {row['brier']:.3f} | {row['auroc_entropy']:.2f} | {row['auroc_occlusion']:.2f} | "
                     f"{row['map_f1']:.2f} ({prec:.2f} / {rec:.2f}) | {f1_t:.2f} ({prec_t:.2f} / {rec_t:.2f}) |")
    # occluded cells: do they read as free?
    o, y_all, pc_all = occ[:, :, m].numpy().ravel(), Y[:, :, m].numpy().ravel(), p_cal[:, :, m].numpy().ravel()
    hid = o > 0.5
    lines += ["", f"Occluded cells (occlusion > 0.5, {hid.mean():.1%} of cells): true obstacle rate {y_all[hid].mean():.3f}, "
              f"mean calibrated p {pc_all[hid].mean():.3f}, mean raw sigmoid {p_raw[:, :, m].numpy().ravel()[hid].mean():.3f}."]
    # predicted vs true collisions of the branches over 6 steps
    p_crash = OccupancyCost(grid, L, CostConfig(footprint_union=True)).crash_probability(p_cal, A)
    true_any = C.any(1).numpy()
    pr_cal = precision_recall(p_crash.numpy() > 0.5, true_any)
    th = resolve_collision_threshold(model, None)
    pr_env = precision_recall((P > th).any(1).numpy(), true_any)
    lines += ["", f"Predicted vs true collisions within 3 s over the {len(true_any)} test branches ({pr_cal['true']} truly collide):", "",
              "| rule | precision | recall | predicted |", "|---|---:|---:|---:|",
              f"| calibrated: P_crash > 0.5 (footprint union, swept) | {pr_cal['precision']:.2f} | {pr_cal['recall']:.2f} | {pr_cal['predicted']} |",
              f"| env flag: sigmoid(logit - null) > {th:g} on the footprint (the checkpoint's threshold) | {pr_env['precision']:.2f} | {pr_env['recall']:.2f} | {pr_env['predicted']} |",
              "", f"{time.perf_counter() - t0:.0f} s, {args.threads} torch thread(s). "
              f"Command: `python examples/calibrate_occupancy.py --checkpoint {args.checkpoint} --fit-clips {args.fit_clips} "
              f"--test-clips {args.test_clips}" + (f" --history {args.history}" if args.history else "")
              + (f" --test-towns {args.test_towns}" if args.test_towns else "") + "`."]
    md = "\n".join(lines) + "\n"
    print(md)
    (out / "calibration.md").write_text(md)
    (out / "calibration.json").write_text(json.dumps({"args": vars(args), "horizons": rows, "calibration": cal.to_dict(),
                                                      "collisions": {"calibrated": pr_cal, "env": pr_env}}, indent=1))
    reliability_png({"raw sigmoid(logit - null)": (p_raw[:, :, m].numpy(), Y[:, :, m].numpy()),
                     "calibrated": (p_cal[:, :, m].numpy(), Y[:, :, m].numpy())}, out / "reliability.png", args.bins,
                    f"towns {', '.join(str(t) for t in test_towns)}")
    print(f"wrote {out}/calibration.md, calibration.json, reliability.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

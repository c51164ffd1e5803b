"""Does imagination predict the collisions the true world has? Precision / recall over the planning episodes.

From the start of each `SynthTown-v0` episode of `examples/mbrl_rollouts.py` (same env
seeds, so the same scenes), a fan of constant ego-motions (3 speeds x straight / left /
right, 3 s) is rolled out in the model's imagination from the episode's camera history
and in the true world. A branch is predicted to collide when its crash probability
exceeds 0.5 (or `--threshold`), under these rules:
- calibrated (max): `P_crash = 1 - prod_t (1 - max over the swept footprint of p)`, p the
  calibrated occupancy (policies/calibration.py): what the risk planners use;
- calibrated (union): the same with `1 - prod(1 - p)` over the footprint cells;
- env flag: `sigmoid(logit - null)` on the footprint, its max over the steps: exactly
  `ViDAR-Imagine-v0`'s flag at any step, whose threshold is the checkpoint's
  (`ModelConfig.collision_threshold`, the default of `--threshold`);
- box read: the same score read by trilinear interpolation at points inside the ego box
  (`envs.rewards.box_occupancy`) instead of over every cell the box touches: a diagnostic of
  whether the footprint's 1.6 m cells, not the model, make the flag's errors (read in the sweep);
- "... or returns": a branch also collides on a return that stood still over the episode's two
  history sweeps (envs/observed.py: what the ego's own LiDAR shows): for the env flag where
  such a return lies inside the ego box along the branch (the points themselves:
  `ViDAR-Imagine-v0(observed_collisions="still")`), for calibrated (max) where the swept footprint's
  cells hold one (the map the `*_risk_obs` planners plan on);
- "env flag or returns, moving": on any return of the newest history sweep inside the ego box, those of
  objects that moved between the two sweeps carried on at their velocity (`observed_collisions=True`);
- "returns alone, moving": the same returns without the model (0 or 1 a branch): what the model adds to them.
A second table sweeps the threshold (precision / recall of each rule at 0.1 ... 0.95), and the
last line names the env flag's threshold with the highest min(precision, recall) on these starts.
Choose it on validation starts (`--seed 1000 --episodes 48`: other clips of the envs' default towns, the
first four of the validation split; for v7 also `--town-seeds 1000004,...,1000011 --episodes 96`, the two
runs' branches summed by `--pool`), ship it with
`python -m vidar_world.checkpoints export SRC DST --readout collision_threshold=X`, and read it on
starts of the test split's towns (`--seed 0 --town-seeds 2000000,2000001,2000002,2000003`).

    python examples/collision_agreement.py --episodes 16
    python examples/collision_agreement.py --pool RUN_A/collision_agreement.json RUN_B/collision_agreement.json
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
from mbrl_rollouts import load_calibration, load_model, town_kwargs, world_config_for  # noqa: E402

SPEEDS = (2.5, 5.0, 7.5)  # m per 0.5 s
SWEEP = tuple(round(0.05 * i, 2) for i in range(2, 20))  # 0.1 ... 0.95
YAWS = (0.0, 0.12, -0.12)  # rad per 0.5 s
STEPS = 6
OBSERVED_FLAG = "env flag or returns"  # ViDAR-Imagine-v0(observed_collisions="still")'s flag: its own threshold
OBSERVED_MOVING = "env flag or returns, moving"  # observed_collisions=True: the objects that moved, carried on, too
SWEEPS_ALONE = "returns alone, moving"  # no model: 0 / 1 a branch, the same at every threshold
SCORES = ("env flag", "box read", OBSERVED_FLAG, OBSERVED_MOVING, SWEEPS_ALONE)  # scores with a threshold of their own (the rest: probabilities)


def fan() -> torch.Tensor:
    """`[9, STEPS, 3]` constant ego-motions."""
    return torch.tensor([[[dx, 0.0, yaw]] * STEPS for dx in SPEEDS for yaw in YAWS], dtype=torch.float32)


@torch.no_grad()
def episode_branches(model, cal, env, seed: int) -> dict:
    """Crash probabilities of the fan under each rule, and the true collisions, from the start of episode `seed`."""
    from vidar_world.envs.imagine import branch_rollout
    from vidar_world.envs.rewards import box_occupancy, box_points
    from vidar_world.policies.calibration import column_scores
    from vidar_world.policies.costs import OccupancyCost
    from vidar_world.policies.imagination import CameraHistory, _env_now
    from vidar_world.envs.observed import OwnSweeps
    from vidar_world.policies.truth import synthtown_rollout

    grid = model.config.grid
    _, info = env.reset(seed=seed)
    history = CameraHistory(model, env.unwrapped.world.config.num_history)
    clip = history.start_episode(env, info)
    state = history.encode(env)
    acts = fan()
    L = env.unwrapped.lidar_to_ego
    out = branch_rollout(model, state, acts, directions=np.array([[1.0, 0.0, 0.0]]))
    p = cal.probability(column_scores(out["logits"], grid, L, cal.cost_config()), grid)
    rules = {}
    cost = {union: OccupancyCost(grid, L, cal.cost_config(footprint_union=union)) for union in (False, True)}
    for name, union in (("calibrated (max)", False), ("calibrated (union)", True)):
        rules[name] = cost[union].crash_probability(p, acts).numpy()
    rules["env flag"] = out["collision_prob"].max(1).values.numpy()  # > threshold at some step <=> the env's flag
    logits = out["logits"].flatten(0, 1)  # [K * T, Z, H, W]
    box = box_occupancy(logits, torch.as_tensor(box_points(L)), grid)
    rules["box read"] = box.view(acts.shape[:2]).max(1).values.numpy()
    seen = OwnSweeps.of_clip(clip, grid)  # what ViDAR-Imagine-v0(observed_collisions="still") holds at this reset
    seen_maps = seen.maps(acts)  # [K, T, H, W]
    hit = seen.hits(acts).any(1).numpy().astype(np.float64)  # the env's ego box: 0 or 1 a branch
    rules[OBSERVED_FLAG] = np.maximum(rules["env flag"], hit)
    rules["calibrated (max) or returns"] = cost[False].crash_probability(torch.maximum(p, seen_maps), acts).numpy()
    moving = OwnSweeps.of_clip(clip, grid, moving=True)  # and with observed_collisions=True
    rules[SWEEPS_ALONE] = moving.hits(acts).any(1).numpy().astype(np.float64)
    rules[OBSERVED_MOVING] = np.maximum(rules["env flag"], rules[SWEEPS_ALONE])
    pose, t = _env_now(env)
    truth = synthtown_rollout(env.unwrapped.world, pose, t, grid, L)(acts)["collision"].any(1).numpy()
    return {"rules": rules, "true": truth}


def balanced_threshold(sweep: dict) -> float:
    """The threshold of `sweep` ({"0.5": {"precision", "recall"}, ...}) with the highest min(precision, recall);
    ties go to the threshold nearest 0.5 (a flat optimum then moves the flag least)."""
    score = lambda th: (min(sweep[th]["precision"], sweep[th]["recall"]), -abs(float(th) - 0.5))
    return float(max(sweep, key=score))


def sweep_of(prob: np.ndarray, true: np.ndarray) -> dict:
    """{"0.1": precision_recall(prob > 0.1, true), ...} over `SWEEP`."""
    from vidar_world.policies.scoring import precision_recall

    return {f"{th:g}": precision_recall(prob > th, true) for th in SWEEP}


def sweep_rows(sweeps: dict) -> list[str]:
    """The Markdown table of `{rule: sweep_of(...)}`: one row per threshold, "precision / recall" per rule."""
    lines = ["| threshold | " + " | ".join(sweeps) + " |", "|---:|" + "---|" * len(sweeps)]
    for th in SWEEP:
        cells = (sweeps[n][f"{th:g}"] for n in sweeps)
        lines.append(f"| {th:g} | " + " | ".join(f"{c['precision']:.2f} / {c['recall']:.2f}" for c in cells) + " |")
    return lines


def pool(paths: list[str]) -> tuple[str, dict]:
    """Precision / recall over the branches of several saved runs (the per-branch scores of their JSONs), per rule
    and threshold of the sweep, and each score's balanced threshold: a threshold chosen on more towns than one
    run holds. Rules missing from a run are left out; runs of different checkpoints are refused."""
    saved = [json.loads(Path(p).read_text()) for p in paths]
    ckpts = {d["args"]["checkpoint"] for d in saved}
    if len(ckpts) != 1:
        raise ValueError(f"--pool: the runs scored different checkpoints {sorted(ckpts)}; pool runs of one checkpoint")
    runs = [d["branches"] for d in saved]
    names = [n for n in runs[0] if n != "true" and all(n in r for r in runs)]
    true = np.concatenate([np.asarray(r["true"], bool) for r in runs])
    sweeps = {n: sweep_of(np.concatenate([np.asarray(r[n], float) for r in runs]), true) for n in names}
    best = {n: balanced_threshold(sweeps[n]) for n in names if n in SCORES}
    lines = [f"Pooled: {len(true)} branches of {len(paths)} runs of `{ckpts.pop()}` ({int(true.sum())} truly collide): "
             + ", ".join(f"`{p}`" for p in paths) + ".", "", *sweep_rows(sweeps), "",
             "The threshold with the highest min(precision, recall) over the pooled branches: "
             + ", ".join(f"{n} {b:g}" for n, b in best.items()) + "."]
    return "\n".join(lines) + "\n", {"runs": list(paths), "sweep": sweeps, "balanced_thresholds": best}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="pretrained")
    ap.add_argument("--calibration", default=None, help="default: the JSON beside the checkpoint")
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0, help="episode i uses env seed seed + i (as mbrl_rollouts)")
    ap.add_argument("--town-seeds", default=None,
                    help="comma list of SynthTown seeds (default: the envs' default towns, the first four of the "
                         "validation split; the test split's are 2000000,2000001,2000002,2000003)")
    ap.add_argument("--threshold", type=float, default=None, help="default: the checkpoint's collision_threshold")
    ap.add_argument("--out", default="out/collision_agreement")
    ap.add_argument("--threads", type=int, default=int(os.environ.get("OMP_NUM_THREADS", "2")))
    ap.add_argument("--pool", nargs="+", metavar="JSON", default=None,
                    help="no rollouts: pool the branches of saved runs' collision_agreement.json files (of one "
                         "checkpoint) and sweep them; the other options but --out are not used")
    args = ap.parse_args(argv)
    if args.pool:
        md, res = pool(args.pool)
        print(md)
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "pooled.md").write_text(md)
        (Path(args.out) / "pooled.json").write_text(json.dumps(res, indent=1))
        return 0
    if args.episodes < 1 or not (args.threshold is None or 0 < args.threshold < 1):
        ap.error("--episodes must be >= 1 and --threshold in (0, 1)")
    torch.set_num_threads(max(1, args.threads))
    from tqdm import tqdm

    from vidar_world.envs.imagine import resolve_collision_threshold
    from vidar_world.envs.synthtown_env import SynthTownEnv
    from vidar_world.policies.calibration import expected_calibration_error
    from vidar_world.policies.scoring import precision_recall

    t0 = time.perf_counter()
    model = load_model(args.checkpoint)
    # the calibrated rules are probabilities (0.5); the env flag is a score with the checkpoint's own threshold
    flag_threshold = resolve_collision_threshold(model, args.threshold)
    observed_threshold = resolve_collision_threshold(model, args.threshold, observed_collisions="still")
    moving_threshold = resolve_collision_threshold(model, args.threshold, observed_collisions="moving")
    prob_threshold = 0.5 if args.threshold is None else args.threshold
    cal = load_calibration(args)
    env = SynthTownEnv(world_config=world_config_for(args.checkpoint, model), action_mode="ego_motion", horizon=STEPS,
                       **town_kwargs(args))
    per = [episode_branches(model, cal, env, args.seed + i) for i in tqdm(range(args.episodes), desc="episodes")]
    true = np.concatenate([e["true"] for e in per])
    lines = [f"Predicted vs true collisions: {args.episodes} episode starts (env seeds {args.seed}..{args.seed + args.episodes - 1}, "
             f"towns {list(env.unwrapped.core.town_seeds)}) "
             f"x {len(fan())} constant ego-motions over {STEPS * 0.5:.0f} s ({int(true.sum())} of {len(true)} branches truly collide); "
             f"checkpoint `{args.checkpoint}`, a branch predicted to collide when its crash probability > {prob_threshold:g} "
             f"(calibrated rules) or its env score > {flag_threshold:g} (env flag: "
             f"{'the checkpoint' + chr(39) + 's collision_threshold' if args.threshold is None else '--threshold'}; "
             f"{OBSERVED_FLAG}: > {observed_threshold:g}, "
             f"{'the checkpoint' + chr(39) + 's observed_collision_threshold' if args.threshold is None else '--threshold'}; "
             f"{OBSERVED_MOVING}: > {moving_threshold:g}, "
             f"{'its observed_moving_collision_threshold' if args.threshold is None else '--threshold'}; "
             "the box read at its best threshold on these starts, which flatters it).", "",
             "| rule | threshold | precision | recall | predicted | ECE of the crash probability |",
             "|---|---:|---:|---:|---:|---:|"]
    results, probs = {}, {}
    for name in per[0]["rules"]:
        prob = probs[name] = np.concatenate([e["rules"][name] for e in per])
        score = name in SCORES  # a score with its own threshold, not a probability
        rule_th = {"env flag": flag_threshold, OBSERVED_FLAG: observed_threshold, OBSERVED_MOVING: moving_threshold}.get(name, prob_threshold)
        sweep = sweep_of(prob, true)
        if name == "box read":  # no shipped threshold: its best on these starts (optimistic; the sweep shows all)
            rule_th = balanced_threshold(sweep)
        pr = precision_recall(prob > rule_th, true)
        pr["threshold"] = rule_th
        pr["ece"] = float("nan") if score else expected_calibration_error(prob, true, 5)
        pr["sweep"] = sweep
        results[name] = pr
        ece = "- (a score)" if score else f"{pr['ece']:.3f}"
        lines.append(f"| {name} | {rule_th:g} | {pr['precision']:.2f} | {pr['recall']:.2f} | {pr['predicted']} | {ece} |")
    lines += ["", "Precision / recall per threshold (a branch predicted to collide when its probability > threshold):", "",
              *sweep_rows({n: r["sweep"] for n, r in results.items()})]
    best = balanced_threshold(results["env flag"]["sweep"])
    best_box = results["box read"]["threshold"]
    at = lambda name, th: results[name]["sweep"][f"{th:g}"]
    best_seen = balanced_threshold(results[OBSERVED_FLAG]["sweep"])
    best_moving = balanced_threshold(results[OBSERVED_MOVING]["sweep"])
    lines += ["", "The threshold with the highest min(precision, recall) on these starts: env flag "
              f"{best:g} ({at('env flag', best)['precision']:.2f} / {at('env flag', best)['recall']:.2f}), box read "
              f"{best_box:g} ({at('box read', best_box)['precision']:.2f} / {at('box read', best_box)['recall']:.2f}), "
              f"{OBSERVED_FLAG} {best_seen:g} ({at(OBSERVED_FLAG, best_seen)['precision']:.2f} / "
              f"{at(OBSERVED_FLAG, best_seen)['recall']:.2f}), {OBSERVED_MOVING} {best_moving:g} "
              f"({at(OBSERVED_MOVING, best_moving)['precision']:.2f} / {at(OBSERVED_MOVING, best_moving)['recall']:.2f})."]
    lines += ["", f"{time.perf_counter() - t0:.0f} s, {args.threads} torch thread(s). Command: "
              f"`python examples/collision_agreement.py --checkpoint {args.checkpoint} --episodes {args.episodes} --seed {args.seed}"
              f"{' --town-seeds ' + args.town_seeds if args.town_seeds else ''}`."]
    md = "\n".join(lines) + "\n"
    print(md)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "collision_agreement.md").write_text(md)
    branches = {"true": true.tolist(), **{n: p.tolist() for n, p in probs.items()}}  # unrounded: the sweep recounts exactly
    (out / "collision_agreement.json").write_text(json.dumps({"args": vars(args), "results": results, "balanced_threshold": best,
                                                                 "balanced_threshold_box": best_box,
                                                                 "branches": branches}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

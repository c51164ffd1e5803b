"""Why did a planner crash? Replay one episode and read every executed plan in its own map and in the truth.

Drives one `examples/mbrl_rollouts.py` episode (same seeds: the same drive, deterministic) with one
planner on the imagined map (`cem_risk`, `mppi_risk`, `cem_risk_obs`, `mppi_risk_obs`). After each plan
the plan itself, `[T, 3]`, is rolled out once more from the same history in the planner's own map and in the
true world (`policies/truth.py`); per planned step it prints

- `map`: the planner's collision term (max of its map over the swept footprint);
- `true`: whether the true world has an obstacle there (1 / 0);
- `at true cells`: the planner's map at the cells of the swept footprint the true world occupies: how sure
  the map was of the obstacle the plan drives into (0 where the step is truly free).

A collision whose `at true cells` stays near a free cell's level over the plans before it was invisible to
the map; one the map saw (a few tenths) and the plan drove into anyway is the cost's or the planner's.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/plan_replay.py --policy cem_risk --seed 7 \
        --town-seeds 2000000,2000001,2000002,2000003 --json docs/results/plan_replay_cem_risk_testtowns_seed7.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import mbrl_rollouts as mbrl  # noqa: E402

PLANNERS = ("cem_risk", "mppi_risk", "cem_risk_obs", "mppi_risk_obs")


@torch.no_grad()
def replay(env, policy, seed: int, steps: int) -> dict:
    """Drive episode `seed`; per plan: the plan, its map's and the truth's per-step collision terms."""
    from vidar_world.policies.imagination import _env_now
    from vidar_world.policies.scoring import collision_cause, static_obstacle_hit
    from vidar_world.policies.truth import synthtown_rollout

    obs, info = env.reset(seed=seed)
    policy.reset(seed)
    policy.start_episode(env, info)
    objective, plans, end = policy.make_objective, [], None
    grid = objective.grid
    for n in range(1, steps + 1):
        action = policy.act(obs, env)
        plan = torch.as_tensor(policy.last.actions[None], dtype=torch.float32)  # [1, T, 3]
        occ = objective.rollout(env)(plan)["occupancy"].float()  # the map the planner read (calibrated: "occupancy")
        pose, t = _env_now(env)
        truth = synthtown_rollout(env.unwrapped.world, pose, t, grid, env.unwrapped.lidar_to_ego)(plan)
        true_occ = torch.as_tensor(truth["occupancy"]).float()
        seen, _ = objective.cost.step_terms(occ, None, plan)
        true_coll = torch.as_tensor(truth["collision"]).float()
        true_coll, _ = objective.cost.step_terms(true_occ, true_coll, plan)
        at_true = ((true_occ > 0.5).float() * objective.cost.swept_masks(plan) * occ).amax(dim=(-2, -1))
        plans.append({"step": n, "actions": plan[0].tolist(), "map": seen[0].tolist(), "true": true_coll[0].tolist(),
                      "at_true_cells": at_true[0].tolist()})
        obs, _, _, _, info = env.step(action)
        if info["collision"]:
            u = env.unwrapped
            cause = collision_cause(u.world, u.ego_pose, float(u.core.times[0]), info["ego_motion"])
            end = {"step": n, "cause": cause,
                   "obstacle": static_obstacle_hit(u.world, u.ego_pose) if cause == "static" else None}
            break
    return {"seed": seed, "town": int(env.unwrapped.world.seed), "plans": plans, "collision": end}


def report(res: dict, policy: str) -> str:
    fmt = lambda v: " ".join(f"{x:.3f}" for x in v)
    lines = [f"{policy}, env seed {res['seed']} (town {res['town']}): per plan, per planned step", "",
             "| step | plan dx (m) | map | true | map at the true cells |", "|---:|---|---|---|---|"]
    for p in res["plans"]:
        lines.append(f"| {p['step']} | {' '.join(f'{a[0]:.1f}' for a in p['actions'])} | {fmt(p['map'])} | "
                     f"{' '.join(f'{x:.0f}' for x in p['true'])} | {fmt(p['at_true_cells'])} |")
    c = res["collision"]
    lines += ["", "no collision" if c is None else
              f"collision at step {c['step']}: {c['cause']}" + (f" ({', '.join(c['obstacle'])})" if c["obstacle"] else "")]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", default="cem_risk", choices=PLANNERS)
    ap.add_argument("--seed", type=int, default=0, help="the episode's env seed")
    ap.add_argument("--json", default=None, help="also write the per-plan numbers here")
    known, rest = ap.parse_known_args(argv)
    # everything else is mbrl_rollouts' (--checkpoint, --town-seeds, --observed-*, planner sizes, --threads, ...)
    args = mbrl.parse_args(["--policies", known.policy, "--episodes", "1", "--seed", str(known.seed), *rest])
    torch.set_num_threads(max(1, args.threads))
    import vidar_world  # noqa: F401  (registers the envs)
    from vidar_world.envs.synthtown_env import SynthTownEnv

    model = mbrl.load_model(args.checkpoint)
    wc = mbrl.world_config_for(args.checkpoint, model)
    env = SynthTownEnv(world_config=wc, action_mode="ego_motion", horizon=args.steps, **mbrl.town_kwargs(args))
    policy = mbrl.make_policies([known.policy], model, args, wc)[known.policy]
    if args.replan_every != 1:
        ap.error("--replan-every: the replay reads each step's own plan; it needs 1")
    res = replay(env, policy, known.seed, args.steps)
    print(report(res, known.policy))
    if known.json:
        Path(known.json).parent.mkdir(parents=True, exist_ok=True)
        Path(known.json).write_text(json.dumps({"args": {**vars(args), "policy": known.policy}, **res}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

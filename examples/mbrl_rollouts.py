"""Planning and learning in imagination, scored in the true world.

Every policy drives the same `SynthTown-v0` episodes (same seeds -> same
scenes) with ego-motion actions:
- scripted baselines: straight, left, right (constant actions), lane keeping from the cloud;
- `cem_imagined` / `mppi_imagined`: the sampling planner in the ViDAR model's
  imagination (each plan: encode the last 2 camera frames, one batched
  `branch_rollout` of K sequences x T steps per iteration, cost from the
  predicted occupancy);
- `cem_risk` / `mppi_risk`: the same planners on the *calibrated* occupancy
  probability (policies/calibration.py: occluded cells read as likely as they were on
  validation, not free) with the risk-aware cost (footprint union, CVaR of the crash);
- `cem_risk_obs` / `mppi_risk_obs`: the risk planners on the union of that map with the
  returns of the ego's own last true sweeps that stood still (envs/observed.py);
  `cem_observed`: CEM on those returns alone, no model (what the imagined map adds);
- `cem_truth`: the same planner and cost with the true simulator as its model
  (SynthTown's obstacle boxes and collision check): the upper bound;
- `ppo_imagined`: stable-baselines3 PPO trained only in `ViDAR-Imagine-v0`
  (vector env, one batched forward for all envs), then scored here;
- `ppo_residual`: the same PPO, but as a residual on lane keeping (policies/learned.py:
  it scales lane keeping's speed by 0.5-1.5x and nudges its steering).

An episode succeeds when it drives `--steps` steps without a true collision.
Collisions a policy could not have avoided (a car closing from behind a standing
ego, a car crossing from the side: policies/scoring.py) are counted apart.
Prints a Markdown table (success with its 95% Wilson interval, collisions, progress
with its 95% interval and as a share of `cem_truth`'s, time per plan) and
writes it to `--out`/mbrl_table.md with the per-episode rows in mbrl_results.json.

    python examples/mbrl_rollouts.py --checkpoint runs/cpu/last.pt      # or the shipped one (default)
    python examples/mbrl_rollouts.py --checkpoint random-tiny --episodes 1 --steps 4 --ppo-steps 64   # smoke
"""
from __future__ import annotations

import argparse
import json
import os
import time
from collections import Counter
from pathlib import Path

import numpy as np
import torch

ALL = ("straight", "left", "right", "lane_keeping", "cem_imagined", "mppi_imagined", "cem_risk", "mppi_risk",
       "cem_risk_obs", "mppi_risk_obs", "cem_observed", "cem_truth", "ppo_imagined", "ppo_residual")
DEFAULT = tuple(n for n in ALL if not n.endswith(("_obs", "_observed")))
PPO_POLICIES = ("ppo_imagined", "ppo_residual")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default="pretrained",
                   help="checkpoint path, 'pretrained' (vidar_world.load_pretrained()), 'random-tiny' or 'random:<preset>' (untrained: smoke runs)")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--steps", type=int, default=10, help="steps of 0.5 s per episode")
    p.add_argument("--seed", type=int, default=0, help="episode i uses env seed seed + i; planners and PPO are seeded from it")
    p.add_argument("--policies", default=",".join(DEFAULT), help=f"comma list from {','.join(ALL)}")
    p.add_argument("--samples", type=int, default=16, help="K sequences per planner iteration")
    p.add_argument("--horizon", type=int, default=4, help="T planning steps of 0.5 s")
    p.add_argument("--iterations", type=int, default=2)
    p.add_argument("--elites", type=int, default=4)
    p.add_argument("--anchor-speeds", type=float, nargs="*", default=[1.5, 3.0, 4.5, 6.0],
                   help="every planner also scores its mean's path at these constant speeds (m per 0.5 s step); "
                        "give the flag with no value for none (the tables made before 2026-12-17)")
    p.add_argument("--replan-every", type=int, default=1, help="execute this many actions of each plan")
    p.add_argument("--ppo-steps", type=int, default=1024, help="PPO environment steps in imagination")
    p.add_argument("--ppo-envs", type=int, default=8)
    p.add_argument("--ppo-azimuths", type=int, default=128, help="LiDAR azimuths of the imagined training env (read-out cost)")
    p.add_argument("--town-seeds", default=None, help="comma list of SynthTown seeds (default: the envs' default towns)")
    p.add_argument("--ppo-town-seeds", default=None,
                   help="towns PPO trains in (default: the envs' default towns, whatever --town-seeds scores on, so an "
                        "agent scored on the test towns never saw them)")
    p.add_argument("--small-town", action="store_true", help="a 2 x 2 town with 4 moving cars (fast smoke runs)")
    p.add_argument("--calibrate", type=int, default=0, metavar="N",
                   help="first compare the imagined obstacle map with the true one on N clips (logged actions) per logit threshold")
    p.add_argument("--imagined-source", choices=("points", "logits", "both"), default="points",
                   help="imagined obstacle map from the model's argmax read-out (points), thresholded logits, or their union")
    p.add_argument("--logit-threshold", default=None,
                   help="CostConfig.logit_threshold of the imagined cost (default 0 = sigmoid 0.5); 'auto': the best F1 of --calibrate")
    p.add_argument("--calibration", default=None,
                   help="occupancy calibration JSON of the risk planners (default: the one beside the checkpoint, "
                        "<checkpoint>.calibration.json; fit one with examples/calibrate_occupancy.py)")
    p.add_argument("--cvar-alpha", type=float, default=0.25,
                   help="CVaR level of the risk planners' crash cost (0.25: chosen on the validation episodes, env seeds "
                        "1000-1015; the tables made before 2026-12-17 used 0.2)")
    p.add_argument("--risk-steps", type=int, default=None,
                   help="risk planners: only the first N steps of a plan carry the CVaR charge, later ones the expected cost")
    p.add_argument("--footprint-union", action="store_true",
                   help="risk planners: a step's collision probability is 1 - prod(1 - p) over the footprint cells "
                        "(cells independent) instead of their max")
    p.add_argument("--observed-frames", type=int, default=3,
                   help="*_risk_obs and cem_observed: true sweeps kept; a return stood still when all of them saw it")
    p.add_argument("--observed-radius", type=float, default=0.5,
                   help="*_risk_obs and cem_observed: metres within which an older sweep must have a return")
    p.add_argument("--observed-moving", action="store_true",
                   help="*_risk_obs / cem_observed: also the objects that moved between the last two sweeps, carried on "
                        "at their velocity (envs/observed.py)")
    p.add_argument("--observed-free", action="store_true",
                   help="*_risk_obs: the imagined map counts only in cells the newest true sweep did not see empty")
    p.add_argument("--threads", type=int, default=int(os.environ.get("OMP_NUM_THREADS", "2")))
    p.add_argument("--out", default="out/mbrl")
    return p.parse_args(argv)


def load_model(spec: str):
    if spec == "random-tiny" or spec.startswith("random:"):
        from vidar_world.model.config import preset
        from vidar_world.model.vidar import ViDAR

        torch.manual_seed(0)
        return ViDAR(preset("tiny" if spec == "random-tiny" else spec.split(":", 1)[1])).eval()
    if spec == "pretrained":
        import vidar_world

        return vidar_world.load_pretrained().eval()
    if not Path(spec).exists():
        raise FileNotFoundError(f"--checkpoint {spec}: no such file (or use 'pretrained' / 'random-tiny')")
    from vidar_world.checkpoints import load_model as load

    return load(spec).eval()


@torch.no_grad()
def calibrate(model, world_config, num_clips: int, thresholds=(-3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0, 4.0, 5.0), near: float = 12.0, seed: int = 0) -> str:
    """Imagined vs true obstacle map on `num_clips` SynthTown clips under their logged future actions.

    Cells within `near` m of the ego (where the cost looks); precision / recall / F1 of
    `logit > threshold` in the obstacle band against SynthTown's true boxes, and how often
    the predicted footprint collision agrees with the true one.
    """
    from vidar_world.clip import collate
    from vidar_world.envs.core import get_world
    from vidar_world.envs.imagine import branch_rollout
    from vidar_world.policies.costs import CostConfig, OccupancyCost, occupancy_from_logits, occupancy_from_points
    from vidar_world.policies.rollouts import planning_fan
    from vidar_world.policies.truth import synthtown_rollout

    grid = model.config.grid
    rng = np.random.default_rng(seed + 77)
    preds, trues, tcoll, allacts, fan, lidar = [], [], [], [], [], []
    for i in range(num_clips):
        world = get_world(5000 + i % 2, world_config)  # towns the scored episodes never use
        clip = world.clip(int(rng.integers(256)), num_history=world_config.num_history, num_future=6)
        batch = collate([clip])
        batch.images = batch.images.contiguous()  # collate permutes; some model versions need contiguous images
        state = model.encode_batch(batch)
        acts = torch.as_tensor(clip.future_actions[None], dtype=torch.float32)
        out = branch_rollout(model, state, acts, directions=planning_fan())
        fan.append(occupancy_from_points(out["points"], out["valid"], grid, world.lidar_to_ego, CostConfig())[0])
        lidar.append(occupancy_from_points(torch.from_numpy(clip.future_points[None]), torch.from_numpy(clip.future_valid[None]),
                                           grid, world.lidar_to_ego, CostConfig())[0])
        now = clip.now
        truth = synthtown_rollout(world, clip.ego_poses[clip.num_history - 1], now, grid, world.lidar_to_ego)(acts)
        preds.append(out["logits"][0])
        trues.append(truth["occupancy"][0])
        tcoll.append(truth["collision"][0])
        allacts.append(acts[0])
    logits, true = torch.stack(preds), torch.stack(trues) > 0  # [C, T, Z, H, W], [C, T, H, W]
    c = -grid.xy_range + (torch.arange(grid.bev_size) + 0.5) * grid.cell_xy
    mask = (c[:, None] ** 2 + c[None, :] ** 2).sqrt() < near
    best = (-1.0, 0.0)
    lines = [f"imagined vs true obstacle map, {num_clips} clips x 6 steps, cells within {near:.0f} m of the LiDAR:", "",
             "| imagined map | precision | recall | F1 | predicted-collision rate | true-collision rate |", "|---|---|---|---|---|---|"]
    L = world.lidar_to_ego
    for th in ("lidar", "points") + tuple(thresholds):
        cfg = CostConfig(logit_threshold=th if isinstance(th, float) else 0.0)
        occ = {"lidar": lambda: torch.stack(lidar), "points": lambda: torch.stack(fan)}.get(
            th, lambda: occupancy_from_logits(logits, grid, L, cfg))() > 0
        tp = (occ & true & mask).sum().item()
        fp = (occ & ~true & mask).sum().item()
        fn = (~occ & true & mask).sum().item()
        prec, rec = tp / max(tp + fp, 1), tp / max(tp + fn, 1)
        f1 = 2 * prec * rec / max(prec + rec, 1e-9)
        if isinstance(th, float):
            best = max(best, (f1, th))
        cost = OccupancyCost(grid, L, cfg)
        coll, _ = cost.step_terms(occ.float(), None, torch.stack(allacts))
        name = {"lidar": "true LiDAR (reference)", "points": "read-out (points)"}.get(th) or f"logit > {th:+.1f}"
        lines.append(f"| {name} | {prec:.2f} | {rec:.2f} | {f1:.2f} | {coll.mean().item():.2f} | {torch.stack(tcoll).float().mean().item():.2f} |")
    lines.append(f"\nbest F1 at logit threshold {best[1]:+.1f}")
    return "\n".join(lines) + "\n", best[1]


def world_config_for(spec: str, model, history: int | None = None):
    """The world the checkpoint was trained on (its train_config world overrides), else the default world
    with the cameras at the model's image size; with `history`, clips of that many camera frames."""
    import dataclasses

    wc = _trained_world_config(spec, model)
    if history is None:
        return wc
    if history < 1:
        raise ValueError(f"history must be >= 1 camera frame, got {history}")
    return dataclasses.replace(wc, num_history=int(history))


def _trained_world_config(spec: str, model):
    import dataclasses

    from vidar_world.envs.core import default_world_config

    wc = None
    if not spec.startswith("random"):
        try:
            from vidar_world.checkpoints import DEFAULT_CHECKPOINT
            from vidar_world.demo import world_config_of_checkpoint

            wc = world_config_of_checkpoint(DEFAULT_CHECKPOINT if spec == "pretrained" else spec)
        except (ImportError, FileNotFoundError, ValueError):
            wc = None
    if wc is None:
        return default_world_config(model.config.image_size)
    h, w = model.config.image_size
    # The episodes are those of the env's default history (2 frames), whatever history the checkpoint
    # trained on (v2: random 2-6 of 6-frame clips): the same seeds then give the same drives for every
    # checkpoint, so their rows compare.
    return dataclasses.replace(wc, num_history=default_world_config(model.config.image_size).num_history,
                               camera=dataclasses.replace(wc.camera, height=int(h), width=int(w)))


def make_policies(names, model, args, world_config):
    from vidar_world import policies as P
    from vidar_world.policies.imagination import ImaginationObjective, ObservedObjective, TruthObjective

    grid = model.config.grid
    cost_cfg = P.CostConfig() if args.logit_threshold is None else P.CostConfig(logit_threshold=float(args.logit_threshold))
    pc = P.PlannerConfig(num_samples=args.samples, horizon=args.horizon, iterations=args.iterations,
                         num_elites=args.elites, seed=args.seed, anchor_speeds=tuple(args.anchor_speeds))
    lidar_height = float(world_config.lidar.mount[2])
    out = {}
    for n in names:
        if n == "straight":
            out[n] = P.straight()
        elif n == "left":
            out[n] = P.left()
        elif n == "right":
            out[n] = P.right()
        elif n == "lane_keeping":
            out[n] = P.LaneKeepingPolicy(lidar_height=lidar_height)
        elif n == "cem_imagined":
            out[n] = P.RecedingHorizon(P.CEMPlanner(pc), ImaginationObjective(model, cost_cfg, source=args.imagined_source), n, args.replan_every)
        elif n == "mppi_imagined":
            out[n] = P.RecedingHorizon(P.MPPIPlanner(pc), ImaginationObjective(model, cost_cfg, source=args.imagined_source), n, args.replan_every)
        elif n in ("cem_risk", "mppi_risk", "cem_risk_obs", "mppi_risk_obs", "cem_observed"):
            cal = load_calibration(args)
            risk_cfg = cal.cost_config(footprint_union=args.footprint_union, risk="cvar", cvar_alpha=args.cvar_alpha,
                                       risk_steps=args.risk_steps)
            planner = P.CEMPlanner(pc) if n.startswith("cem") else P.MPPIPlanner(pc)
            if n == "cem_observed":  # the risk planners' cost, on the sweeps' map of 0 / 1 alone
                objective = ObservedObjective(grid, risk_cfg, frames=args.observed_frames, radius=args.observed_radius,
                                              moving=args.observed_moving)
            else:
                seen = dict(observed_frames=args.observed_frames, observed_radius=args.observed_radius,
                            observed_moving=args.observed_moving, observed_free=args.observed_free) if n.endswith("_obs") else {}
                objective = ImaginationObjective(model, risk_cfg, source="calibrated", calibration=cal, **seen)
            out[n] = P.RecedingHorizon(planner, objective, n, args.replan_every)
        elif n == "cem_truth":
            out[n] = P.RecedingHorizon(P.CEMPlanner(pc), TruthObjective(grid), n, args.replan_every)
        elif n in PPO_POLICIES:
            out[n] = None  # trained below
        else:
            raise ValueError(f"--policies: unknown policy {n!r}; known: {', '.join(ALL)}")
    return out


def checkpoint_path(spec: str) -> Path:
    """The checkpoint file of `--checkpoint` ("pretrained": the shipped one)."""
    from vidar_world.checkpoints import DEFAULT_CHECKPOINT

    return DEFAULT_CHECKPOINT if spec == "pretrained" else Path(spec)


def load_calibration(args):
    """The `OccupancyCalibration` of `--calibration`, else the JSON beside the checkpoint."""
    from vidar_world.policies.calibration import OccupancyCalibration

    ckpt = checkpoint_path(args.checkpoint)
    cal = OccupancyCalibration.load(args.calibration or str(ckpt.with_suffix(".calibration.json")))
    if not args.checkpoint.startswith("random"):
        cal.check_checkpoint(ckpt)  # a calibration of another checkpoint would be silently wrong
    return cal


def train_ppo(model, args, world_config, lidar_height, residual: bool = False):
    """PPO in imagination only: `ViDAR-Imagine-v0` vector env, sector features, default reward (progress - predicted collision).

    `residual`: the agent's action is a residual on lane keeping (`LaneKeepingResidual`).
    """
    import dataclasses

    from stable_baselines3 import PPO

    from vidar_world.envs.sb3 import make_sb3_vec_env
    from vidar_world.policies.learned import LaneKeepingResidual, ResidualSB3Policy, SB3Policy, make_feature_vec_env

    wc = dataclasses.replace(world_config, lidar=dataclasses.replace(world_config.lidar, azimuths=args.ppo_azimuths))
    venv = make_sb3_vec_env("ViDAR-Imagine-v0", num_envs=args.ppo_envs, model=model, world_config=wc, horizon=args.steps,
                            town_seeds=ppo_town_seeds(args))
    venv.seed(args.seed + 10_000)  # training scenes: other seeds than the scored episodes
    res = LaneKeepingResidual(lidar_height) if residual else None
    venv = make_feature_vec_env(venv, lidar_height, residual=res)
    n_steps = max(8, args.ppo_steps // args.ppo_envs // 2)
    agent = PPO("MlpPolicy", venv, n_steps=n_steps, batch_size=min(64, n_steps * args.ppo_envs), n_epochs=4,
                learning_rate=3e-4, gamma=0.95, seed=args.seed, device="cpu", verbose=0)
    t0 = time.perf_counter()
    agent.learn(total_timesteps=args.ppo_steps)
    seconds = time.perf_counter() - t0
    venv.close()
    return (ResidualSB3Policy(agent, res) if residual else SB3Policy(agent, lidar_height)), seconds


def parse_town_seeds(text: str) -> tuple[int, ...]:
    """A comma list of SynthTown seeds ("2000000,2000001") -> a tuple of ints."""
    return tuple(int(s) for s in text.split(","))


def town_kwargs(args) -> dict:
    return {"town_seeds": parse_town_seeds(args.town_seeds)} if args.town_seeds else {}


def ppo_town_seeds(args) -> tuple[int, ...]:
    """The towns PPO trains in: `--ppo-town-seeds`, else the envs' default towns (not `--town-seeds`, the scored ones)."""
    from vidar_world.envs.core import DEFAULT_TOWN_SEEDS

    return parse_town_seeds(args.ppo_town_seeds) if args.ppo_town_seeds else DEFAULT_TOWN_SEEDS


def run_episode(env, policy, seed: int, steps: int, bar=None):
    from vidar_world.policies.scoring import collision_cause, static_obstacle_hit

    obs, info = env.reset(seed=seed)
    policy.reset(seed)
    policy.start_episode(env, info)
    progress, collided, n, cause, hit = 0.0, False, 0, None, None
    plan_before = len(getattr(policy, "plan_seconds", []))
    t0 = time.perf_counter()
    for n in range(1, steps + 1):
        action = policy.act(obs, env)
        obs, reward, terminated, truncated, info = env.step(action)
        progress += float(info["ego_motion"][0])
        if bar is not None:
            bar.update(1)
        if info["collision"]:
            collided = True
            u = env.unwrapped
            cause = collision_cause(u.world, u.ego_pose, float(u.core.times[0]), info["ego_motion"])
            hit = static_obstacle_hit(u.world, u.ego_pose) if cause == "static" else None
            break
    if bar is not None and n < steps:
        bar.update(steps - n)
    plans = getattr(policy, "plan_seconds", [])[plan_before:]
    return {"seed": seed, "town": int(env.unwrapped.world.seed), "steps": n, "collision": collided, "cause": cause,
            "obstacle": hit, "success": (not collided) and n == steps, "progress_m": progress, "seconds": time.perf_counter() - t0,
            "plan_s": float(np.mean(plans)) if plans else 0.0}


def table(rows_by_policy: dict, args, extra: dict) -> str:
    from vidar_world.policies.scoring import UNAVOIDABLE, episode_summary

    ref = rows_by_policy.get("cem_truth")
    ref_prog = episode_summary(ref)["progress"] if ref else None
    lines = [
        "| policy | success [95% CI] | collisions: own / unavoidable | progress (m) [95% CI] | progress vs cem_truth "
        "| progress per episode (m; x own collision, u unavoidable) | time per plan (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, rows in rows_by_policy.items():
        e = episode_summary(rows)
        (lo, hi), (plo, phi), m = e["success_ci"], e["progress_ci"], e["progress"]
        mark = lambda r: "" if not r["collision"] else ("u" if r.get("cause") in UNAVOIDABLE else "x")
        per = " ".join(f"{r['progress_m']:.1f}{mark(r)}" for r in rows)
        plan = np.mean([r["plan_s"] for r in rows])
        share = f"{m / ref_prog:.0%}" if ref_prog else "-"
        lines.append(f"| {name} | {e['success']}/{e['n']} [{lo:.2f}, {hi:.2f}] | {e['own']} / {e['unavoidable']} | {m:.1f} [{plo:.1f}, {phi:.1f}] "
                     f"| {share} | {per} | {f'{plan:.2f}' if plan else '-'} |")
    towns = f"towns {args.town_seeds}" if args.town_seeds else "the envs' default towns"
    notes = (f"\n{args.episodes} episodes x {args.steps} steps (0.5 s) in SynthTown-v0, env seeds {args.seed}..{args.seed + args.episodes - 1} "
             f"({towns}); "
             f"planners K={args.samples} x T={args.horizon}, {args.iterations} iterations, replan every {args.replan_every}"
             + (f", speed anchors {' / '.join(f'{v:g}' for v in args.anchor_speeds)} m per step; " if args.anchor_speeds else "; ")
             + f"checkpoint {args.checkpoint}; imagined map from "
             + {"points": "the read-out (points)", "logits": "logits", "both": "read-out or logits"}[args.imagined_source]
             + ("" if args.imagined_source == "points" else
                f" > {0.0 if args.logit_threshold is None else float(args.logit_threshold):+.1f}")
             + f"; risk planners: calibrated occupancy, CVaR at alpha {args.cvar_alpha}"
             + (f"; *_obs: or the returns that stood still over the last {args.observed_frames} true sweeps "
                f"(within {args.observed_radius:g} m{'; and the objects that moved, carried on' if args.observed_moving else ''}"
                f"{'; the imagined map only where the sweep saw no empty cell' if args.observed_free else ''}; "
                "cem_observed: those alone)"
                if any(n.endswith(("_obs", "_observed")) for n in rows_by_policy) else "") + ".")
    for name in PPO_POLICIES:
        if f"{name}_seconds" in extra:
            notes += (f" {name}: {args.ppo_steps} imagined PPO steps ({args.ppo_envs} envs, towns "
                      f"{extra['ppo_town_seeds']}) in {extra[f'{name}_seconds']:.0f} s.")
    hits = {name: Counter("+".join(r["obstacle"]) for r in rows if r.get("obstacle")) for name, rows in rows_by_policy.items()}
    if any(hits.values()):
        notes += " Static collisions by what the ego box overlapped: " + "; ".join(
            f"{name} " + ", ".join(f"{k} {n}" for k, n in sorted(c.items())) for name, c in hits.items() if c) + "."
    notes += f" Total {extra['total_seconds']:.0f} s, {args.threads} torch thread(s)."
    return "\n".join(lines) + "\n" + notes + "\n"


def main(argv=None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    from tqdm import tqdm

    import vidar_world  # noqa: F401  (registers the envs)
    from vidar_world.envs.synthtown_env import SynthTownEnv

    t_start = time.perf_counter()
    names = [n.strip() for n in args.policies.split(",") if n.strip()]
    model = load_model(args.checkpoint)
    world_config = world_config_for(args.checkpoint, model)
    if args.small_town:
        import dataclasses

        world_config.town = dataclasses.replace(world_config.town, grid=2, moving_cars=4)
    # episodes end at the first true collision (the env's default termination)
    env = SynthTownEnv(world_config=world_config, action_mode="ego_motion", horizon=args.steps, **town_kwargs(args))
    extra = {}
    if args.calibrate:
        extra["calibration"], best = calibrate(model, world_config, args.calibrate, seed=args.seed)
        print(extra["calibration"], flush=True)
        if args.logit_threshold == "auto":
            args.logit_threshold = best
    elif args.logit_threshold == "auto":
        raise ValueError("--logit-threshold auto needs --calibrate N")
    policies = make_policies(names, model, args, world_config)
    if any(name in policies for name in PPO_POLICIES):
        extra["ppo_town_seeds"] = list(ppo_town_seeds(args))  # resolved: the towns it trains in, for the records
    for name in PPO_POLICIES:
        if name in policies:
            print(f"training {name} in imagination: {args.ppo_steps} steps on {args.ppo_envs} envs ...", flush=True)
            policies[name], extra[f"{name}_seconds"] = train_ppo(model, args, world_config, float(world_config.lidar.mount[2]),
                                                                 residual=name == "ppo_residual")
    results = {}
    with tqdm(total=len(policies) * args.episodes * args.steps, desc="mbrl", unit="step") as bar:
        for name, pol in policies.items():
            bar.set_postfix_str(name)
            results[name] = [run_episode(env, pol, args.seed + i, args.steps, bar) for i in range(args.episodes)]
    extra["total_seconds"] = time.perf_counter() - t_start
    md = table(results, args, extra) + ("\n" + extra["calibration"] if "calibration" in extra else "")
    print(md)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "mbrl_table.md").write_text(md)
    (out / "mbrl_results.json").write_text(json.dumps({"args": vars(args), "results": results, **extra}, indent=1))
    print(f"wrote {out / 'mbrl_table.md'} and {out / 'mbrl_results.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

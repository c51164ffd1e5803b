"""`vidar-world demo`: left / straight / right imagined futures from one history.

The README's main job. From one SynthTown history the world model imagines
three 3 s futures (6 steps of 0.5 s) in one batched branch
(`vidar_world.envs.imagine.branch_rollout`), SynthTown ray-casts the true future
under the same actions (`SynthTown.true_future`), and we write:

- `counterfactual.png`: BEV of the three branches side by side (imagined on top,
  truth below), in the LiDAR frame of "now": x up the page, y (left) to the left,
  the ego path of each branch drawn over the 3 s cloud;
- `counterfactual.rrd`: the same in Rerun (every step's imagined and true
  cloud, per-branch paths, rewards and CD, the cameras of "now"), with a default
  layout that reads like the PNG (`vidar_world.viz.rerun_log.counterfactual_blueprint`);
  a live viewer (`--rerun spawn` / `grpc`) that cannot be reached costs one warning
  line, not the other outputs;
- `cd.md`: the squared Chamfer distance (m^2) of each branch against its
  true future per step, also printed; `cd.json` the same numbers for scripts
  (`cd_record`; docs/results/counterfactual_v7.json is the shipped one's).

`examples/counterfactual.py` is the same logic with a choice of checkpoint.
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vidar_world.geometry import KEYFRAME_DT, apply_action, check_action

BRANCHES = ("left", "straight", "right")


def branch_actions(speed: float = 5.0, steps: int = 6, yaw_step: float = 0.12) -> np.ndarray:
    """Left, straight and right action sequences `[3, steps, 3]` of (dx, dy, dyaw).

    Each step drives an arc of length `speed` metres turning by +yaw_step (left),
    0 or -yaw_step (right) radians, so the ego moves along a circle of radius
    speed / yaw_step: dx = R sin(th), dy = R (1 - cos(th)) in the previous frame.
    """
    if steps <= 0:
        raise ValueError(f"branch_actions: steps must be positive, got {steps}")
    out = np.zeros((len(BRANCHES), steps, 3))
    for k, sign in enumerate((1.0, 0.0, -1.0)):
        th = sign * yaw_step
        if th == 0.0:
            a = np.array([speed, 0.0, 0.0])
        else:
            r = speed / th
            a = np.array([r * np.sin(th), r * (1.0 - np.cos(th)), th])
        out[k] = check_action(a, where=f"branch_actions[{BRANCHES[k]}]")
    return out


def poses_from_actions(actions: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
    """Actions `[T, 3]` -> ego poses `[T+1, 4, 4]` (start first, default identity)."""
    poses = [np.eye(4) if start is None else np.asarray(start, np.float64)]
    for a in actions:
        poses.append(apply_action(poses[-1], a))
    return np.stack(poses)


@dataclass
class CounterfactualResult:
    """Everything the PNG, the .rrd and the table are drawn from.

    K branches, T steps, N rays (imagined) and M rays (true).
    Poses are world-from-ego with the world = the ego frame of "now".
    """

    names: tuple
    actions: np.ndarray  # [K, T, 3]
    poses: np.ndarray  # [K, T+1, 4, 4]
    pred_points: np.ndarray  # [K, T, N, 3], own LiDAR frame of each step
    pred_valid: np.ndarray  # [K, T, N]
    true_points: np.ndarray  # [K, T, M, 3]
    true_valid: np.ndarray  # [K, T, M]
    rewards: np.ndarray  # [K, T]
    cd: np.ndarray  # [K, T] squared Chamfer distance, m^2
    lidar_to_ego: np.ndarray  # [4, 4]
    clip: object = None
    logits: np.ndarray | None = None  # [K, T, Z, H, W]
    timings: dict = field(default_factory=dict)
    cross_cd: np.ndarray | None = None  # [K, K, T]: imagined branch k vs the truth of branch j
    true_collision: np.ndarray | None = None  # [K, T] bool: the ego box hits something in SynthTown
    imagined_collision_prob: np.ndarray | None = None  # [K, T]: predicted occupancy in the ego footprint

    @property
    def num_steps(self) -> int:
        return int(self.actions.shape[1])


def _numpy(x):
    if x is None:
        return None
    if hasattr(x, "detach"):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def imagine_and_compare(model, world, clip, actions: np.ndarray, names=BRANCHES, keep_logits: bool = False) -> CounterfactualResult:
    """Encode `clip`'s history once, branch it over `actions [K, T, 3]`, ray-cast the truth, score CD."""
    import torch

    from vidar_world.clip import collate
    from vidar_world.envs.imagine import branch_rollout
    from vidar_world.metrics import chamfer_distance

    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim != 3 or actions.shape[2] != 3 or actions.shape[0] != len(names):
        raise ValueError(f"imagine_and_compare: actions must be [{len(names)}, T, 3], got {actions.shape}")
    t0 = time.perf_counter()
    with torch.no_grad():
        batch = collate([clip])
        # collate's images are a permuted (channels-last-like) view; some conv paths then return
        # channels-last features that `.view` refuses, so hand the model a contiguous tensor.
        batch.images = batch.images.contiguous()
        state = model.encode_batch(batch)
        # the world's own rig rays, so imagined and true clouds have the same N rays
        out = branch_rollout(model, state, torch.as_tensor(actions, dtype=torch.float32),
                             directions=world.lidar_rig.directions(), lidar_to_ego=np.asarray(clip.lidar_to_ego))
    t1 = time.perf_counter()
    pred, pvalid = _numpy(out["points"]).astype(np.float32), _numpy(out["valid"]).astype(bool)
    rewards = _numpy(out.get("rewards"))
    rewards = np.zeros(actions.shape[:2]) if rewards is None else rewards.astype(np.float64)
    truth = [world.true_future(clip, a) for a in actions]
    t2 = time.perf_counter()
    tp = np.stack([np.asarray(p, np.float32) for p, _ in truth])
    tv = np.stack([np.asarray(v, bool) for _, v in truth])
    K, T = actions.shape[:2]
    # cross[k, j, t]: imagined branch k against the truth of branch j. The diagonal is the CD
    # of each branch; a model that ignored the actions would score every row the same.
    cross = np.array([[[chamfer_distance(pred[k, t][pvalid[k, t]], tp[j, t][tv[j, t]]) for t in range(T)]
                       for j in range(K)] for k in range(K)])
    cd = cross[np.arange(K), np.arange(K)]
    logits = _numpy(out.get("logits")) if keep_logits else None
    return CounterfactualResult(
        names=tuple(names), actions=actions, poses=np.stack([poses_from_actions(a) for a in actions]),
        pred_points=pred, pred_valid=pvalid, true_points=tp, true_valid=tv, rewards=rewards, cd=cd, cross_cd=cross,
        lidar_to_ego=np.asarray(clip.lidar_to_ego, np.float64), clip=clip, logits=logits,
        timings={"imagine_s": t1 - t0, "true_future_s": t2 - t1},
        true_collision=branch_collisions(world, clip, actions),
        imagined_collision_prob=_numpy(out.get("collision_prob")),
    )


def branch_collisions(world, clip, actions: np.ndarray) -> np.ndarray:
    """`[K, T]` bool: does the ego box collide in the true world at each step of each branch?"""
    return np.stack([world.drive_collisions(clip, a) for a in actions])


def pick_clip(world, start: int = 0, tries: int = 30, yaw_step: float = 0.12, speed: float | None = None) -> int:
    """The first clip index >= `start` whose left, straight and right branches all stay collision-free
    in the true world (so that the three futures are drivable and differ); `start` if none does."""
    H, F = world.config.num_history, world.config.num_future
    for index in range(start, start + tries):
        poses, acts, t0 = world.ego_trajectory(index, H + F)
        v = float(np.clip(acts[H - 2, 0], 3.0, 8.0)) if speed is None and H > 1 else (speed or 5.0)
        ok = True
        for a in branch_actions(v, steps=F, yaw_step=yaw_step):
            if any(world.collides(P, world.frame_time(t0, H + t)) for t, P in enumerate(poses_from_actions(a, poses[H - 1])[1:])):
                ok = False
                break
        if ok:
            return index
    return start


# -- outputs ------------------------------------------------------------------------------
def cd_table(result: CounterfactualResult) -> str:
    """Markdown table: one row per future step, one column per branch (CD in m^2), then the mean."""
    head = "| t (s) | " + " | ".join(f"{n} CD (m^2)" for n in result.names) + " |"
    rows = [head, "|" + "---|" * (len(result.names) + 1)]
    for t in range(result.num_steps):
        rows.append(f"| {(t + 1) * KEYFRAME_DT:.1f} | " + " | ".join(f"{result.cd[k, t]:.3f}" for k in range(len(result.names))) + " |")
    rows.append("| mean | " + " | ".join(f"{np.nanmean(result.cd[k]):.3f}" for k in range(len(result.names))) + " |")
    if result.true_collision is not None:
        first = lambda c: f"{(np.argmax(c) + 1) * KEYFRAME_DT:.1f} s" if c.any() else "none"
        rows.append("| true collision | " + " | ".join(first(result.true_collision[k]) for k in range(len(result.names))) + " |")
    if result.imagined_collision_prob is not None:
        rows.append("| max imagined collision prob | "
                    + " | ".join(f"{result.imagined_collision_prob[k].max():.2f}" for k in range(len(result.names))) + " |")
    if result.cross_cd is not None:
        names = result.names
        rows += ["", "Mean CD (m^2) over the steps of each imagined branch (rows) against each branch's true future "
                 "(columns); the diagonal should be the smallest entry of its row if the model follows the actions.", "",
                 "| imagined \\ true | " + " | ".join(names) + " |", "|" + "---|" * (len(names) + 1)]
        m = np.nanmean(result.cross_cd, axis=2)
        for k, n in enumerate(names):
            rows.append(f"| {n} | " + " | ".join((f"**{m[k, j]:.3f}**" if j == np.nanargmin(m[k]) else f"{m[k, j]:.3f}")
                                                 for j in range(len(names))) + " |")
    return "\n".join(rows)


def cd_record(result: CounterfactualResult, meta: dict, speed: float, yaw_step: float) -> dict:
    """What cd.md shows, as plain JSON: per-branch CD per step `[K][T]` and its mean, the cross-branch means
    `[K][K]` (imagined row against true column), first true collision step (or None), max imagined collision prob."""
    nan_none = lambda x: None if not np.isfinite(x) else float(x)
    rec = {"clip": {"town_seed": meta.get("town_seed"), "index": meta.get("index")}, "speed_m_per_step": float(speed),
           "yaw_step": float(yaw_step), "branches": list(result.names),
           "cd": [[nan_none(c) for c in row] for row in result.cd],
           "mean_cd": [nan_none(np.nanmean(row)) for row in result.cd]}
    if result.cross_cd is not None:
        rec["cross_mean_cd"] = [[nan_none(c) for c in row] for row in np.nanmean(result.cross_cd, axis=2)]
    if result.true_collision is not None:
        rec["first_true_collision_s"] = [float((np.argmax(c) + 1) * KEYFRAME_DT) if c.any() else None for c in result.true_collision]
    if result.imagined_collision_prob is not None:
        rec["max_imagined_collision_prob"] = [float(p.max()) for p in result.imagined_collision_prob]
    return rec


def _to_now_lidar(result: CounterfactualResult, k: int, t: int, points: np.ndarray) -> np.ndarray:
    """Points `[N, 3]` in step t's own LiDAR frame -> the LiDAR frame of "now"."""
    L = result.lidar_to_ego
    T = np.linalg.inv(L) @ result.poses[k, t + 1] @ L
    return points @ T[:3, :3].T + T[:3, 3]


def _sensor_path(result: CounterfactualResult, k: int) -> np.ndarray:
    """`[T+1, 2]` (x, y) of the LiDAR along branch k, in the LiDAR frame of "now"."""
    L, Li = result.lidar_to_ego, np.linalg.inv(result.lidar_to_ego)
    return np.stack([(Li @ P @ L)[:2, 3] for P in result.poses[k]])


def write_png(result: CounterfactualResult, path: str | Path, title: str = "", extent: float = 40.0, step: int | None = None) -> Path:
    """BEV figure: columns = branches, rows = imagined / true at `step` (default the last), paths drawn.

    Everything is in the LiDAR frame of "now", x up the page and y to the left
    (plot_bev's convention), so a left turn bends to the left of the page.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vidar_world.viz.bev import plot_bev
    from vidar_world.viz.rerun_log import BRANCH_COLORS

    t = result.num_steps - 1 if step is None else int(step)
    K = len(result.names)
    ground_z = -float(result.lidar_to_ego[2, 3])  # the road in the LiDAR frame (flat world)
    fig = plt.figure(figsize=(4.4 * K + 4.4, 9.4))
    gs = fig.add_gridspec(2, K + 1, width_ratios=[1] * K + [1.05])
    for k, name in enumerate(result.names):
        color = np.array(BRANCH_COLORS.get(name, (0, 0, 0))) / 255.0
        track = _sensor_path(result, k)
        for row, (pts, val, what) in enumerate(
            ((result.pred_points, result.pred_valid, "imagined"), (result.true_points, result.true_valid, "true"))
        ):
            ax = fig.add_subplot(gs[row, k])
            cloud = _to_now_lidar(result, k, t, pts[k, t][val[k, t]])
            label = f"{name}: {what} at {(t + 1) * KEYFRAME_DT:.1f} s" + (f", CD {result.cd[k, t]:.2f} m²" if row == 0 else "")
            if row == 1 and result.true_collision is not None and result.true_collision[k].any():
                label += f", collides at {(np.argmax(result.true_collision[k]) + 1) * KEYFRAME_DT:.1f} s"
            # Road returns (rings) in light grey, everything 0.4 m above the road coloured by height:
            # walls, cars and poles are what tells whether imagination and truth agree.
            ground = cloud[:, 2] < ground_z + 0.4
            plot_bev(ax, cloud[ground], color_by=np.zeros(int(ground.sum())), cmap="Greys", vmin=-1.0, vmax=3.0,
                     extent=extent, ego=False, s=0.4)
            plot_bev(ax, cloud[~ground], color_by="height", extent=extent, ego=True, title=label, s=1.5)
            # plot_bev puts y on the horizontal axis (inverted, +y to the left) and x up: plot (y, x).
            ax.plot(track[:, 1], track[:, 0], "-", color=color, lw=2.5, zorder=5)
            ax.plot(track[1:, 1], track[1:, 0], "o", color=color, ms=4, zorder=6)
            ax.annotate("", xy=(track[-1, 1], track[-1, 0]), xytext=(track[-2, 1], track[-2, 0]), zorder=7,
                        arrowprops=dict(arrowstyle="-|>", color=color, lw=2.5, mutation_scale=18))
    # Right column: CD per step of every branch, and the front camera of "now" for context.
    ax = fig.add_subplot(gs[0, K])
    steps = (np.arange(result.num_steps) + 1) * KEYFRAME_DT
    for k, name in enumerate(result.names):
        ax.plot(steps, result.cd[k], "o-", color=np.array(BRANCH_COLORS.get(name, (0, 0, 0))) / 255.0, label=name)
    ax.set_xlabel("future time [s]")
    ax.set_ylabel("Chamfer distance vs truth [m²]")
    ax.set_title("imagined vs true, per step", fontsize=9)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax = fig.add_subplot(gs[1, K])
    if result.clip is not None:
        ax.imshow(result.clip.images[result.clip.num_history - 1, 0])
        ax.set_title("history: CAM_FRONT at now (t = 0)", fontsize=9)
    ax.axis("off")
    fig.suptitle(title or "counterfactual futures: imagined (top) vs SynthTown truth (bottom); x forward = up, y left = left",
                 fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def log_to_rerun(result: CounterfactualResult, logger, history: bool = True) -> None:
    """History (LiDAR and poses, the cameras of "now") once, then every branch's steps under
    /world/branch/<name>. Step 0 of each branch carries the observed sweep of "now" as its `true`
    cloud (every branch starts there), so a branch's views need nothing outside its own subtree."""
    now = None
    if result.clip is not None:
        H = result.clip.num_history
        now = (result.clip.history_points[H - 1], result.clip.history_valid[H - 1])
        if history:
            logger.log_clip_history(result.clip)
    for k, name in enumerate(result.names):
        logger.log_step(0, branch=name, ego_pose=result.poses[k, 0], true_points=None if now is None else now[0],
                        true_valid=None if now is None else now[1])
        for t in range(result.num_steps):
            logits = None if result.logits is None else result.logits[k, t]
            logger.log_step(
                t + 1, branch=name, ego_pose=result.poses[k, t + 1],
                pred_points=result.pred_points[k, t], pred_valid=result.pred_valid[k, t],
                true_points=result.true_points[k, t], true_valid=result.true_valid[k, t],
                reward=float(result.rewards[k, t]), occupancy=logits, scalars={"cd": float(result.cd[k, t])},
            )


def speed_from_clip(clip, low: float = 3.0, high: float = 8.0) -> float:
    """Metres per 0.5 s step for the branches: the last history action's dx, kept in [low, high]
    so that a stopped ego still shows visibly different branches."""
    ha = np.asarray(clip.history_actions)
    dx = float(ha[-1, 0]) if len(ha) else low
    return float(np.clip(dx, low, high))


def run_counterfactual(model, world, clip, out_dir, *, yaw_step: float = 0.12, speed: float | None = None,
                       rerun_sink: str | None = "file", rerun_url: str | None = None, color_by: str = "height",
                       log_occupancy: bool = False, title: str = "", verbose: bool = True) -> CounterfactualResult:
    """The whole job: imagine, compare, write counterfactual.png / .rrd / cd.md / cd.json into `out_dir`."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    T = clip.num_future
    v = speed_from_clip(clip) if speed is None else float(speed)
    actions = branch_actions(v, steps=T, yaw_step=yaw_step)
    result = imagine_and_compare(model, world, clip, actions, keep_logits=log_occupancy)
    write_png(result, out_dir / "counterfactual.png", title=title)
    table = cd_table(result)
    meta = getattr(clip, "meta", {}) or {}
    header = (f"Counterfactual CD (squared Chamfer, m^2, both clouds cropped to the forecast volume) of each imagined "
              f"branch against SynthTown's true future under the same actions.\n\nClip: town seed "
              f"{meta.get('town_seed', '?')}, index {meta.get('index', '?')}; {T} steps of {KEYFRAME_DT} s at "
              f"{v:.1f} m/step, turning {yaw_step:+.2f} rad/step (left), 0, {-yaw_step:+.2f} (right).\n\n")
    if title:
        header = f"{title.split(';')[0]}\n\n" + header
    (out_dir / "cd.md").write_text(header + table + "\n")
    (out_dir / "cd.json").write_text(json.dumps(cd_record(result, meta, v, yaw_step), indent=1) + "\n")
    rrd = None
    if rerun_sink not in (None, "none"):  # after the PNG and cd.md: a viewer that is not there costs a warning line only
        from vidar_world.viz.rerun_log import RerunLogger, counterfactual_blueprint

        top = float(np.nanmax(result.cd)) if np.isfinite(result.cd).any() else 1.0
        layout = counterfactual_blueprint(result.names, y_range=(0.0, float(np.ceil(top * 1.1 + 1e-9))))  # from 0, as the PNG
        logger = RerunLogger.open(rerun_sink, path=out_dir / "counterfactual.rrd", url=rerun_url, blueprint=layout,
                                  color_by=color_by, grid=getattr(getattr(model, "config", None), "grid", None),
                                  lidar_to_ego=result.lidar_to_ego, png_style=True, point_radius=-1.5)
        log_to_rerun(result, logger)
        logger.seek(1)  # a live viewer: the `step` timeline at the first future step, paused
        logger.close()
        if rerun_sink == "file" and logger.enabled:
            rrd = out_dir / "counterfactual.rrd"
    if verbose:
        print(table)
        print(f"imagine {result.timings['imagine_s']:.2f} s, true future {result.timings['true_future_s']:.2f} s; "
              f"wrote {out_dir / 'counterfactual.png'}, {out_dir / 'cd.md'} (+ .json)" + (f", {rrd}" if rrd else ""))
    return result


def action_following(model, world, indices, yaw_step: float = 0.12, speed: float | None = None) -> tuple[str, int, int]:
    """Over several clips: does each imagined branch sit closest to its own true future?

    Returns (markdown table with one row per clip: the mean CD of the matched pairs, the mean
    of the mismatched ones, how many of the 3 rows have their minimum on the diagonal),
    diagonal wins, total rows.
    """
    rows = ["| clip | matched CD (m^2) | mismatched CD (m^2) | rows won |", "|---|---|---|---|"]
    wins = total = 0
    for i in indices:
        clip = world.clip(int(i))
        v = speed_from_clip(clip) if speed is None else float(speed)
        r = imagine_and_compare(model, world, clip, branch_actions(v, steps=clip.num_future, yaw_step=yaw_step))
        m = np.nanmean(r.cross_cd, axis=2)
        K = len(m)
        won = int((np.argmin(m, axis=1) == np.arange(K)).sum())
        wins, total = wins + won, total + K
        rows.append(f"| {i} | {np.trace(m) / K:.3f} | {(m.sum() - np.trace(m)) / (K * K - K):.3f} | {won}/{K} |")
    rows.append(f"| all | | | {wins}/{total} |")
    return "\n".join(rows), wins, total


# -- command ------------------------------------------------------------------------------
def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    parser.add_argument("--seed", type=int, default=None, help="SynthTown town seed (default: the test split's first)")
    parser.add_argument("--index", type=int, default=None,
                        help="clip index within the town (default: the first whose three branches are collision-free in truth)")
    parser.add_argument("--yaw-step", type=float, default=0.12, help="heading change per 0.5 s step of the turns, rad")
    parser.add_argument("--speed", type=float, default=None, help="metres per 0.5 s step (default: from the history)")
    parser.add_argument("--rerun", choices=("file", "spawn", "grpc", "none"), default="file",
                        help="where the Rerun recording goes: an .rrd file (default), a spawned viewer, a gRPC url, or nowhere")
    parser.add_argument("--rerun-url", default=None, help="gRPC url for --rerun grpc (default rerun+http://127.0.0.1:9876/proxy)")
    parser.add_argument("--color-by", choices=("height", "range"), default="height", help="point colours in Rerun")
    parser.add_argument("--occupancy", action="store_true", help="also log the predicted occupancy volume to Rerun")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    parser.add_argument("--checkpoint", default=None, help="a checkpoint to use instead of the shipped default")


def world_config_of_checkpoint(path):
    """The WorldConfig a checkpoint was trained on (from its stored train config), or None if it has none."""
    from vidar_world.checkpoints import load_checkpoint
    from vidar_world.config_utils import from_dict
    from vidar_world.train import TrainConfig, world_config

    ckpt = load_checkpoint(path)
    if not ckpt.get("train_config"):
        return None
    try:
        return world_config(from_dict(TrainConfig, ckpt["train_config"]), ckpt["model_config"])
    except (ValueError, TypeError):  # a train config from another version: fall back to the default world
        return None


def world_for_model(model, seed: int | None = None, lidar: tuple[int, int] | None = None, config=None):
    """A SynthTown for `model`: `config` (e.g. the world it was trained on) or the default WorldConfig,
    with the cameras at the model's image size; `lidar = (beams, azimuths)` overrides the rig size."""
    from dataclasses import replace

    from vidar_world.world.config import WorldConfig
    from vidar_world.world.synthtown import SynthTown

    cfg = config or WorldConfig()
    size = getattr(getattr(model, "config", None), "image_size", None)
    if size is not None and tuple(size) != (cfg.camera.height, cfg.camera.width):
        cfg = replace(cfg, camera=replace(cfg.camera, height=int(size[0]), width=int(size[1])))
    if lidar is not None:
        cfg = replace(cfg, lidar=replace(cfg.lidar, beams=int(lidar[0]), azimuths=int(lidar[1])))
    return SynthTown(DEFAULT_SEED if seed is None else seed, cfg)


# The first town of the test split (vidar_world.data.dataset.SPLIT_SEED_BASE["test"]): never trained on.
DEFAULT_SEED = 2_000_000


def load_model_or_explain(checkpoint: str | None):
    """The chosen checkpoint or the shipped default; `None` after printing what to do if it is missing."""
    import sys

    from vidar_world.checkpoints import load_model, load_pretrained

    try:
        return load_model(checkpoint) if checkpoint else load_pretrained()
    except FileNotFoundError as e:
        print(f"vidar-world demo: {e}\n(the shipped default is vidar_world/assets/vidar_default.pt; "
              "or pass --checkpoint PATH, e.g. a runs/<name>/last.pt)", file=sys.stderr)
        return None


def run(args) -> int:
    model = load_model_or_explain(args.checkpoint)
    if model is None:
        return 1
    from vidar_world.checkpoints import DEFAULT_CHECKPOINT

    world = world_for_model(model, args.seed, config=world_config_of_checkpoint(args.checkpoint or DEFAULT_CHECKPOINT))
    index = pick_clip(world, yaw_step=args.yaw_step, speed=args.speed) if args.index is None else args.index
    clip = world.clip(index)
    name = args.checkpoint or "shipped default (vidar_world/assets/vidar_default.pt)"
    run_counterfactual(model, world, clip, args.out, yaw_step=args.yaw_step, speed=args.speed, rerun_sink=args.rerun,
                       rerun_url=args.rerun_url, color_by=args.color_by, log_occupancy=args.occupancy,
                       title=f"{name}: town {world.seed} clip {index}; imagined (top) vs SynthTown truth (bottom); "
                             "x forward = up, y left = left")
    return 0

"""`vidar-world evaluate`: the simulator table, then the paper's Table 1, on held-out SynthTown test towns.

    vidar-world evaluate                                  # the shipped checkpoint
    vidar-world evaluate --checkpoint runs/cpu/last.pt --dvr-checkpoint runs/cpu-dvr/last.pt \\
        --num-clips 32 --out out/eval

Two read-outs, both reported (DESIGN.md section 6); the simulator table leads.

Simulator table (`evaluate_simulator`, what users of `ViDAR-Imagine-v0` get): the model runs exactly
as the env runs it (the env's own `ImagineSimulator`: encode the history, one decoder step per action,
occupancy head, the env's rig read-out), so the forecast is read out along the LiDAR rig's own fixed
rays (all beams x azimuths) with the model's own decision of which rays return. It is scored against
the true sweep on the same rays: squared Chamfer distance per horizon (both clouds cropped to the
forecast volume) and per-ray return precision / recall (pooled over clips), under the logged actions
and under left / right turns (truth: `SynthTown.true_future`). Baselines on the same rays and truth:
LiDAR copy (the current sweep moved by the ego-motion, put onto the rig's rays) and the ground-plane prior.

Paper protocol (`evaluate_models`): every method forecasts along the ground-truth rays (the model
reads out its occupancy along them, as in the paper), so it knows which rays return and where they
point; this is how the literature scores and is kept for comparison with it.
Rows: the model, LiDAR copy, ground-plane prior, the DVR ablation (if given),
zero error (the limit); columns: squared Chamfer distance (m^2, both clouds
cropped to the forecast volume) at 0.5 ... 3.0 s, for 1 s and 3 s of history
(2 and 6 frames), plus ray depth L1 (m) and AbsRel averaged over the horizons.
Counterfactual rows: the model's forecast under left- and right-turn action
sequences, scored against what SynthTown ray-casts for those actions
(`SynthTown.true_future`), next to its CD under the logged actions on the same clips.

Writes `table.md`, `results.json` and `cd_vs_horizon.png` into `--out`.
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from vidar_world import baselines
from vidar_world.clip import collate
from vidar_world.forecast import dvr_read_out, forecast_batch  # noqa: F401  (re-exported: evaluate's API)
from vidar_world.metrics import chamfer_distance, depth_errors, ray_depths_from_points


class _Scores:
    """Accumulates per-horizon CD and ray errors for one table row."""

    def __init__(self, F: int, with_truth: bool = False):
        self.cd = [[] for _ in range(F)]
        self.l1 = [[] for _ in range(F)]
        self.absrel = [[] for _ in range(F)]
        self.empty = 0

    def add(self, t: int, pred: np.ndarray, gt: np.ndarray, grid, pred_depth=None, gt_depth=None, hit=None):
        cd = chamfer_distance(pred, gt, grid)
        if np.isnan(cd):
            self.empty += 1
        self.cd[t].append(cd)
        if pred_depth is not None:
            # Rays the method leaves empty count at depth 0 (error = the full GT depth), so no method
            # gains by abstaining; this matches how 4D-Occ scores every GT ray.
            d = np.where(hit, pred_depth, 0.0)
            e = depth_errors(d, gt_depth)
            self.l1[t].append(e["l1"])
            self.absrel[t].append(e["absrel"])

    def summary(self) -> dict:
        mean = lambda v: float(np.nanmean(v)) if len(v) and not np.all(np.isnan(v)) else float("nan")
        out = {"cd": [mean(v) for v in self.cd], "frames": len(self.cd[0]), "empty_frames": self.empty}
        if any(self.l1):
            out["l1"] = [mean(v) for v in self.l1]
            out["absrel"] = [mean(v) for v in self.absrel]
            out["l1_mean"], out["absrel_mean"] = mean(out["l1"]), mean(out["absrel"])
        out["cd_mean"] = mean(out["cd"])
        return out


def _gt_depth(points: np.ndarray, valid: np.ndarray) -> np.ndarray:
    return np.where(valid, np.linalg.norm(points, axis=-1), 0.0)


def counterfactual_actions(clip, turn: str, yaw_rate: float = 0.12) -> np.ndarray:
    """Left/right-turn future actions `[F, 3]` at the clip's current speed (at least 2 m per step)."""
    from vidar_world.geometry import EGO_MOTION_HIGH

    dx = float(np.clip(clip.current_speed(), 2.0, EGO_MOTION_HIGH[0]))
    sign = {"left": 1.0, "right": -1.0}[turn]
    return np.tile([dx, 0.0, sign * yaw_rate], (clip.num_future, 1)).astype(np.float32)


def evaluate_models(models: dict, clips: list, grid, batch_size: int = 4, progress=None) -> dict:
    """Score `models` (name -> ViDAR or None) and the baselines on `clips` with logged actions."""
    F = clips[0].num_future
    rows = {name: _Scores(F) for name in [*models, "LiDAR copy", "Ground-plane prior", "Zero error"]}
    for s in range(0, len(clips), batch_size):
        chunk = clips[s : s + batch_size]
        batch = collate(chunk)
        for name, model in models.items():
            if model is None:
                continue
            pred = forecast_batch(model, batch, batch.future_actions, batch.future_points, batch.future_valid)
            for i, c in enumerate(chunk):
                for t in range(F):
                    gv = c.future_valid[t]
                    # Predictions are over the batch's padded rays (clips with fewer points, e.g. nuScenes
                    # sweeps, are padded by `collate`): index them with the padded mask, whose valid
                    # entries are this clip's valid points in the same order.
                    pv = batch.future_valid[i, t].numpy()
                    rows[name].add(t, pred["points"][i][t], c.future_points[t][gv], grid, pred["depth"][i, t].numpy()[pv],
                                   _gt_depth(c.future_points[t], gv)[gv], pred["valid"][i, t].numpy()[pv])
        for c in chunk:
            copies = baselines.lidar_copy(c.history_points[-1], c.history_valid[-1], c.future_actions, c.lidar_to_ego)
            for t in range(F):
                gv = c.future_valid[t]
                gt = c.future_points[t][gv]
                dirs = gt / np.maximum(np.linalg.norm(gt, axis=1, keepdims=True), 1e-9)
                gd = np.linalg.norm(gt, axis=1)
                d, hit = ray_depths_from_points(copies[t], dirs)
                rows["LiDAR copy"].add(t, copies[t], gt, grid, d, gd, hit)
                d, hit = baselines.ground_plane_depth(dirs, float(c.lidar_to_ego[2, 3]))
                rows["Ground-plane prior"].add(t, dirs[hit] * d[hit, None], gt, grid, d, gd, hit)
                rows["Zero error"].add(t, gt, gt, grid, gd, gd, np.ones(len(gd), bool))
        if progress:
            progress.update(len(chunk))
    return {name: (r.summary() if (name not in models or models[name] is not None) else None) for name, r in rows.items()}


def _town_getter(world_cfg, town_fn=None):
    """-> `clip -> SynthTown` of its `meta["town_seed"]`: `town_fn(seed)` if given (e.g. `SynthTownDataset.town`),
    else built here, one town alive at a time (bounds memory)."""
    from vidar_world.world.synthtown import SynthTown

    towns = {}

    def town_of(clip):
        seed = clip.meta.get("town_seed") if isinstance(clip.meta, dict) else None
        if seed is None:
            raise ValueError("counterfactual truth needs SynthTown clips (meta['town_seed']); "
                             "other data sources score the logged actions only")
        seed = int(seed)
        if town_fn is not None:
            return town_fn(seed)
        if seed not in towns:
            towns.clear()
            towns[seed] = SynthTown(seed, world_cfg)
        return towns[seed]

    return town_of


def evaluate_counterfactual(model, clips: list, world_cfg, grid, progress=None, town_fn=None) -> dict:
    """CD of the model (and LiDAR copy) under left/right turns against SynthTown.true_future.

    `town_fn(seed) -> SynthTown` reuses already-built towns (e.g. `SynthTownDataset.town`).
    """
    F = clips[0].num_future
    rows = {f"{who}, {turn} turn": _Scores(F) for turn in ("left", "right") for who in ("ViDAR", "LiDAR copy")}
    town_of = _town_getter(world_cfg, town_fn)
    for c in clips:
        town = town_of(c)
        for turn in ("left", "right"):
            acts = counterfactual_actions(c, turn)
            pts, val = town.true_future(c, acts)
            batch = collate([c.with_future(acts, pts, val)])
            pred = forecast_batch(model, batch, batch.future_actions, batch.future_points, batch.future_valid)
            copies = baselines.lidar_copy(c.history_points[-1], c.history_valid[-1], acts, c.lidar_to_ego)
            for t in range(F):
                gv = np.asarray(val[t], bool)
                gt = np.asarray(pts[t], np.float64)[gv]
                gd = np.linalg.norm(gt, axis=1)
                rows[f"ViDAR, {turn} turn"].add(t, pred["points"][0][t], gt, grid, pred["depth"][0, t].numpy()[gv], gd,
                                                pred["valid"][0, t].numpy()[gv])
                dirs = gt / np.maximum(gd[:, None], 1e-9)
                d, hit = ray_depths_from_points(copies[t], dirs)
                rows[f"LiDAR copy, {turn} turn"].add(t, copies[t], gt, grid, d, gd, hit)
        if progress:
            progress.update(1)
    return {name: r.summary() for name, r in rows.items()}


# ---------------------------------------------------------------------------- simulator table

SIMULATOR_ACTIONS = ("logged", "left", "right")


def lidar_rig(world_cfg):
    """The env's LiDAR rig for a world config (`build_imagine` uses the same: `LidarRig(world_config.lidar)`)."""
    from vidar_world.world.sensors import LidarRig

    return LidarRig(world_cfg.lidar)


def on_rig(points, valid, rig, tol: float = 1e-4) -> bool:
    """True when a sweep `points [N, 3]`, `valid [N]` was cast by `rig`: N = the rig's rays, in rig order
    (every valid return lies along its own rig ray), as SynthTown renders it (`sensors.lidar_scan`)."""
    p = np.asarray(points, dtype=np.float64)
    v = np.asarray(valid, dtype=bool)
    if p.shape != (rig.num_rays, 3) or v.shape != (rig.num_rays,):
        return False
    r = np.linalg.norm(p[v], axis=1)
    ok = r > 1e-6
    cos = (p[v][ok] * rig.directions()[v][ok]).sum(1) / r[ok]
    return bool(np.all(cos > 1 - tol))


def truth_on_rig(points, valid, rig) -> tuple[np.ndarray, np.ndarray, bool]:
    """A true sweep on the rig's rays -> `(points [N, 3] float32, valid [N] bool, resampled)`.

    A sweep cast by the rig is used as is; any other (a clip rendered with another rig, a nuScenes
    sweep, random test clips) is put onto the rig with the env's own `resample_to_rig`."""
    from vidar_world.envs.imagine import resample_to_rig

    if on_rig(points, valid, rig):
        return np.asarray(points, np.float32), np.asarray(valid, bool), False
    p, v = resample_to_rig(points, valid, rig)
    return p, v, True


@torch.no_grad()
def imagine_on_rig(model, rig, clips: list, actions, return_collisions: bool = False, observed_collisions=False):
    """What `ViDAR-Imagine-v0` returns for `clips` driven by `actions [B, F, 3]` (physical ego-motions).

    Runs the env's own `ImagineSimulator` with B rows (its reset encodes the histories, each step is one
    decoder step, the occupancy head and the env's rig read-out with the model's return decision), so
    evaluation and env cannot drift apart. Returns `(points [B, F, N, 3], valid [B, F, N])` numpy, and
    with `return_collisions` also the env's predicted collisions `[B, F]` bool and the probability they
    threshold, `collision_prob [B, F]` (the footprint's peak occupancy, as the env's `info`).
    `observed_collisions`: the env's option of that name (the flag also fires on the newest history sweep's
    returns in the ego box, at the threshold the checkpoint has for it).
    """
    from vidar_world.envs.imagine import ImagineSimulator
    from vidar_world.geometry import apply_action

    a = np.asarray(actions, dtype=np.float32)
    B, F = a.shape[:2]
    if B != len(clips):
        raise ValueError(f"imagine_on_rig: {len(clips)} clips but actions for {B}")
    sim = ImagineSimulator(model, rig, B, rig.lidar_to_ego, observed_collisions=observed_collisions)
    rows = np.arange(B)
    sim.start(rows, [sim.prepare_history(c) for c in clips], [None] * B)
    poses = [np.asarray(c.ego_poses[c.num_history - 1], np.float64) for c in clips]  # world-from-ego, as the env's
    pts, val, col, prob = [], [], [], []
    for t in range(F):
        poses = [apply_action(q, m) for q, m in zip(poses, a[:, t])]
        frame = sim.advance(rows, a[:, t], np.stack(poses), steps=np.full(B, t + 1))
        pts.append(frame.points)
        val.append(frame.valid)
        col.append(np.asarray(frame.collision, bool))
        prob.append(np.asarray(frame.collision_prob, np.float64))
    out = (np.stack(pts, 1), np.stack(val, 1))
    return out + (np.stack(col, 1), np.stack(prob, 1)) if return_collisions else out


def ray_return_counts(pred_points, pred_valid, true_points, true_valid, grid) -> tuple[int, int, int]:
    """Per-ray return decision on one sweep of N rig rays -> `(hits, predicted, true)`.

    A ray "returns" on either side where it is valid and its point lies inside the forecast volume
    (what the CD crop keeps); hits = rays returning on both sides. Precision = hits / predicted,
    recall = hits / true.
    """
    pv, tv = _returns(pred_points, pred_valid, grid), _returns(true_points, true_valid, grid)
    return int((pv & tv).sum()), int(pv.sum()), int(tv.sum())


def _returns(points, valid, grid) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    v = np.asarray(valid, dtype=bool)
    return v & np.all(np.isfinite(p), axis=-1) & grid.contains(p)


class _SimScores:
    """Accumulates per-horizon CD (mean over clips, as `_Scores`) and pooled return counts for one row."""

    def __init__(self, F: int, with_truth: bool = False):
        self.cd = [[] for _ in range(F)]
        self.hits, self.pred, self.true = np.zeros(F, np.int64), np.zeros(F, np.int64), np.zeros(F, np.int64)
        self.empty = 0
        self.resampled = 0
        # per rollout (model rows only): did the env's flag end it, and the footprint's peak probability over the
        # horizon (the episode ends at any threshold below it); where the world's truth is known (SynthTown), does the
        # true drive collide (None without a world). The counts of `summary` and of `crash_counts` come from these.
        self.predicted, self.peaks, self.truths = [], [], [] if with_truth else None

    def add(self, t: int, pred_points, pred_valid, true_points, true_valid, grid, resampled: bool = False):
        pv, tv = _returns(pred_points, pred_valid, grid), _returns(true_points, true_valid, grid)
        cd = chamfer_distance(np.asarray(pred_points, np.float64)[pv], np.asarray(true_points, np.float64)[tv], grid)
        if np.isnan(cd):
            self.empty += 1
        self.cd[t].append(cd)
        self.hits[t] += int((pv & tv).sum())
        self.pred[t] += int(pv.sum())
        self.true[t] += int(tv.sum())
        self.resampled += int(resampled)

    def summary(self) -> dict:
        mean = lambda v: float(np.nanmean(v)) if len(v) and not np.all(np.isnan(v)) else float("nan")
        ratio = lambda a, b: float(a / b) if b > 0 else float("nan")
        out = {"cd": [mean(v) for v in self.cd], "frames": len(self.cd[0]), "empty_frames": self.empty,
               "precision": [ratio(h, p) for h, p in zip(self.hits, self.pred)],
               "recall": [ratio(h, g) for h, g in zip(self.hits, self.true)],
               "precision_all": ratio(self.hits.sum(), self.pred.sum()),
               "recall_all": ratio(self.hits.sum(), self.true.sum()),
               "hits": self.hits.tolist(), "predicted_returns": self.pred.tolist(), "true_returns": self.true.tolist(),
               "truth_resampled_frames": self.resampled,
               "predicted_collision_episodes": sum(self.predicted), "episodes": len(self.predicted)}
        if self.truths is not None:  # rollouts whose true drive collides, predicted ones it does not have, true ones missed
            n = _episode_counts(self.predicted, self.truths)
            out.update(true_collision_episodes=n["true"], false_collision_episodes=n["false"],
                       missed_collision_episodes=n["missed"], true_collisions=list(self.truths))
        if self.predicted:
            out["collision_peaks"] = list(self.peaks)
        out["cd_mean"] = mean(out["cd"])
        return out


def evaluate_simulator(model, clips: list, world_cfg, grid, actions=SIMULATOR_ACTIONS, progress=None, town_fn=None,
                       batch_size: int = 4, observed_collisions=False) -> dict:
    """The simulator table: what `ViDAR-Imagine-v0` returns, scored against the true sweep on the rig's rays.

    For each clip and each action mode ("logged": the clip's future actions; "left" / "right":
    `counterfactual_actions`, truth from `SynthTown.true_future`, towns from `town_fn(seed)` if given):
    the model's imagined sweep (`imagine_on_rig`: the env's simulator on the rig `LidarRig(world_cfg.lidar)`),
    LiDAR copy (the current sweep moved by the ego-motion, `baselines.lidar_copy`, put onto the rig's rays
    with the env's `resample_to_rig`: a ray returns where a copied point lands on it) and the ground-plane
    prior (`baselines.ground_plane_depth` on the rig's directions), each against the same truth.
    Returns rows `"<method>, <mode>"` -> CD per horizon (mean over clips), return precision / recall per
    horizon and over all horizons (pooled over clips: ratios of summed ray counts), counts, and for the model rows
    the rollouts with a predicted collision; on SynthTown clips also how many true drives collide
    (`SynthTown.collides` along `SynthTown.drive`) and how many predicted collisions are false or true ones missed.
    `observed_collisions` is the env's option for the flag (the clouds do not depend on it).
    """
    actions = tuple(actions)
    bad = [m for m in actions if m not in SIMULATOR_ACTIONS]
    if bad or not actions:
        raise ValueError(f"evaluate_simulator: actions must be a non-empty subset of {SIMULATOR_ACTIONS}, got {actions}")
    F = clips[0].num_future
    rig = lidar_rig(world_cfg)
    dirs = rig.directions()
    methods = ("ViDAR", "LiDAR copy", "Ground-plane prior")
    synthtown = all(isinstance(c.meta, dict) and "town_seed" in c.meta and "start_time" in c.meta for c in clips)
    rows = {f"{who}, {mode}": _SimScores(F, with_truth=synthtown and who == "ViDAR") for mode in actions for who in methods}
    town_of = _town_getter(world_cfg, town_fn) if synthtown or any(m != "logged" for m in actions) else None
    from vidar_world.envs.imagine import resample_to_rig

    for s in range(0, len(clips), batch_size):
        chunk = clips[s : s + batch_size]
        acts, truth = [], []  # per (mode, clip), mode-major: one batched model call for the whole chunk
        for mode in actions:
            for c in chunk:
                if mode == "logged":
                    a = np.asarray(c.future_actions, np.float32)
                    fp, fv = c.future_points, c.future_valid
                else:
                    a = counterfactual_actions(c, mode)
                    fp, fv = town_of(c).true_future(c, a)
                acts.append(a)
                truth.append([truth_on_rig(fp[t], fv[t], rig) for t in range(F)])
        pred_pts, pred_val, pred_col, pred_prob = imagine_on_rig(model, rig, list(chunk) * len(actions), np.stack(acts),
                                                                 return_collisions=True,
                                                                 observed_collisions=observed_collisions)
        for k, (a, tr) in enumerate(zip(acts, truth)):
            mode, c = actions[k // len(chunk)], chunk[k % len(chunk)]
            row = rows[f"ViDAR, {mode}"]
            row.predicted.append(bool(pred_col[k].any()))  # the env would end this episode
            row.peaks.append(float(pred_prob[k].max()))
            if synthtown:  # the true drive's own collision at the keyframes: SynthTown's cars never react to the ego
                row.truths.append(bool(town_of(c).drive_collisions(c, a).any()))
            copies = baselines.lidar_copy(c.history_points[-1], c.history_valid[-1], a, c.lidar_to_ego)
            gd, ghit = baselines.ground_plane_depth(dirs, float(c.lidar_to_ego[2, 3]))
            ground = dirs * gd[:, None]
            for t in range(F):
                tp, tv, res = tr[t]
                row.add(t, pred_pts[k, t], pred_val[k, t], tp, tv, grid, res)
                cp, cv = resample_to_rig(copies[t], np.ones(len(copies[t]), bool), rig)
                rows[f"LiDAR copy, {mode}"].add(t, cp, cv, tp, tv, grid, res)
                rows[f"Ground-plane prior, {mode}"].add(t, ground, ghit, tp, tv, grid, res)
        if progress:
            progress.update(len(chunk))
    return {name: r.summary() for name, r in rows.items()}


def crash_counts(peaks, truths, threshold: float) -> dict:
    """Imagined episodes at another flag threshold, from a simulator row's `collision_peaks` and `true_collisions`.

    An episode ends on a predicted collision where its peak footprint probability exceeds `threshold` (the env's
    `collision_prob > collision_threshold`). Returns `{"predicted", "true", "false", "missed"}` episode counts.
    """
    p, t = np.asarray(peaks, np.float64), np.asarray(truths, bool)
    if p.shape != t.shape or p.ndim != 1:
        raise ValueError(f"crash_counts: {p.shape} peaks against {t.shape} truths")
    return _episode_counts(p > threshold, t)


def _episode_counts(predicted, truths) -> dict:
    """Per-rollout flags and truths `[N]` bool -> `{"predicted", "true", "false", "missed"}` episode counts."""
    pred, t = np.asarray(predicted, bool), np.asarray(truths, bool)
    return {"predicted": int(pred.sum()), "true": int(t.sum()), "false": int((pred & ~t).sum()),
            "missed": int((t & ~pred).sum())}


# ---------------------------------------------------------------------------- report


def _fmt(v, nd=2):
    return "n/a" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.{nd}f}"


def _data_label(results: dict) -> str:
    """Where the clips came from, for the table's caption: SynthTown's test towns, or the data spec and split."""
    data, split = results.get("data", "synthtown"), results.get("split", "test")
    return f"SynthTown {split} towns" if data == "synthtown" else f"{data}, split {split}"


def markdown_table(results: dict) -> str:
    F = results["num_future"]
    hz = [f"{0.5 * (t + 1):.1f}s" for t in range(F)]
    lines = []
    if results.get("simulator"):
        lines += [
            "## Simulator: what ViDAR-Imagine-v0 returns (leads)", "",
            "The model's occupancy read out along the LiDAR rig's own rays (all beams x azimuths), with the model's "
            "own decision of which rays return, scored against the true sweep on the same rays. Chamfer distance "
            "(m^2, squared, lower is better; both clouds cropped to the forecast volume) per future horizon; return "
            "precision / recall per rig ray (a ray returns where it is valid inside the forecast volume), pooled over "
            f"clips and horizons. {results.get('simulator_clips', results['num_clips'])} test clips per history; "
            "left / right: turns that were never driven, against the world's ray-cast truth for them. Predicted "
            "collisions: rollouts in which the env's collision check (occupancy in the ego footprint) fires, which "
            "would end an imagined episode; on SynthTown also those the true drive does not have (false), the true "
            "drives that collide and those of them not predicted (missed). "
            + (f"The flag is the env's with observed_collisions={results['observed_collisions']!r} (the newest history "
               "sweep's returns in the ego box also fire it)" if results.get("observed_collisions") else "The flag is the model's")
            + (f", at threshold {results['collision_threshold']:g}." if "collision_threshold" in results else "."),
            "",
            "| History | Method | Actions | " + " | ".join(hz) + " | Precision | Recall | Predicted collisions |",
            "|---|---|---|" + "---|" * F + "---|---|---|",
        ]
        for hist, rows in results["simulator"].items():
            for name, r in rows.items():
                who, acts = name.rsplit(", ", 1) if ", " in name else (name, "")
                col = f"{r['predicted_collision_episodes']} / {r['episodes']}" if r.get("episodes") else "-"
                if r.get("true_collision_episodes") is not None:
                    col += (f" ({r['false_collision_episodes']} false; truth {r['true_collision_episodes']}, "
                            f"{r['missed_collision_episodes']} missed)")
                lines.append(f"| {hist} | {who} | {acts} | " + " | ".join(_fmt(v) for v in r["cd"])
                             + f" | {_fmt(r.get('precision_all'), 3)} | {_fmt(r.get('recall_all'), 3)} | {col} |")
        lines += ["", "## Paper protocol: read out along the true future rays", ""]
    lines += [
        "Every method forecasts along the ground-truth rays (it is told which rays return and where they point), "
        "as in the paper; for comparison with the literature, not what a simulator can do. "
        f"Chamfer distance (m^2, squared, lower is better) per future horizon; ray depth L1 (m) and AbsRel "
        f"averaged over the horizons. {results['num_clips']} test clips per history, {_data_label(results)}.",
        "",
        "| History | Method | " + " | ".join(hz) + " | L1 (m) | AbsRel |",
        "|---|---|" + "---|" * F + "---|---|",
    ]
    for hist, rows in results["tables"].items():
        for name, r in rows.items():
            if r is None:
                lines.append(f"| {hist} | {name} | " + " | ".join(["not trained"] + [""] * (F - 1)) + " | | |")
                continue
            lines.append(f"| {hist} | {name} | " + " | ".join(_fmt(v) for v in r["cd"]) + f" | {_fmt(r.get('l1_mean'))} | {_fmt(r.get('absrel_mean'), 3)} |")
    if results.get("counterfactual"):
        cf = results["counterfactual"]
        lines += ["", f"Counterfactual ({cf['history']} history, {cf['num_clips']} clips): forecasts under actions "
                  "that were never driven, scored against SynthTown's ray-cast truth for those actions.", "",
                  "| Method | Actions | " + " | ".join(hz) + " | L1 (m) | AbsRel |", "|---|---|" + "---|" * F + "---|---|"]
        for name, r in cf["rows"].items():
            who, acts = name.split(", ") if ", " in name else (name, "")
            lines.append(f"| {who} | {acts} | " + " | ".join(_fmt(v) for v in r["cd"]) + f" | {_fmt(r.get('l1_mean'))} | {_fmt(r.get('absrel_mean'), 3)} |")
    return "\n".join(lines) + "\n"


def plot_results(results: dict, path) -> None:
    """CD vs horizon: the simulator table's curves on the top row (if any), the paper protocol's below."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tables = results["tables"]
    sim = results.get("simulator") or {}
    ncols = max(len(tables) + (1 if results.get("counterfactual") else 0), len(sim), 1)
    nrows = 2 if sim else 1
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 4 * nrows), squeeze=False)
    for ax in axes.flat:
        ax.set_visible(False)
    F = results["num_future"]
    x = 0.5 * np.arange(1, F + 1)

    def panel(ax, title):
        ax.set_visible(True)
        ax.set(title=title, xlabel="horizon (s)", ylabel="Chamfer distance (m$^2$)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)

    for ax, (hist, rows) in zip(axes[0], sim.items()):
        colors, styles = {}, {"logged": "-", "left": "--", "right": ":"}
        for name, r in rows.items():
            who, acts = name.rsplit(", ", 1) if ", " in name else (name, "")
            c = colors.setdefault(who, f"C{len(colors)}")
            ax.plot(x, r["cd"], marker="o", ms=3, color=c, ls=styles.get(acts, "-"), label=name)
        panel(ax, f"simulator (rig rays), {hist} history")
    paper = axes[-1]
    for ax, (hist, rows) in zip(paper, tables.items()):
        for name, r in rows.items():
            if r is not None and name != "Zero error":
                ax.plot(x, r["cd"], marker="o", label=name)
        panel(ax, f"paper protocol (true rays), {hist} history")
    if results.get("counterfactual"):
        ax = paper[len(tables)]
        for name, r in results["counterfactual"]["rows"].items():
            ax.plot(x, r["cd"], marker="o", label=name)
        panel(ax, "paper protocol: counterfactual vs SynthTown truth")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _json_safe(x):
    """NaN -> null, so results.json is strict JSON."""
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


# ---------------------------------------------------------------------------- CLI


def _world_of_checkpoint(path, model):
    """The WorldConfig the checkpoint was trained on (its train config's world overrides), cameras at the model's size."""
    from vidar_world.checkpoints import load_checkpoint
    from vidar_world.config_utils import from_dict
    from vidar_world.train import TrainConfig, world_config
    from vidar_world.world.config import WorldConfig

    tc = load_checkpoint(path).get("train_config")
    if tc:
        try:
            return world_config(from_dict(TrainConfig, tc), model.config)
        except (ValueError, TypeError):
            pass
    h, w = model.config.image_size
    return from_dict(WorldConfig, {"camera": {"height": h, "width": w}})


def add_arguments(parser) -> None:
    parser.add_argument("--checkpoint", default=None, help="model checkpoint (default: the shipped vidar_world/assets/vidar_default.pt)")
    parser.add_argument("--dvr-checkpoint", default=None, help="DVR-ablation checkpoint (row marked 'not trained' without it)")
    parser.add_argument("--data", default="synthtown", help="synthtown (default) or nuscenes:/path[:version] (no counterfactual rows)")
    parser.add_argument("--split", default=None,
                        help="split to score (default: test; for nuScenes the version's test split when it has test scenes, "
                             "else val, e.g. v1.0-mini's mini_val and v1.0-trainval's val; 'all' = every scene)")
    parser.add_argument("--num-clips", type=int, default=32,
                        help="test clips, drawn with the longest history; each shorter history is their last frames")
    parser.add_argument("--histories", type=int, nargs="+", default=[2, 6], help="history frames (2 = 1 s, 6 = 3 s)")
    parser.add_argument("--counterfactual-clips", type=int, default=None, help="clips for the counterfactual rows (default: --num-clips; 0: skip)")
    parser.add_argument("--simulator-clips", type=int, default=None,
                        help="clips per history for the simulator table, the first of the test clips (default and at most: --num-clips; 0: skip)")
    parser.add_argument("--cache-dir", default=None, help="clip cache for the test split (default: render on the fly)")
    parser.add_argument("--observed-collisions", choices=("still", "moving"), default=None,
                        help="score the env flag of ViDAR-Imagine-v0(observed_collisions=...) in the simulator table "
                             "(default: the model's own flag, the env's default)")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--out", default="out/eval")


def _check_args(args) -> None:
    """Bad arguments fail before minutes of evaluation, not after (an unwritable --out, a zero batch)."""
    for name in ("batch_size", "threads"):
        v = getattr(args, name, None)
        if v is not None and v < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {v}")
    for name in ("num_clips", "counterfactual_clips", "simulator_clips"):
        v = getattr(args, name, None)
        if v is not None and v < 0:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {v}")
    if any(h < 1 for h in args.histories):
        raise ValueError(f"--histories must be >= 1 frame each, got {args.histories}")
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise ValueError(f"--out {out}: cannot write there ({e.strerror or e})") from None


def eval_split(data: str, split: str | None) -> str:
    """The split `evaluate` scores: `split` if given (SynthTown / random: train, val or test), else the
    default for the data: "test" for SynthTown, `nuscenes.default_eval_split` for a nuScenes folder
    (v1.0-mini and v1.0-trainval have no test scenes: "val")."""
    if data.startswith("nuscenes:"):
        if split is not None:
            return split
        from vidar_world.data.nuscenes import default_eval_split
        from vidar_world.data.sources import parse_spec

        opts = parse_spec(data)[1]
        return default_eval_split(opts["root"], opts["version"])
    if split is not None and split not in ("train", "val", "test"):
        raise ValueError(f"--split {split!r}: {data} has the splits train, val and test")
    return "test" if split is None else split


def run(args) -> int:
    from tqdm import tqdm

    from vidar_world.checkpoints import DEFAULT_CHECKPOINT, load_model
    from vidar_world.train import make_dataset

    _check_args(args)
    split = eval_split(args.data, getattr(args, "split", None))  # before the model loads (reads the folder's scene list)
    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.time()
    ckpt = Path(args.checkpoint) if args.checkpoint else DEFAULT_CHECKPOINT
    model = load_model(ckpt)
    dvr = load_model(args.dvr_checkpoint) if args.dvr_checkpoint else None
    grid = model.config.grid
    from vidar_world.envs.imagine import resolve_collision_threshold

    observed = getattr(args, "observed_collisions", None) or False
    results = {"checkpoint": str(ckpt), "dvr_checkpoint": args.dvr_checkpoint, "num_clips": args.num_clips, "data": args.data,
               "observed_collisions": observed,  # the env flag's option and threshold, as imagine_on_rig uses them
               "collision_threshold": resolve_collision_threshold(model, None, observed),
               "split": split, "tables": {}}
    n_cf = args.num_clips if args.counterfactual_clips is None else args.counterfactual_clips
    n_sim = args.num_clips if getattr(args, "simulator_clips", None) is None else args.simulator_clips
    n_sim = max(0, min(n_sim, args.num_clips))  # the simulator scores the first clips of the test split
    # left / right turns need the world's truth for actions never driven: SynthTown only
    sim_actions = SIMULATOR_ACTIONS if args.data == "synthtown" else ("logged",)
    if n_sim > 0:
        results["simulator"], results["simulator_clips"] = {}, n_sim
    total = (args.num_clips + n_sim) * len(args.histories) + (n_cf if args.data == "synthtown" else 0)
    bar = tqdm(total=total, desc="evaluate", unit="clip", file=sys.stderr, dynamic_ncols=True)
    base_world = _world_of_checkpoint(ckpt, model)
    # One set of clips with the longest history; each shorter history is its last frames: every history length
    # is scored on the same scenes, the same "now" and the same futures (a paired comparison).
    wcfg = dataclasses.replace(base_world, num_history=max(args.histories))
    ds = make_dataset(args.data, split, args.num_clips, wcfg, args.cache_dir)
    longest = [ds[i] for i in range(len(ds))]
    for H in args.histories:
        clips = [c.last_history(H) for c in longest]
        rows = evaluate_models({"ViDAR (ours)": model, "DVR ablation": dvr}, clips, grid, args.batch_size, bar)
        results["num_future"] = clips[0].num_future
        # H frames at 2 Hz: the paper (after 4D-Occ) names 2 frames "1 s" and 6 frames "3 s".
        label = f"{0.5 * H:g} s"
        results["tables"][label] = rows
        if n_sim > 0:
            results["simulator"][label] = evaluate_simulator(model, clips[:n_sim], wcfg, grid, sim_actions, bar,
                                                             town_fn=getattr(ds, "town", None), batch_size=args.batch_size,
                                                             observed_collisions=observed)
        if H == args.histories[0] and args.data == "synthtown" and n_cf > 0:
            cf_clips = clips[:n_cf]
            logged = rows["ViDAR (ours)"] if n_cf == len(clips) else evaluate_models({"ViDAR (ours)": model}, cf_clips, grid, args.batch_size)["ViDAR (ours)"]
            cf = evaluate_counterfactual(model, cf_clips, wcfg, grid, bar, town_fn=getattr(ds, "town", None))
            results["counterfactual"] = {"history": label, "num_clips": len(cf_clips), "rows": {"ViDAR, logged actions": logged, **cf}}
    bar.close()
    results["wall_s"] = time.time() - t0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    md = markdown_table(results)
    (out / "table.md").write_text(md)
    (out / "results.json").write_text(json.dumps(_json_safe(results), indent=2))
    plot_results(results, out / "cd_vs_horizon.png")
    print(md)
    print(f"wrote {out / 'table.md'}, {out / 'results.json'}, {out / 'cd_vs_horizon.png'} in {results['wall_s'] / 60:.1f} min")
    return 0

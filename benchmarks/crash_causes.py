"""What the true crashes of `vidar-world evaluate`'s simulator rows hit, and which of them each flag found.

For the clips one `evaluate` run scored (same split, clips and history; SynthTown only), every drive (logged, left,
right) that truly collides is classed by what the ego box first meets (`policies.scoring.collision_cause`: a moving
car from the side, `car_side`; from behind a slow ego, `car_rear`; any other moving car, `car`; a building, pole,
tree or parked car, `static`); then, for each results file given, how many of them its flag found (the rollout's
peak probability above that run's threshold; "found" matches neither the step nor the obstacle: a flag that fired
on something else in the same drive counts too); and for each logged drive a flag ends falsely, where the ego box was
at the step that ended it (`false_crash_cause`):

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/crash_causes.py model=out/eval-val/results.json \\
        observed=out/eval-val-observed/results.json --json out/crash_causes.json

The runs must have scored the same checkpoint's clips (split and clip count are read from the first); each run's
true crashes must be the re-driven ones.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vidar_world.evaluate import SIMULATOR_ACTIONS as MODES  # noqa: E402


def town_and_clip(towns: dict, split: str, item: int, world_cfg):
    """`evaluate`'s clip `item` of `split` (as `SynthTownDataset`) and its town, built once into `towns`."""
    from vidar_world.data.dataset import split_seed
    from vidar_world.world.synthtown import SynthTown

    seed, idx = split_seed(split, item, world_cfg.clips_per_town)
    if seed not in towns:
        towns[seed] = SynthTown(seed, world_cfg)
    return towns[seed], towns[seed].clip(idx)


def true_crashes(split: str, num_clips: int, world_cfg) -> dict:
    """`{mode: [(clip index, cause)]}` for the true drives of `evaluate`'s first `num_clips` clips that collide."""
    from vidar_world.evaluate import counterfactual_actions
    from vidar_world.policies.scoring import collision_cause

    towns, out = {}, {m: [] for m in MODES}
    for i in range(num_clips):
        town, clip = town_and_clip(towns, split, i, world_cfg)
        for mode in MODES:
            a = np.asarray(clip.future_actions, np.float32) if mode == "logged" else counterfactual_actions(clip, mode)
            hits = town.drive_collisions(clip, a)
            if hits.any():
                k = int(np.flatnonzero(hits)[0])
                pose, time = town.drive(clip, a)[k]
                out[mode].append((i, collision_cause(town, pose, time, a[k])))
    return out


MARGINS = (0.25, 0.5, 1.0)  # m: how close the ego box came to a static obstacle (box grown by this much)


def false_crash_cause(town, clip, actions, step: int) -> str:
    """What lay at the ego box of future `step` (1-based) of `actions`, for a drive the true world drives on:
    "a car's box at now - X s" for the latest history frame at which a moving car's box overlapped it (the model
    may keep a car where it saw it), else "static in the box grown by M m" for the smallest margin M at which the box,
    its half extents grown by M, overlaps a building, pole, tree or parked car (so within M m, up to M * sqrt 2 at the
    corners), else "nothing near". Only the keyframe pose is looked at, and moving cars only at the history's times."""
    from vidar_world.world.ego import boxes_overlap, footprint

    pose, _ = town.drive(clip, actions)[step - 1]
    c0, h0, yaw0 = footprint(pose)
    for k in range(clip.num_history):
        cc, ch, cy = town.cars.footprints(clip.now - 0.5 * k)
        if boxes_overlap(c0, h0, yaw0, cc, ch, cy).any():
            return f"a car's box at now - {0.5 * k:g} s"
    ob = town.town.obstacles
    for m in MARGINS:
        if boxes_overlap(c0, h0 + m, yaw0, ob.center, ob.half, ob.yaw).any():
            return f"static in the box grown by {m:g} m"
    return "nothing near"


FALSE_HEAD = ["| flag | history | clip | town | step ending it | probability | the ego box there |",
              "|---|---|---:|---|---:|---:|---|"]


def false_logged_crashes(runs: dict, split: str, world_cfg, model) -> list[dict]:
    """For each run's logged drives that end on a false crash: the clip, the step that ended it (the drive
    re-imagined with the run's flag), its probability and `false_crash_cause`."""
    from vidar_world.evaluate import imagine_on_rig, lidar_rig

    rig, towns, lines = lidar_rig(world_cfg), {}, []
    for label, res in runs.items():
        for hist, rows in res["simulator"].items():
            r, th = rows["ViDAR, logged"], res["collision_threshold"]
            for i, (peak, truth) in enumerate(zip(r["collision_peaks"], r["true_collisions"])):
                if truth or peak <= th:
                    continue
                town, clip = town_and_clip(towns, split, i, world_cfg)
                clip = clip.last_history(int(round(2 * float(hist.split()[0]))))
                a = np.asarray(clip.future_actions, np.float32)
                prob = imagine_on_rig(model, rig, [clip], a[None], return_collisions=True,
                                      observed_collisions=res.get("observed_collisions") or False)[3][0]
                if abs(float(prob.max()) - peak) > 1e-4:
                    raise ValueError(f"{label}, {hist}, clip {i}: re-imagined peak {prob.max():.4f}, the run recorded {peak:.4f}")
                step = int(np.argmax(prob > th)) + 1  # the step that ends the episode
                lines.append({"flag": label, "history": hist, "clip": i, "town": town.seed, "step": step,
                              "probability": round(float(prob[step - 1]), 4),
                              "cause": false_crash_cause(town, clip, a, step)})
    return lines


def found_table(crashes: dict, runs: dict) -> str:
    """Markdown: per (action, cause) the true crashes, and per run and history how many its flag found."""
    for label, res in runs.items():
        for hist, rows in res["simulator"].items():
            for mode in MODES:
                truth = {i for i, t in enumerate(rows[f"ViDAR, {mode}"]["true_collisions"]) if t}
                if truth != {i for i, _ in crashes[mode]}:
                    raise ValueError(f"{label}, {hist}, {mode}: its true crashes {sorted(truth)} are not the re-driven "
                                     f"clips' {sorted(i for i, _ in crashes[mode])} (another split or clips?)")
    cols = [(label, hist) for label, res in runs.items() for hist in res["simulator"]]
    lines = ["| actions | hit | true crashes | " + " | ".join(f"found: {l}, {h} history" for l, h in cols) + " |",
             "|---|---|---:|" + "---:|" * len(cols)]
    for mode in MODES:
        by_cause = collections.defaultdict(list)
        for i, cause in crashes[mode]:
            by_cause[cause].append(i)
        for cause, idx in sorted(by_cause.items()):
            cells = []
            for label, hist in cols:
                res = runs[label]
                r = res["simulator"][hist][f"ViDAR, {mode}"]
                cells.append(str(sum(r["collision_peaks"][i] > res["collision_threshold"] for i in idx)))
            lines.append(f"| {mode} | {cause} | {len(idx)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", metavar="LABEL=RESULTS", help="label=results.json of `vidar-world evaluate`")
    ap.add_argument("--checkpoint", default=None, help="the runs' checkpoint, where its recorded path is not on this machine")
    ap.add_argument("--json", default=None, help="also write the true crashes {mode: [[clip, cause], ...]} here")
    args = ap.parse_args(argv)
    runs = {}
    for spec in args.runs:
        label, _, path = spec.partition("=")
        if not path:
            raise SystemExit(f"{spec!r}: expected LABEL=path/to/results.json")
        runs[label] = json.loads(Path(path).read_text())
    first = next(iter(runs.values()))
    for key in ("checkpoint", "split", "simulator_clips", "data"):
        if len({str(r.get(key)) for r in runs.values()}) != 1:
            raise SystemExit(f"the runs differ in {key}: {[r.get(key) for r in runs.values()]}")
    if first.get("data", "synthtown") != "synthtown":
        raise SystemExit(f"true crashes need SynthTown clips, the runs scored {first['data']}")
    from vidar_world.checkpoints import load_model
    from vidar_world.evaluate import _world_of_checkpoint

    ckpt = args.checkpoint or first["checkpoint"]
    if not Path(ckpt).is_file():
        raise SystemExit(f"checkpoint {ckpt} (recorded by the runs) is not here: pass --checkpoint")
    longest = max(int(round(2 * float(h.split()[0]))) for h in first["simulator"])  # "1 s" -> 2 frames, as evaluate
    model = load_model(ckpt)
    wcfg = dataclasses.replace(_world_of_checkpoint(Path(ckpt), model), num_history=longest)
    crashes = true_crashes(first["split"], int(first["simulator_clips"]), wcfg)
    print(f"{ckpt}, {first['split']} split, {first['simulator_clips']} clips: true crashes by what they hit, and how many "
          "each flag found (at its run's threshold)")
    print(found_table(crashes, runs))
    print("\nLogged drives ending on a false crash: where the ego box was at the step that ended it")
    false = false_logged_crashes(runs, first["split"], wcfg, model)
    print("\n".join(FALSE_HEAD + [f"| {r['flag']} | {r['history']} | {r['clip']} | {r['town']} | {r['step']} | "
                                   f"{r['probability']:.2f} | {r['cause']} |" for r in false]))
    if args.json:
        Path(args.json).write_text(json.dumps({"runs": args.runs, "crashes": crashes, "false_logged": false}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

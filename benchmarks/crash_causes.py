"""What the true crashes of `vidar-world evaluate`'s simulator rows hit, and which of them each flag found.

For the clips one `evaluate` run scored (same split, clips and history; SynthTown only), every drive (logged, left,
right) that truly collides is classed by what the ego box first meets (`policies.scoring.collision_cause`: a moving
car from the side, `car_side`; from behind a slow ego, `car_rear`; any other moving car, `car`; a building, pole,
tree or parked car, `static`); then, for each results file given, how many of them its flag found (the rollout's
peak probability above that run's threshold; "found" matches neither the step nor the obstacle: a flag that fired
on something else in the same drive counts too):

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


def true_crashes(split: str, num_clips: int, world_cfg) -> dict:
    """`{mode: [(clip index, cause)]}` for the true drives of `evaluate`'s first `num_clips` clips that collide."""
    from vidar_world.policies.scoring import collision_cause
    from vidar_world.data.dataset import split_seed
    from vidar_world.evaluate import counterfactual_actions
    from vidar_world.world.synthtown import SynthTown

    towns, out = {}, {m: [] for m in MODES}
    for i in range(num_clips):
        seed, idx = split_seed(split, i, world_cfg.clips_per_town)
        town = towns.setdefault(seed, SynthTown(seed, world_cfg))
        clip = town.clip(idx)
        for mode in MODES:
            a = np.asarray(clip.future_actions, np.float32) if mode == "logged" else counterfactual_actions(clip, mode)
            hits = town.drive_collisions(clip, a)
            if hits.any():
                k = int(np.flatnonzero(hits)[0])
                pose, time = town.drive(clip, a)[k]
                out[mode].append((i, collision_cause(town, pose, time, a[k])))
    return out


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
    wcfg = dataclasses.replace(_world_of_checkpoint(Path(ckpt), load_model(ckpt)), num_history=longest)
    crashes = true_crashes(first["split"], int(first["simulator_clips"]), wcfg)
    print(f"{ckpt}, {first['split']} split, {first['simulator_clips']} clips: true crashes by what they hit, and how many "
          "each flag found (at its run's threshold)")
    print(found_table(crashes, runs))
    if args.json:
        Path(args.json).write_text(json.dumps({"runs": args.runs, "crashes": crashes}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

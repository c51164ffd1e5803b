"""What the true crashes of `vidar-world evaluate`'s simulator rows hit, and which of them each flag found.

For the clips one `evaluate` run scored (same split, clips and history; SynthTown only), every drive (logged, left,
right) that truly collides is classed by what the ego box first meets (`policies.scoring.collision_cause`: a moving
car from the side, `car_side`; from behind a slow ego, `car_rear`; any other moving car, `car`; a building, pole,
tree or parked car, `static`); then, for each results file given, how many of them its flag found (the rollout's
peak probability above that run's threshold):

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/crash_causes.py model=out/eval-val/results.json \\
        observed=out/eval-val-observed/results.json

The runs must have scored the same checkpoint's clips (split and clip count are read from the first).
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

MODES = ("logged", "left", "right")


def true_crashes(split: str, num_clips: int, world_cfg) -> dict:
    """`{mode: [(clip index, cause)]}` for the true drives of `evaluate`'s first `num_clips` clips that collide."""
    from policies.scoring import collision_cause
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
                if not all(r["true_collisions"][i] for i in idx):
                    raise ValueError(f"{label}: its truth differs from the re-driven clips (another split or clips?)")
                cells.append(str(sum(r["collision_peaks"][i] > res["collision_threshold"] for i in idx)))
            lines.append(f"| {mode} | {cause} | {len(idx)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", metavar="LABEL=RESULTS", help="label=results.json of `vidar-world evaluate`")
    args = ap.parse_args(argv)
    runs = {}
    for spec in args.runs:
        label, _, path = spec.partition("=")
        if not path:
            raise SystemExit(f"{spec!r}: expected LABEL=path/to/results.json")
        runs[label] = json.loads(Path(path).read_text())
    first = next(iter(runs.values()))
    if len({r["checkpoint"] for r in runs.values()}) != 1 or len({r["split"] for r in runs.values()}) != 1:
        raise SystemExit("the runs scored different checkpoints or splits")
    from vidar_world.checkpoints import load_model
    from vidar_world.evaluate import _world_of_checkpoint

    ckpt = first["checkpoint"]
    longest = max(int(round(2 * float(h.split()[0]))) for h in first["simulator"])  # "1 s" -> 2 frames, as evaluate
    wcfg = dataclasses.replace(_world_of_checkpoint(Path(ckpt), load_model(ckpt)), num_history=longest)
    crashes = true_crashes(first["split"], int(first["simulator_clips"]), wcfg)
    print(f"{ckpt}, {first['split']} split, {first['simulator_clips']} clips: true crashes by what they hit, and how many "
          "each flag found (at its run's threshold)")
    print(found_table(crashes, runs))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

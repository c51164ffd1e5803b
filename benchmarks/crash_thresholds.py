"""Imagined crashes at other flag thresholds, from one `vidar-world evaluate` run's simulator rows.

`evaluate` records for each imagined rollout the footprint's peak collision probability and whether the true
drive collides (`collision_peaks`, `true_collisions`), so the env flag's false and missed crashes can be read at
any threshold without re-running the model:

    OMP_NUM_THREADS=1 .venv/bin/vidar-world evaluate --split val --num-clips 48 --counterfactual-clips 0 --out out/eval-val
    .venv/bin/python benchmarks/crash_thresholds.py out/eval-val/results.json --thresholds 0.1 0.15 0.2 0.25 0.3

Prints one markdown row per threshold (the run's own added, marked): per history and action, "predicted (false /
missed)" of the rollouts, the truth's crash count in the header.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vidar_world.evaluate import crash_counts  # noqa: E402


def crash_table(results: dict, thresholds) -> str:
    """Markdown: a row per threshold, a column per (history, action) of the simulator table's model rows."""
    cols = []
    for hist, rows in results.get("simulator", {}).items():
        for name, r in rows.items():
            if name.startswith("ViDAR, ") and "true_collisions" in r:
                cols.append((f"{hist}, {name.split(', ', 1)[1]}", r))
    if not cols:
        raise ValueError("no simulator rows with collision_peaks and true_collisions: run a newer `vidar-world evaluate` "
                         "on SynthTown clips")
    head = [f"{label} (truth {sum(r['true_collisions'])} of {len(r['true_collisions'])})" for label, r in cols]
    lines = ["| threshold | " + " | ".join(head) + " |", "|---" * (len(cols) + 1) + "|"]
    shipped = results.get("collision_threshold")
    if shipped is not None and not any(abs(t - shipped) < 1e-9 for t in thresholds):
        thresholds = sorted([*thresholds, shipped])
    for th in thresholds:
        cells = []
        for _, r in cols:
            c = crash_counts(r["collision_peaks"], r["true_collisions"], th)
            cells.append(f"{c['predicted']} ({c['false']} / {c['missed']})")
        mark = " (run's)" if shipped is not None and abs(th - shipped) < 1e-9 else ""
        lines.append(f"| {th:g}{mark} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", help="results.json of `vidar-world evaluate`")
    ap.add_argument("--thresholds", type=float, nargs="+", default=[0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5])
    args = ap.parse_args(argv)
    bad = [t for t in args.thresholds if not 0.0 < t < 1.0]
    if bad:
        raise SystemExit(f"--thresholds must lie in (0, 1), got {bad}")
    results = json.loads(Path(args.results).read_text())
    print(f"{results.get('checkpoint')}: imagined episodes ending on a predicted crash, predicted (false / missed), "
          f"{results.get('split', 'test')} split")
    print(crash_table(results, args.thresholds))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

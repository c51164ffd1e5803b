"""The planning summary table of docs/planners.md, generated from `examples/mbrl_rollouts.py` result files.

    .venv/bin/python benchmarks/planning_table.py docs/results/planning_safety_v2.json \
        docs/results/planning_safety_v3.json --labels v2 v3

One row per policy, one column group per file: success with its 95% Wilson interval,
collisions the policy owns / unavoidable ones, mean progress and its share of
`cem_truth`'s in the same file. `tests/test_docs.py` checks that docs/planners.md holds
exactly these lines, so the page cannot drift from the files.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from vidar_world.policies.scoring import UNAVOIDABLE, wilson_interval


def cell(rows: list[dict], ref_progress: float | None) -> str:
    n, succ = len(rows), sum(r["success"] for r in rows)
    lo, hi = wilson_interval(succ, n)
    unavoidable = sum(r["collision"] and r.get("cause") in UNAVOIDABLE for r in rows)
    own = sum(r["collision"] for r in rows) - unavoidable
    prog = float(np.mean([r["progress_m"] for r in rows]))
    share = f", {prog / ref_progress:.0%}" if ref_progress else ""
    return f"{succ}/{n} [{lo:.2f}, {hi:.2f}] | {own} / {unavoidable} | {prog:.1f} m{share}"


def table(paths, labels) -> list[str]:
    results = [json.loads(Path(p).read_text())["results"] for p in paths]
    head = "| policy | " + " | ".join(f"{lb}: success [95% CI] | {lb}: collisions own / unavoidable | "
                                      f"{lb}: progress, vs cem_truth" for lb in labels) + " |"
    lines = [head, "|---|" + "---|---|---|" * len(labels)]
    policies = list(dict.fromkeys(name for res in results for name in res))
    for name in policies:
        cells = []
        for res in results:
            ref = res.get("cem_truth")
            ref_prog = float(np.mean([r["progress_m"] for r in ref])) if ref else None
            cells.append(cell(res[name], ref_prog) if name in res else "- | - | -")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", nargs="+", help="mbrl_results.json files of examples/mbrl_rollouts.py")
    ap.add_argument("--labels", nargs="+", default=None)
    args = ap.parse_args()
    labels = args.labels or [Path(p).stem for p in args.results]
    if len(labels) != len(args.results):
        ap.error(f"{len(args.results)} result files but {len(labels)} labels")
    print("\n".join(table(args.results, labels)))


if __name__ == "__main__":
    main()

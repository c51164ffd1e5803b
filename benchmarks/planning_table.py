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

from vidar_world.policies.scoring import episode_summary


def cell(rows: list[dict], ref_progress: float | None) -> str:
    e = episode_summary(rows)
    lo, hi = e["success_ci"]
    share = f", {e['progress'] / ref_progress:.0%}" if ref_progress else ""
    return f"{e['success']}/{e['n']} [{lo:.2f}, {hi:.2f}] | {e['own']} / {e['unavoidable']} | {e['progress']:.1f} m{share}"


def table(paths, labels) -> list[str]:
    results = [json.loads(Path(p).read_text())["results"] for p in paths]
    head = "| policy | " + " | ".join(f"{lb}: success [95% CI] | {lb}: collisions own / unavoidable | "
                                      f"{lb}: progress, vs cem_truth" for lb in labels) + " |"
    lines = [head, "|---|" + "---|---|---|" * len(labels)]
    policies = list(dict.fromkeys(name for res in results for name in res))
    for name in policies:
        cells = []
        for res in results:
            ref_prog = episode_summary(res["cem_truth"])["progress"] if "cem_truth" in res else None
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

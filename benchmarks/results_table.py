"""The README's "results at a glance" fidelity table, generated from evaluation JSON files.

    .venv/bin/python benchmarks/results_table.py docs/results/eval_v1.json docs/results/eval_v2.json --labels v1 v2

Each JSON is what `vidar-world evaluate --out DIR` writes to `DIR/results.json` (copied into
docs/). The table is printed as Markdown; `tests/test_docs.py` checks that the README holds
exactly these lines, so the numbers on the front page cannot drift from the files.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def _f(v) -> str:
    return "n/a" if v is None or v != v else f"{v:.2f}"


def rows(results: dict, label: str) -> list[str]:
    """Markdown rows: the simulator CD at 0.5 / 1 / 3 s for logged actions with 1 s and 3 s of history,
    the predicted-collision count, and the paper-protocol CD at 0.5 s with 1 s of history."""
    out = []
    for hist in ("1 s", "3 s"):
        sim = results["simulator"][hist]
        m, c = sim["ViDAR, logged"], sim["LiDAR copy, logged"]
        cd, cc = m["cd"], c["cd"]
        out.append(f"| {label}, {hist} history | {_f(cd[0])} / {_f(cd[1])} / {_f(cd[-1])} | "
                   f"{_f(cc[0])} / {_f(cc[1])} / {_f(cc[-1])} | {m['precision_all']:.2f} / {m['recall_all']:.2f} | "
                   f"{m['predicted_collision_episodes']} / {m['episodes']} | "
                   f"{_f(results['tables'][hist]['ViDAR (ours)']['cd'][0])} |")
    return out


HEADER = ["| model | simulator CD 0.5 / 1 / 3 s (m²) | LiDAR copy, same rays | return precision / recall | "
          "imagined collisions (logged drives) | paper-protocol CD 0.5 s |",
          "|---|---|---|---|---|---|"]


def table(paths, labels) -> list[str]:
    lines = list(HEADER)
    for p, label in zip(paths, labels):
        lines += rows(json.loads(Path(p).read_text()), label)
    return lines


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", nargs="+", help="results.json files of vidar-world evaluate")
    ap.add_argument("--labels", nargs="+", default=None)
    args = ap.parse_args()
    labels = args.labels or [Path(p).stem for p in args.results]
    print("\n".join(table(args.results, labels)))


if __name__ == "__main__":
    main()

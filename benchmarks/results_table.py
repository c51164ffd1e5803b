"""The README's "results at a glance" fidelity table (and fidelity.md's per-action one), from evaluation JSON files.

    .venv/bin/python benchmarks/results_table.py docs/results/eval_v1.json docs/results/eval_v2.json docs/results/eval_v4.json --labels v1 v2 v4
    .venv/bin/python benchmarks/results_table.py docs/results/eval_v2.json docs/results/eval_v4.json --labels v2 v4 --horizons

Each JSON is what `vidar-world evaluate --out DIR` writes to `DIR/results.json` (copied into
docs/). The table is printed as Markdown; `tests/test_docs.py` checks that the README holds
exactly these lines (and docs/fidelity.md the `--horizons` ones), so the numbers cannot drift from the files.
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


def horizon_table(paths, labels) -> list[str]:
    """docs/fidelity.md's per-action table: simulator CD at 0.5 / 1 / 2 / 3 s per model (and the LiDAR copy of
    the last file) for logged, left and right actions with 1 s and 3 s of history, and the imagined collisions."""
    res = [json.loads(Path(p).read_text()) for p in paths]
    pick = lambda cd: " / ".join(_f(cd[i]) for i in (0, 1, 3, 5))
    lines = ["| history | actions | " + " | ".join(f"{lb} 0.5 / 1 / 2 / 3 s" for lb in labels)
             + " | LiDAR copy 0.5 / 1 / 2 / 3 s | imagined collisions " + " / ".join(labels) + " |",
             "|---|---|" + "---|" * (len(labels) + 2)]
    for hist in ("1 s", "3 s"):
        for mode in ("logged", "left", "right"):
            rows_ = [r["simulator"][hist][f"ViDAR, {mode}"] for r in res]
            copy = res[-1]["simulator"][hist][f"LiDAR copy, {mode}"]
            lines.append(f"| {hist} | {mode} | " + " | ".join(pick(r["cd"]) for r in rows_) + f" | {pick(copy['cd'])} | "
                         + " / ".join(str(r["predicted_collision_episodes"]) for r in rows_) + f" of {rows_[0]['episodes']} |")
    return lines


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", nargs="+", help="results.json files of vidar-world evaluate")
    ap.add_argument("--labels", nargs="+", default=None)
    ap.add_argument("--horizons", action="store_true", help="the per-action horizon table of docs/fidelity.md instead")
    args = ap.parse_args()
    labels = args.labels or [Path(p).stem for p in args.results]
    print("\n".join((horizon_table if args.horizons else table)(args.results, labels)))


if __name__ == "__main__":
    main()

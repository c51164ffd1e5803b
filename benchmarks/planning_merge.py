"""One planning result file from rows of several `examples/mbrl_rollouts.py` runs on the same episodes.

A run's policy names do not say its flags (`cem_risk_obs` with or without `--observed-moving`), so each row
is named here: `NAME=RESULTS.json:POLICY`. The runs must have driven the same episodes (env seeds and towns);
the output keeps each row's source and its run's arguments, for `benchmarks/planning_table.py`. A row may come from
a merged file: it then keeps the source that file recorded for it.

    .venv/bin/python benchmarks/planning_merge.py docs/results/planning_observed_v8_testtowns.json \
        cem_truth=docs/results/planning_safety_v8_testtowns.json:cem_truth \
        "cem_risk_obs + moving=out/obs_moving_test/mbrl_results.json:cem_risk_obs"
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def merge(rows: list[str]) -> dict:
    out = {"results": {}, "sources": {}}
    episodes = None
    for spec in rows:
        name, sep, src = spec.partition("=")
        path, sep2, policy = src.rpartition(":")
        if not (sep and sep2 and name and policy):
            raise ValueError(f"row {spec!r}: expected NAME=RESULTS.json:POLICY")
        run = json.loads(Path(path).read_text())
        if policy not in run["results"]:
            raise ValueError(f"row {spec!r}: {path} has no policy {policy!r} (it has {sorted(run['results'])})")
        rows_ = run["results"][policy]
        # a merged file (this script's output) keeps each row's source: take the row's own run, not the file's
        if "sources" in run and policy not in run["sources"]:
            raise ValueError(f"row {spec!r}: {path} is a merged file with no source recorded for {policy!r}")
        source = run["sources"][policy] if "sources" in run else {"file": path, "policy": policy, "args": run["args"]}
        a = source["args"]
        drive = [r["seed"] for r in rows_], a.get("town_seeds"), a.get("steps"), a.get("horizon")
        towns = [r.get("town") for r in rows_]  # older files do not record each episode's town
        if episodes is None:
            episodes, first_towns = drive, towns
        elif drive != episodes or (None not in towns + first_towns and towns != first_towns):
            raise ValueError(f"row {spec!r}: other episodes ({drive}, towns {towns}) than the first row's "
                             f"({episodes}, towns {first_towns})")
        first_towns = first_towns if None not in first_towns else towns
        out["results"][name] = rows_
        out["sources"][name] = source
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("rows", nargs="+", metavar="NAME=RESULTS.json:POLICY")
    args = ap.parse_args(argv)
    Path(args.out).write_text(json.dumps(merge(args.rows), indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

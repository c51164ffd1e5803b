"""Training-step time of this checkout against an earlier commit, side by side in one run.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_train_vs_commit.py --commit 1226a5c   # v1 code
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_train_vs_commit.py --commit 874ee9a --config cpu-v8 --points 16384

The other commit is checked out into a temporary `git worktree`; both run the same step
(synthetic batch of the `cpu` model preset, or with `--config` of a training preset's model, batch 2,
one thread, AdamW, the supervised future drawn from the same seeds) in alternating child processes
(A B A B ...), so machine load hits both alike. This checkout runs at `--precision` (default auto) and
at fp32. `--points` is the points of each synthetic sweep the training rays are drawn from (the envs'
rig holds 32 x 512 = 16384).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

STEP = r"""
import json, sys, time, torch
torch.set_num_threads(1)
sys.path.insert(0, sys.argv[1])
from vidar_world.model import ViDAR, preset
from vidar_world.model.synthetic import synthetic_batch
precision, config, points = sys.argv[2], sys.argv[4], int(sys.argv[5])
ctx = __import__("contextlib").nullcontext()
if precision != "v1":
    from vidar_world.precision import autocast, resolve_precision
    ctx = autocast("cpu", resolve_precision(precision, "cpu"))
torch.manual_seed(0)
if config == "cpu":
    cfg = preset("cpu")
else:  # a training preset's model (its model_overrides on its model preset)
    from vidar_world.train import get_preset, model_config
    cfg = model_config(get_preset(config))
model = ViDAR(cfg)
batch = synthetic_batch(cfg, 2, num_future=3, num_points=points)
opt = torch.optim.AdamW(model.parameters(), 1e-4)
gen = torch.Generator().manual_seed(0)
def step():
    with ctx:
        loss, _ = model.loss(batch, 3, gen)
    opt.zero_grad(); loss.backward(); opt.step()
step()
times = []
for _ in range(int(sys.argv[3])):
    t = time.process_time(); step(); times.append(time.process_time() - t)
print(json.dumps(times))
"""


def run(root, precision, steps, config="cpu", points=8192):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-c", STEP, root, precision, str(steps), config, str(points)],
                         capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--commit", default="1226a5c", help="the commit to compare against (default: v1)")
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds")
    ap.add_argument("--steps", type=int, default=6, help="timed steps per round and variant")
    ap.add_argument("--precision", default="auto")
    ap.add_argument("--config", default="cpu", help="cpu (the model preset; the v1 code has only that) or a training "
                                                    "preset whose model both commits know (cpu-v8)")
    ap.add_argument("--points", type=int, default=8192, help="points per synthetic sweep")
    ap.add_argument("--json", default=None, help="also write the times to this JSON file (docs/results/bench_train.json)")
    args = ap.parse_args()
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    from worktree import checkout  # benchmarks/worktree.py, beside this script

    with checkout(here, args.commit) as old:
        variants = {f"{args.commit} (fp32)": (old, "v1"), "this checkout, fp32": (here, "fp32"),
                    f"this checkout, {args.precision}": (here, args.precision)}
        times = {k: [] for k in variants}
        for r in range(args.rounds):
            for k, (root, prec) in variants.items():
                times[k] += run(root, prec, args.steps, args.config, args.points)
                print(f"  round {r + 1}: {k}: {sum(times[k]) / len(times[k]):.3f} s/step", file=sys.stderr)
    print("\n".join(table(times, args.rounds * args.steps, args.config, args.points)))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        from vidar_world.precision import cpu_description

        Path(args.json).write_text(json.dumps({"cpu": cpu_description(), "commit": args.commit, "precision": args.precision, "rounds": args.rounds,
                                               "steps": args.steps, "config": args.config, "points": args.points,
                                               "times": times}, indent=2))


def table(times: dict, n: int, config: str = "cpu", points: int = 8192) -> list[str]:
    """The Markdown table (header line, then rows) of `times` {variant: [CPU s per step]}, the first
    variant the baseline (docs/performance.md holds it, generated from the `--json` file)."""
    base = sum(next(iter(times.values()))) / len(next(iter(times.values())))
    out = [f"training step, {config} preset, batch 2, {points} points a sweep, one thread; CPU seconds, mean of {n} "
           "steps each, alternating processes",
           "", "| code | s / step | speed-up |", "|---|---:|---:|"]
    for k, t in times.items():
        m = sum(t) / len(t)
        out.append(f"| {k} | {m:.3f} | {base / m:.2f}x |")
    return out


if __name__ == "__main__":
    main()

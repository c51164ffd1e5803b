"""Per-op times of the fused CPU kernels at the shipped model's shapes: this checkout, its plain-PyTorch path
and (optionally) another commit's kernels, side by side in one run.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_kernels.py [--commit 55618d8] [--json docs/results/bench_kernels_amd.json]

Each variant runs in its own child process (the kernels are one compiled extension per checkout),
alternating A B C A B C ... for `--rounds`, so machine load hits all alike: this checkout, this checkout
with `VIDAR_FUSED=0` (the PyTorch path that CUDA and machines without a compiler take), and `--commit`
from a temporary `git worktree` (its kernels are built there on first use, 1-2 min). Each child is
pinned to one CPU (`--cpu`, -1 for none). On the 2-core VM of 2026-12-18 whole processes still came out
fast or slow (up to 1.7x on the ops that live in cache), pinned or not: hence the alternating rounds and
the best of them; `per_round` in the JSON keeps every round. An op's time is the
best over the rounds, and over 7 repeats within each, of its mean CPU ms per call. Shapes are the `cpu`
preset's: a 64 x 64 BEV of 64 channels (4 heads of 16), decoder attention with 2 points around one
reference, the env's LiDAR (32 x 512 rays) on a 64 x 64 x 16 volume; batch 1 is the env's, batch 2
training's. The decoder step loads each checkout's own shipped checkpoint: compare commits that ship the
same model (55618d8 and later ship v7). The other commit's child runs that commit's `vidar_world` (the kernels,
the model, the checkpoint) and its `envs/readout.py`, loaded by path; `vidar_world.envs` itself, which
`import vidar_world` pulls in, resolves to this checkout through the editable install, so a commit whose
package no longer imports with today's envs cannot be timed.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import contextlib

OPS = {  # key -> label
    "deform_fwd": "deformable sampling, decoder, forward (batch 1)",
    "deform_fwd_bwd": "deformable sampling, decoder, forward + backward (batch 2)",
    "add_ln_fwd": "add + layer norm [4096, 64], forward (batch 1)",
    "add_ln_fwd_bwd": "add + layer norm, forward + backward (batch 2)",
    "readout": "rig read-out, 16384 rays, soft-argmax window 2 (batch 1)",
    "decoder_step": "decoder step, shipped weights (batch 1)",
}

CHILD = r"""
import importlib.util, json, os, sys, time
root = sys.argv[1]
if int(sys.argv[2]) >= 0:
    os.sched_setaffinity(0, {int(sys.argv[2])})
sys.path.insert(0, root)
import torch
torch.set_num_threads(1)
from vidar_world.model import fused
import vidar_world.model.attention as A
from vidar_world.geometry import ForecastGrid
from vidar_world.world.config import LidarConfig
from vidar_world.world.sensors import LidarRig

spec = importlib.util.spec_from_file_location("bench_readout", os.path.join(root, "envs", "readout.py"))
readout = importlib.util.module_from_spec(spec); spec.loader.exec_module(readout)

def timed(fn, calls, repeats=7):
    # the best of `repeats` means over `calls` calls, CPU ms: what the op costs when nothing else on
    # the (shared, virtual) machine interferes
    fn(); fn()  # warm-up (and the first-use kernel build)
    best = float("inf")
    for _ in range(repeats):
        t = time.process_time()
        for _ in range(calls):
            fn()
        best = min(best, (time.process_time() - t) / calls)
    return best * 1e3

grid = ForecastGrid(bev_size=64, z_bins=16)
g = torch.Generator().manual_seed(0)
ref1 = A.metric_to_bev_grid(A.bev_cell_centres(grid), grid)[None, :, None, None, :].contiguous()
def deform_inputs(B):
    value = torch.randn(B, 4096, 4, 16, generator=g)
    off = torch.randn(B, 4096, 4, 1, 2, 2, generator=g)  # about a cell around the reference, as trained offsets
    w = torch.rand(B, 4096, 4, 1, 2, generator=g)
    return value, ref1.expand(B, -1, -1, -1, -1).contiguous(), off, w
out = {}
with torch.no_grad():
    v, r, o, w = deform_inputs(1)
    out["deform_fwd"] = timed(lambda: fused.deform_sample(v, [(64, 64)], r, o, w), 20)
v, r, o, w = deform_inputs(2)
for t in (v, o, w):
    t.requires_grad_()
go = torch.randn(2, 4096, 4, 16, generator=g)
out["deform_fwd_bwd"] = timed(lambda: torch.autograd.grad(fused.deform_sample(v, [(64, 64)], r, o, w), (v, o, w), go), 5)
norm = torch.nn.LayerNorm(64)
x1, r1 = torch.randn(1, 4096, 64, generator=g), torch.randn(1, 4096, 64, generator=g)
with torch.no_grad():
    out["add_ln_fwd"] = timed(lambda: fused.add_layer_norm(x1, r1, norm), 30)
x2, r2 = torch.randn(2, 4096, 64, generator=g).requires_grad_(), torch.randn(2, 4096, 64, generator=g).requires_grad_()
gy = torch.randn(2, 4096, 64, generator=g)
out["add_ln_fwd_bwd"] = timed(lambda: torch.autograd.grad(fused.add_layer_norm(x2, r2, norm), (x2, r2), gy), 10)
rig = readout.RigReadout(LidarRig(LidarConfig()).directions(), grid, 1.0, None, "cpu", 32, 2)
logits = torch.randn(1, 16, 64, 64, generator=g) * 3
out["readout"] = timed(lambda: rig(logits), 5)
from vidar_world.checkpoints import load_pretrained
from vidar_world.model.vidar import BEVState
model = load_pretrained()
state = BEVState(torch.randn(1, model.config.embed_dim, 64, 64, generator=g), torch.eye(4)[None])
action = torch.tensor([[1.0, 0.0, 0.02]])
with torch.no_grad():
    out["decoder_step"] = timed(lambda: model.step(state, action), 5)
print(json.dumps(out))
"""


def run(root: str, fused: bool, cpu: int = -1) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", VIDAR_FUSED="1" if fused else "0")
    out = subprocess.run([sys.executable, "-c", CHILD, root, str(cpu)], capture_output=True, text=True, env=env)
    if out.returncode != 0 or not out.stdout.strip():
        raise RuntimeError(f"bench_kernels child ({root}, fused={fused}) failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def table(times: dict) -> list[str]:
    """`times {variant: {op: ms}}` -> the Markdown table (docs/performance.md holds it: tests/test_docs.py)."""
    names = list(times)
    lines = ["| op | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    for key, label in OPS.items():
        lines.append(f"| {label} | " + " | ".join(f"{times[n][key]:.2f} ms" for n in names) + " |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--commit", default=None, help="also time this commit's kernels (a git worktree)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--cpu", type=int, default=0,
                    help="pin each child to this CPU (default 0), -1 for none")
    ap.add_argument("--json", default=None, help="also write the times to this JSON file")
    args = ap.parse_args(argv)
    if args.rounds < 1:
        ap.error("--rounds must be >= 1")
    if args.cpu >= 0 and not hasattr(os, "sched_setaffinity"):
        ap.error("--cpu needs os.sched_setaffinity (Linux); pass --cpu -1")
    if args.cpu >= 0 and args.cpu not in os.sched_getaffinity(0):
        ap.error(f"--cpu {args.cpu}: not one of this process's CPUs {sorted(os.sched_getaffinity(0))}")
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    from worktree import checkout, short_rev  # benchmarks/worktree.py, beside this script

    with contextlib.ExitStack() as stack:
        variants = {}
        if args.commit:
            try:
                args.commit = short_rev(here, args.commit)
            except ValueError as e:
                ap.error(str(e))
            variants[f"{args.commit}, fused"] = (stack.enter_context(checkout(here, args.commit)), True)
        variants["this checkout, fused"] = (here, True)
        variants["this checkout, PyTorch path"] = (here, False)
        best: dict = {}
        per_round: dict = {name: [] for name in variants}
        for r in range(args.rounds):
            for name, (root, fused) in variants.items():
                t = run(root, fused, args.cpu)
                per_round[name].append(t)
                best[name] = {k: min(v, best.get(name, {}).get(k, v)) for k, v in t.items()}
                print(f"  round {r + 1}: {name}: decoder step {t['decoder_step']:.1f} ms", file=sys.stderr)
    import torch

    from vidar_world.precision import cpu_info

    pin = f"pinned to CPU {args.cpu}" if args.cpu >= 0 else "not pinned"
    head = (f"fused CPU kernels per op, {args.rounds} alternating rounds, best mean CPU ms per call, one thread {pin}; "
            f"CPU {cpu_info()[0]}, torch {torch.__version__}")
    print(head + "\n\n" + "\n".join(table(best)))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"setup": head, "commit": args.commit, "rounds": args.rounds, "times": best,
                       "per_round": per_round}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

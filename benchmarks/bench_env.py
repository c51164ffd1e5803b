"""Env steps per second: ViDAR-Imagine-v0 (batched, N = 1, 8, 64) vs SynthTown-v0 (true world), as a table.

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_env.py [--sizes 1 8 64] [--model shipped|cpu|tiny]
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_env.py --sizes 1 8 32 --baseline   # fused vs plain PyTorch
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_env.py --sizes 1 8 32 --cpu 0      # pinned to one core
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_env.py --sizes 1 8 32 --repeats 5  # the fastest of 5 blocks a row

`--baseline` adds, for every N, a row with the project's fused CPU kernels switched off
(`VIDAR_FUSED=0`: `grid_sample` attention, sparse-matrix latent rendering and read-out),
timed in the same process right after the fused row.

Model: the shipped checkpoint when it exists (`--model shipped`, the default),
else a randomly initialised preset (same cost: timing does not depend on the
weights). Rig: the default `WorldConfig` LiDAR (32 x 512 = 16,384 rays) unless
`--beams/--azimuths`. Each row steps a vector env `--steps` times after a warm-up
step, with no resets inside the timed loop (horizon and termination off), and
reports env steps/s (N x vector steps / s), ms per vector step, the share of
step time spent inside the model (decoder step + occupancy head + ray read-out,
the latter through the env's `RigReadout`) and outside it (action checks, pose bookkeeping, footprint collision, rewards,
observation dicts, BEV, torch <-> numpy), and the reset (history encode) cost.
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch


def timed_model(model, clock: dict):
    """Count the seconds spent inside the model's per-step calls (instance-level wrappers, installed once)."""
    object.__setattr__(model, "_bench_clock", clock)
    for name in ("step", "occupancy", "read_out"):
        fn = getattr(model, name)

        def wrap(*a, _fn=fn, _name=name, **k):
            t = time.perf_counter()
            out = _fn(*a, **k)
            dt = time.perf_counter() - t
            clock["model"] += dt
            clock[_name] = clock.get(_name, 0.0) + dt
            return out

        object.__setattr__(model, name, wrap)
    return model


def bench_vector(env_id, n, steps, seed=0, repeats=1, **kwargs):
    """Time `repeats` blocks of `steps` vector steps after a warm-up step; the row is the fastest block's
    (its time and its shares), with every block's ms per vector step in `block_ms`."""
    import gymnasium as gym

    from vidar_world.envs.rewards import never_terminate

    venv = gym.make_vec(env_id, num_envs=n, horizon=10**6, termination_fn=never_terminate, **kwargs)
    model = venv.unwrapped.model
    clock = getattr(model, "_bench_clock", {"model": 0.0})
    sim = venv.unwrapped.core.sim
    if model is not None and hasattr(sim, "readout"):
        # the env reads its rig's rays with envs.readout.model_readout instead of model.read_out: count it as model work
        ro = sim.readout

        def timed_readout(logits, steps=1, _ro=ro):
            t = time.perf_counter()
            out = _ro(logits, steps)
            dt = time.perf_counter() - t
            clock["model"] += dt
            clock["read_out"] = clock.get("read_out", 0.0) + dt
            return out

        sim.readout = timed_readout
    t = time.perf_counter()
    venv.reset(seed=seed)
    t_reset = time.perf_counter() - t
    rng = np.random.default_rng(seed)
    venv.step(rng.uniform(-0.3, 0.3, (n, 3)).astype(np.float32))  # warm-up
    blocks = []
    for _ in range(max(1, repeats)):
        for key in list(clock):
            clock[key] = 0.0
        t = time.perf_counter()
        for _ in range(steps):
            venv.step(rng.uniform(-0.3, 0.3, (n, 3)).astype(np.float32))
        blocks.append((time.perf_counter() - t, dict(clock)))
    venv.close()
    dt, c = min(blocks, key=lambda b: b[0])
    share_model = c["model"] / dt if model is not None else 0.0
    return {"steps_per_s": n * steps / dt, "ms_per_vec_step": 1000 * dt / steps, "model_share": share_model,
            "decoder_share": c.get("step", 0.0) / dt, "readout_share": c.get("read_out", 0.0) / dt,
            "reset_ms_per_env": 1000 * t_reset / n, "block_ms": [round(1000 * b / steps, 2) for b, _ in blocks]}


def load_bench_model(value: str, device: str):
    """`(label, model, named)` for a `--model` value, timed (`timed_model`), in eval mode. `LABEL=VALUE` names
    the model's rows (`named` is then True); a value that is an existing file is a path even if it holds "="."""
    import vidar_world
    from vidar_world.model import ViDAR, preset

    named = "=" in value and not Path(value).is_file()
    label, name = value.split("=", 1) if named else (value, value)
    if name == "shipped":
        from vidar_world.checkpoints import DEFAULT_CHECKPOINT

        if DEFAULT_CHECKPOINT.is_file():
            model = vidar_world.load_pretrained(device=device)
        else:
            model, default = ViDAR(preset("cpu")), "cpu preset, random weights (no shipped checkpoint yet)"
            label = label if named else default
    elif name in ("cpu", "tiny", "gpu"):
        torch.manual_seed(0)
        model = ViDAR(preset(name))
        label = label if named else f"{name} preset, random weights"
    else:
        from vidar_world.checkpoints import load_model

        model = load_model(name)
    return label, timed_model(model.to(device).eval(), {"model": 0.0}), named


def table(rows) -> list[str]:
    """The Markdown table of `rows` [(env name, N, bench_vector result)] (docs/performance.md holds it,
    generated from the `--json` file: tests/test_docs.py)."""
    out = ["| env | N | env steps/s | ms / vector step | inside model (decoder + read-out) | outside model | reset ms / env |",
           "|---|---:|---:|---:|---:|---:|---:|"]
    for name, n, r in rows:
        im = "Imagine" in name
        inside = (f"{100 * r['model_share']:.0f} % ({100 * r['decoder_share']:.0f} + {100 * r['readout_share']:.0f})"
                  if im else "-")
        outside = f"{100 * (1 - r['model_share']):.1f} %" if im else "-"
        out.append(f"| {name} | {n} | {r['steps_per_s']:.1f} | {r['ms_per_vec_step']:.1f} | {inside} | {outside} | "
                   f"{r['reset_ms_per_env']:.0f} |")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1, 8, 64])
    p.add_argument("--steps", type=int, default=None, help="timed vector steps per size (default: 16 / 6 / 3 for N=1 / 8 / 64)")
    p.add_argument("--truth-steps", type=int, default=16)
    p.add_argument("--repeats", type=int, default=1,
                   help="timed blocks per row, the fastest reported (this VM's timings jump between blocks and processes)")
    p.add_argument("--model", nargs="+", default=["shipped"],
                   help="shipped | cpu | tiny | gpu (a random preset) | a checkpoint path; several are timed in turn in "
                        "one run, on the first one's rig (all must share the camera size), one row each; LABEL=VALUE names the rows")
    p.add_argument("--beams", type=int, default=None)
    p.add_argument("--azimuths", type=int, default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--baseline", action="store_true", help="also time each N with the fused kernels off (VIDAR_FUSED=0)")
    p.add_argument("--cpu", type=int, default=None,
                   help="pin the process to this CPU (Linux), -1 or left out for none (docs/performance.md: "
                        "timings on a small VM are noisy either way)")
    p.add_argument("--json", default=None, help="also write the rows to this JSON file (docs/results/bench_env.json)")
    args = p.parse_args(argv)
    if args.cpu is not None and args.cpu >= 0:  # before any torch work starts threads (torch is imported above)
        if not hasattr(os, "sched_setaffinity"):
            p.error("--cpu needs os.sched_setaffinity (Linux)")
        if args.cpu not in os.sched_getaffinity(0):
            p.error(f"--cpu {args.cpu}: not one of this process's CPUs {sorted(os.sched_getaffinity(0))}")
        os.sched_setaffinity(0, {args.cpu})

    import vidar_world  # noqa: F401
    from vidar_world.envs.core import default_world_config

    models = [load_bench_model(name, args.device) for name in args.model]
    label = "; ".join(lab for lab, _, _ in models)
    model = models[0][1]
    sizes = {m.config.image_size for _, m, _ in models}
    if len(sizes) > 1:
        p.error(f"--model: the models take different camera sizes {sorted(sizes)}; time them in separate runs")
    lidar = {k: v for k, v in (("beams", args.beams), ("azimuths", args.azimuths)) if v is not None}
    wc = default_world_config(model.config.image_size, lidar)
    rays = wc.lidar.beams * wc.lidar.azimuths
    from vidar_world.precision import cpu_description

    setup = (f"model = {label}; grid {model.config.grid.bev_size}^2 x {model.config.grid.z_bins}, "
             f"{rays} rays ({wc.lidar.beams} x {wc.lidar.azimuths}); torch threads {torch.get_num_threads()}, "
             f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, device {args.device}; CPU {cpu_description()}"
             + (f", pinned to CPU {args.cpu}" if args.cpu is not None and args.cpu >= 0 else "")
             + (f"; the fastest of {args.repeats} timed blocks per row" if args.repeats > 1 else ""))
    print(f"# bench_env: {setup}")
    rows = []
    for n in args.sizes:
        steps = args.steps or (16 if n == 1 else 6 if n <= 8 else 3)
        for lab, m, named in models:
            name = "ViDAR-Imagine-v0" + (f" ({lab})" if len(models) > 1 or named else "")
            r = bench_vector("ViDAR-Imagine-v0", n, steps, repeats=args.repeats, model=m, world_config=wc)
            rows.append((name, n, r))
            print(f"  {name} N={n}: {r['steps_per_s']:.1f} steps/s", file=sys.stderr)
        if args.baseline:
            before = os.environ.get("VIDAR_FUSED")
            os.environ["VIDAR_FUSED"] = "0"  # read at every call by vidar_world.model.fused.kernel()
            try:
                r = bench_vector("ViDAR-Imagine-v0", n, steps, repeats=args.repeats, model=model, world_config=wc)
            finally:
                os.environ.pop("VIDAR_FUSED") if before is None else os.environ.__setitem__("VIDAR_FUSED", before)
            which = f" ({models[0][0]})" if len(models) > 1 or models[0][2] else ""
            rows.append((f"ViDAR-Imagine-v0{which}, plain PyTorch (VIDAR_FUSED=0)", n, r))
    for n in (1, 8):
        if n in args.sizes:
            r = bench_vector("SynthTown-v0", n, max(4, args.truth_steps // n), repeats=args.repeats, world_config=wc)
            rows.append(("SynthTown-v0 (ray casts)", n, r))
    print()
    print("\n".join(table(rows)))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"setup": setup, "command": "bench_env.py " + shlex.join(argv or sys.argv[1:]),
                                               "rows": [[name, n, r] for name, n, r in rows]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

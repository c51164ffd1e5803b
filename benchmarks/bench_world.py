"""SynthTown generation speed on this machine: frames/s per sensor, clips/s, cached clip size.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_world.py --clips 16 --towns 2 --json docs/results/bench_world.json
    .venv/bin/python benchmarks/bench_world.py --small --clips 2       # tiny sensors, a smoke test

Prints one Markdown table (docs/world.md holds the one of the `--json` file). Times are wall-clock medians (per call) over the clips drawn,
single process; the town build (mesh + embree scene + car scripts) is reported
separately since a dataset reuses each town for `clips_per_town` clips.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vidar_world.config_utils import from_dict
from vidar_world.precision import cpu_description
from vidar_world.data.cache import ClipCache, load_clip
from vidar_world.world.config import WorldConfig
from vidar_world.world.synthtown import SynthTown


CPU: list[float] = []  # process CPU seconds of every timed call, in call order


def timed(fn):
    """Run `fn` -> (result, wall seconds); the CPU seconds go to `CPU` (robust to other jobs on the machine)."""
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    CPU.append(time.process_time() - c)
    return out, time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=int, default=16, help="clips per town")
    ap.add_argument("--towns", type=int, default=1)
    ap.add_argument("--small", action="store_true", help="tiny sensors (smoke test)")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file (docs/results/bench_world.json)")
    args = ap.parse_args(argv)
    cfg = WorldConfig() if not args.small else from_dict(WorldConfig, {"camera": {"height": 16, "width": 28}, "lidar": {"azimuths": 64}})
    H, F = cfg.num_history, cfg.num_future
    t_build, t_cam, t_lidar, t_traj, t_clip, t_save, t_load, sizes = [], [], [], [], [], [], [], []
    cpu = {k: [] for k in ("build", "cam", "lidar", "traj", "clip", "save", "load")}
    with tempfile.TemporaryDirectory() as tmp:
        cache = ClipCache(tmp, cfg)
        for s in range(args.towns):
            world, dt = timed(lambda: SynthTown(1000 + s, cfg))
            t_build.append(dt)
            cpu["build"].append(CPU[-1])
            for i in range(args.clips):
                (poses, acts, t0), dt = timed(lambda: world.ego_trajectory(i, H + F))
                t_traj.append(dt)
                cpu["traj"].append(CPU[-1])
                t_cam.append(timed(lambda: world.render_cameras(poses[H - 1], t0 + (H - 1) * 0.5))[1])
                cpu["cam"].append(CPU[-1])
                t_lidar.append(timed(lambda: world.render_lidar(poses[-1], t0 + (H + F - 1) * 0.5))[1])
                cpu["lidar"].append(CPU[-1])
                clip, dt = timed(lambda: world.clip(i))
                t_clip.append(dt)
                cpu["clip"].append(CPU[-1])
                p = cache.path(1000 + s, i)
                t_save.append(timed(lambda: cache.get(1000 + s, i, lambda: clip))[1])
                cpu["save"].append(CPU[-1])
                t_load.append(timed(lambda: load_clip(p, cache.stamp(1000 + s, i)))[1])
                cpu["load"].append(CPU[-1])
                sizes.append(Path(p).stat().st_size)
    med = lambda x: float(np.median(x))
    cam, lid = cfg.camera, cfg.lidar
    per_town = med(t_build) / max(cfg.clips_per_town, 1)
    # (what, wall ms, cpu ms or None, rate per wall second or None, rate unit)
    rows = [
        ("town build (mesh, embree, cars)", med(t_build), med(cpu["build"]), "towns/s"),
        (f"camera frame (6 x {cam.height}x{cam.width})", med(t_cam), med(cpu["cam"]), "frames/s"),
        (f"lidar frame ({lid.beams} x {lid.azimuths} rays)", med(t_lidar), med(cpu["lidar"]), "frames/s"),
        ("ego trajectory (policy + kinematics)", med(t_traj), med(cpu["traj"]), "traj/s"),
        (f"full clip ({H} camera frames, {H + F} LiDAR frames)", med(t_clip), med(cpu["clip"]), "clips/s"),
        (f"clip incl. 1/{cfg.clips_per_town} of a town build", med(t_clip) + per_town, None, "clips/s"),
        ("cache write (npz compressed)", med(t_save), med(cpu["save"]), None),
        ("cache read + validate", med(t_load), med(cpu["load"]), "clips/s"),
    ]
    rows = [{"what": w, "wall_ms": 1e3 * t, "cpu_ms": None if c is None else 1e3 * c, "unit": u} for w, t, c, u in rows]
    setup = {"cpu": cpu_description(), "logical_cpus": os.cpu_count(), "load_average": os.getloadavg()[0],
             "towns": args.towns, "clips_per_town": args.clips, "clip_mb": med(sizes) / 1e6}
    print("\n".join(table(rows, setup)))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"setup": setup, "command": "bench_world.py " + " ".join(argv or sys.argv[1:]),
                                               "rows": rows}, indent=1))
    return 0


def table(rows: list[dict], setup: dict) -> list[str]:
    """The Markdown table of `rows` (as `--json` stores them); docs/world.md holds this table (tests/test_docs.py)."""
    out = [f"SynthTown benchmark: {setup['towns']} town(s) x {setup['clips_per_town']} clips, {setup['cpu']}, "
           f"{setup['logical_cpus']} logical CPUs, load average {setup['load_average']:.1f} "
           "(wall times grow with other jobs; CPU times much less)", "",
           "| what | wall / call | CPU / call | rate (wall) |", "|---|---:|---:|---:|"]
    for r in rows:
        cpu = "" if r["cpu_ms"] is None else f"{r['cpu_ms']:.1f} ms"
        rate = "" if r["unit"] is None else f"{1e3 / r['wall_ms']:.1f} {r['unit']}"
        out.append(f"| {r['what']} | {r['wall_ms']:.1f} ms | {cpu} | {rate} |")
    out.append(f"| cached clip on disk | {setup['clip_mb']:.2f} MB | | |")
    return out


if __name__ == "__main__":
    raise SystemExit(main())

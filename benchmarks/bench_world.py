"""SynthTown generation speed on this machine: frames/s per sensor, clips/s, cached clip size.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_world.py            # default config
    .venv/bin/python benchmarks/bench_world.py --clips 32 --towns 2

Prints one table. Times are wall-clock medians (per call) over the clips drawn,
single process; the town build (mesh + embree scene + car scripts) is reported
separately since a dataset reuses each town for `clips_per_town` clips.
"""
from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from vidar_world.config_utils import from_dict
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
    n_clip_rays = H * 6 * cam.height * cam.width + (H + F) * lid.beams * lid.azimuths
    per_town = med(t_build) / max(cfg.clips_per_town, 1)
    ms = lambda k: f"{med(cpu[k]) * 1e3:8.1f} ms"
    rows = [
        ("town build (mesh, embree, cars)", f"{med(t_build) * 1e3:8.1f} ms", ms("build"), f"{1 / med(t_build):8.2f} towns/s"),
        (f"camera frame (6 x {cam.height}x{cam.width})", f"{med(t_cam) * 1e3:8.1f} ms", ms("cam"), f"{1 / med(t_cam):8.1f} frames/s"),
        (f"lidar frame ({lid.beams} x {lid.azimuths} rays)", f"{med(t_lidar) * 1e3:8.1f} ms", ms("lidar"), f"{1 / med(t_lidar):8.1f} frames/s"),
        ("ego trajectory (policy + kinematics)", f"{med(t_traj) * 1e3:8.1f} ms", ms("traj"), f"{1 / med(t_traj):8.1f} traj/s"),
        (f"full clip (H={H} cams, {H + F} lidar)", f"{med(t_clip) * 1e3:8.1f} ms", ms("clip"), f"{1 / med(t_clip):8.2f} clips/s"),
        (f"clip incl. town build / {cfg.clips_per_town}", f"{(med(t_clip) + per_town) * 1e3:8.1f} ms", "",
         f"{1 / (med(t_clip) + per_town):8.2f} clips/s"),
        ("cache write (npz compressed)", f"{med(t_save) * 1e3:8.1f} ms", ms("save"), ""),
        ("cache read + validate", f"{med(t_load) * 1e3:8.1f} ms", ms("load"), f"{1 / med(t_load):8.1f} clips/s"),
        ("cached clip size on disk", f"{med(sizes) / 1e6:8.2f} MB", "", f"{n_clip_rays} rays/clip"),
    ]
    print(f"SynthTown benchmark: {args.towns} town(s) x {args.clips} clips, {platform.processor() or platform.machine()}, "
          f"{__import__('os').cpu_count()} logical CPUs")
    w = max(len(r[0]) for r in rows)
    print(f"load average {__import__('os').getloadavg()[0]:.1f} (wall times grow with other jobs; CPU times much less)")
    print(f"{'what':<{w}}  {'wall/call':>11}  {'cpu/call':>11}  {'rate (wall)':>16}")
    for a, b, c, d in rows:
        print(f"{a:<{w}}  {b:>11}  {c:>11}  {d:>16}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

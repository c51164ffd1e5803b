"""`vidar-world world-demo`: render one SynthTown clip and write a PNG contact sheet.

The sheet shows the six camera images of the current frame (frame H-1) laid out
like nuScenes (front row FL / F / FR, back row BL / B / BR) and a BEV of that
frame's LiDAR with the logged future ego path, so a person can check what the
model will see.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from vidar_world.clip import CAMERA_NAMES, Clip
from vidar_world.geometry import transform_points

SHEET_ORDER = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")


def future_path_in_lidar(clip: Clip) -> np.ndarray:
    """Future ego positions `[F, 3]` (ground level) in the current frame's LiDAR coordinates."""
    H = clip.num_history
    now = clip.ego_poses[H - 1] @ clip.lidar_to_ego.astype(np.float64)
    xyz = clip.ego_poses[H:, :3, 3]
    return transform_points(np.linalg.inv(now), xyz) if len(xyz) else np.zeros((0, 3))


def contact_sheet(clip: Clip, path: str | Path, title: str = "") -> Path:
    """Write the contact sheet of `clip` to `path` (PNG); returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vidar_world.viz.bev import plot_bev

    H = clip.num_history
    fig = plt.figure(figsize=(15, 5.6))
    gs = fig.add_gridspec(2, 5, width_ratios=[1, 1, 1, 0.05, 1.25])
    for k, name in enumerate(SHEET_ORDER):
        ax = fig.add_subplot(gs[k // 3, k % 3])
        ax.imshow(clip.images[H - 1, CAMERA_NAMES.index(name)], interpolation="nearest")
        ax.set_title(name, fontsize=9)
        ax.axis("off")
    ax = fig.add_subplot(gs[:, 4])
    pts = clip.history_points[H - 1][clip.history_valid[H - 1]]
    plot_bev(ax, pts, color_by="height", title=f"LiDAR frame {H - 1} (now), {len(pts)} returns; future ego path")
    fut = future_path_in_lidar(clip)
    if len(fut):
        ax.plot(fut[:, 1], fut[:, 0], "o-", color="magenta", ms=3, lw=1.2)
    a = clip.actions
    fig.suptitle(title + f"  actions (dx, dy, dyaw) sum: {np.round(a.sum(0), 2).tolist()}", fontsize=10)
    return _save(fig, path, dpi=110)


def town_map(world, time: float = 0.0, resolution: float = 0.5, margin: float = 30.0):
    """Top-down orthographic render of the town at `time` -> (image [h, w, 3] uint8, extent (x0, x1, y0, y1)).

    Row 0 is the largest y (north up), column 0 the smallest x, as `imshow(..., extent=extent)` expects.
    """
    from vidar_world.world.sensors import RayScene, cast_nearest
    from vidar_world.world.shading import shade
    from vidar_world.world.town import CAR

    x0, x1, y0, y1 = world.town.extent
    xs = np.arange(x0 - margin, x1 + margin, resolution)
    ys = np.arange(y1 + margin, y0 - margin, -resolution)
    X, Y = np.meshgrid(xs, ys)
    o = np.stack([X.ravel(), Y.ravel(), np.full(X.size, 200.0)], 1)
    d = np.tile([0.0, 0.0, -1.0], (X.size, 1))
    v, f, c = world.cars.mesh(time)
    dist, which, prim, normal = cast_nearest([world.static_scene, RayScene(v, f)], o, d, 1000.0)
    st, dy = which == 0, which == 1
    mat = np.zeros(len(o), np.int64)
    base = np.zeros((len(o), 3), np.float32)
    mat[st], base[st] = world.town.face_material[prim[st]], world.town.face_color[prim[st]]
    mat[dy], base[dy] = CAR, c[prim[dy]]
    hit = np.isfinite(dist)
    pos = o + np.where(hit, dist, 0.0)[:, None] * d
    rgb = shade(world.town, d, np.where(hit, 1.0, np.inf), pos, normal, mat, base)  # no haze from above
    img = (rgb.reshape(X.shape + (3,)) * 255 + 0.5).astype(np.uint8)
    return img, (xs[0] - resolution / 2, xs[-1] + resolution / 2, ys[-1] - resolution / 2, ys[0] + resolution / 2)


def map_sheet(world, clips: list, path: str | Path) -> Path:
    """Town map with the ego path of each clip (history solid, future dashed), written to `path`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img, ext = town_map(world, float(clips[0].meta["start_time"]) if clips else 0.0)
    fig, ax = plt.subplots(figsize=(9, 9))
    ax.imshow(img, extent=ext, interpolation="nearest")
    for c in clips:
        xy = c.ego_poses[:, :2, 3]
        H = c.num_history
        ax.plot(xy[:H, 0], xy[:H, 1], "-", color="red", lw=2)
        ax.plot(xy[H - 1 :, 0], xy[H - 1 :, 1], "--", color="magenta", lw=2)
        ax.annotate(str(c.meta["index"]), xy[0], color="white", fontsize=8, weight="bold")
    ax.set_xlabel("world x [m]")
    ax.set_ylabel("world y [m]")
    ax.set_title(f"SynthTown seed {world.seed}: town at t = {clips[0].meta['start_time'] if clips else 0:.1f} s, ego paths of the clips")
    return _save(fig, path, dpi=100)



def _save(fig, path, dpi: int) -> Path:
    """Write `fig` to `path` (creating its folder) and free it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def add_arguments(parser) -> None:
    parser.add_argument("--seed", type=int, default=0, help="town seed")
    parser.add_argument("--index", type=int, default=0, help="clip index within the town")
    parser.add_argument("--num-clips", type=int, default=1, help="write sheets for clips index .. index+N-1")
    parser.add_argument("--out", default="out/world-demo", help="output folder")
    parser.add_argument("--config", default=None, help="JSON file or inline JSON of WorldConfig overrides")
    parser.add_argument("--map", action="store_true", help="also write a top-down town map with the clips' ego paths")


def run(args) -> int:
    from vidar_world.world.config import load_world_config
    from vidar_world.world.synthtown import SynthTown

    if args.num_clips < 1:
        raise ValueError(f"--num-clips must be >= 1, got {args.num_clips}")
    cfg = load_world_config(args.config)
    t = time.perf_counter()
    world = SynthTown(args.seed, cfg)
    t_build = time.perf_counter() - t
    clips = []
    for i in range(args.index, args.index + args.num_clips):
        t = time.perf_counter()
        clip = world.clip(i)
        dt = time.perf_counter() - t
        clips.append(clip)
        p = contact_sheet(clip, Path(args.out) / f"synthtown_seed{args.seed}_clip{i}.png",
                          title=f"SynthTown seed {args.seed} clip {i} (t0 = {clip.meta['start_time']:.1f} s)")
        print(f"wrote {p}  (town built in {t_build:.2f} s, clip rendered in {dt:.2f} s)")
    if args.map:
        print(f"wrote {map_sheet(world, clips, Path(args.out) / f'synthtown_seed{args.seed}_map.png')}")
    return 0

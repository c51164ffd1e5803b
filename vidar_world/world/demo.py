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
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def add_arguments(parser) -> None:
    parser.add_argument("--seed", type=int, default=0, help="town seed")
    parser.add_argument("--index", type=int, default=0, help="clip index within the town")
    parser.add_argument("--num-clips", type=int, default=1, help="write sheets for clips index .. index+N-1")
    parser.add_argument("--out", default="out/world-demo", help="output folder")
    parser.add_argument("--config", default=None, help="JSON file or inline JSON of WorldConfig overrides")


def run(args) -> int:
    from vidar_world.data.cache import load_world_config
    from vidar_world.world.synthtown import SynthTown

    if args.num_clips < 1:
        raise ValueError(f"--num-clips must be >= 1, got {args.num_clips}")
    cfg = load_world_config(args.config)
    t = time.perf_counter()
    world = SynthTown(args.seed, cfg)
    t_build = time.perf_counter() - t
    for i in range(args.index, args.index + args.num_clips):
        t = time.perf_counter()
        clip = world.clip(i)
        dt = time.perf_counter() - t
        p = contact_sheet(clip, Path(args.out) / f"synthtown_seed{args.seed}_clip{i}.png",
                          title=f"SynthTown seed {args.seed} clip {i} (t0 = {clip.meta['start_time']:.1f} s)")
        print(f"wrote {p}  (town built in {t_build:.2f} s, clip rendered in {dt:.2f} s)")
    return 0

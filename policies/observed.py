"""What the ego's own LiDAR saw standing still, carried into every planned step.

The imagined map misses thin obstacles (poles and trunks: a 0.3 m pole in a 1.6 m cell) and
fades what it does see (docs/fidelity.md). The ego does not plan blind, though: it has the
sweeps it measured itself. `ObservedStatic` keeps the last few true sweeps (the clip's
history at reset, then one per driven step), finds the returns in the obstacle band that
stood still over them, and bins those world-fixed points into each planned step's LiDAR frame.
A planner takes the union with the model's map: the model says where things will be, the
sweeps say where something stood and will still stand.

"Stood still": a return of the newest sweep counts when every older kept sweep has a return
within `radius` m of it in the world plane. Over 3 sweeps (1 s) a car at SynthTown's slowest
speeds (about 3 m/s) has moved on by more than its own length from where its side was first
seen, so moving traffic drops out; what stays is buildings, poles, trunks and parked cars,
and, where they were in view, their points only (a single sweep says nothing behind a surface).

Shapes: a sweep is `points [N, 3]` (own LiDAR frame), `valid [N]`; `maps(actions [K, T, 3])`
-> `[K, T, H, W]` float in {0, 1}, each step's LiDAR frame, the cost's convention (costs.py);
`hits(actions)` -> bool `[K, T]`: a standing-still return inside the ego box during step t, tested on
the points themselves (no 1.6 m cells: a pole beside the path is not a hit).
"""
from __future__ import annotations

import numpy as np
import torch

from vidar_world.geometry import KEYFRAME_DT, OBSTACLE_BAND, ForecastGrid

from .costs import Footprint
from .rollouts import chain_poses, substep_poses


class ObservedStatic:
    """The last `frames` true sweeps and the obstacle points among them that stood still.

    `radius`: metres in the world plane within which an older sweep must have a return for a
    newest-sweep return to count as standing still. `obstacle_z`: ego-frame heights of the
    returns kept (the cost's obstacle band).
    """

    def __init__(self, grid: ForecastGrid, lidar_to_ego, frames: int = 3, radius: float = 0.5,
                 obstacle_z: tuple[float, float] = OBSTACLE_BAND):
        if int(frames) < 2:
            raise ValueError(f"ObservedStatic: frames must be >= 2 (standing still needs two sweeps), got {frames}")
        if not radius > 0:
            raise ValueError(f"ObservedStatic: radius must be > 0 m, got {radius}")
        self.grid, self.frames, self.radius = grid, int(frames), float(radius)
        self.lidar_to_ego = np.asarray(lidar_to_ego, dtype=np.float64)
        if self.lidar_to_ego.shape != (4, 4):
            raise ValueError(f"ObservedStatic: lidar_to_ego must be [4, 4], got {self.lidar_to_ego.shape}")
        self.obstacle_z = tuple(float(z) for z in obstacle_z)
        self.sweeps: list[tuple[np.ndarray, float]] = []  # (world xy of obstacle-band returns [n, 2], time)
        self.pose: np.ndarray | None = None  # world-from-ego of the newest sweep

    @classmethod
    def of_clip(cls, clip, grid: ForecastGrid, frames: int | None = None, **kw) -> "ObservedStatic":
        """The history sweeps of a `Clip` added in order, at their world times (`clip.now` and the frames before);
        `frames` default: up to the clip's last 3 (a 1-frame history sees nothing standing still)."""
        H = clip.num_history
        seen = cls(grid, clip.lidar_to_ego, frames=max(2, min(H, 3)) if frames is None else frames, **kw)
        for k in range(H):
            seen.add(clip.history_points[k], clip.history_valid[k], clip.ego_poses[k], clip.now - KEYFRAME_DT * (H - 1 - k))
        return seen

    def add_env_frame(self, env) -> None:
        """Add a `SynthTown-v0` env's current sweep (its own ray cast at the ego's pose and time) if it is new."""
        u = env.unwrapped
        pose, t = np.asarray(u.ego_pose, dtype=np.float64), float(u.core.times[0])
        if not self.sweeps or abs(self.sweeps[-1][1] - t) > 1e-6:
            self.add(*u.world.render_lidar(pose, t), pose, t)

    def add(self, points: np.ndarray, valid: np.ndarray, ego_pose: np.ndarray, time: float) -> None:
        """Add a sweep (`points [N, 3]` in its own LiDAR frame, `valid [N]`) taken at `ego_pose` (world-from-ego
        `[4, 4]`) and `time` (s); a sweep of a time already held replaces nothing (the env's frame seen twice)."""
        points, valid = np.asarray(points, dtype=np.float64), np.asarray(valid, dtype=bool)
        if points.ndim != 2 or points.shape[1] != 3 or valid.shape != points.shape[:1]:
            raise ValueError(f"ObservedStatic.add: expected points [N, 3] and valid [N], got {points.shape}, {valid.shape}")
        if self.sweeps and abs(self.sweeps[-1][1] - float(time)) < 1e-6:
            return
        ego = points @ self.lidar_to_ego[:3, :3].T + self.lidar_to_ego[:3, 3]
        keep = valid & np.isfinite(ego).all(1) & (ego[:, 2] >= self.obstacle_z[0]) & (ego[:, 2] <= self.obstacle_z[1])
        pose = np.asarray(ego_pose, dtype=np.float64)
        world = ego[keep] @ pose[:3, :3].T + pose[:3, 3]
        self.sweeps = (self.sweeps + [(world[:, :2], float(time))])[-self.frames:]
        self.pose = pose

    def static_points(self) -> np.ndarray:
        """World xy `[n, 2]` of the newest sweep's obstacle returns that every older kept sweep also saw within
        `radius`; with a single sweep held, none (nothing has been seen standing still yet)."""
        if len(self.sweeps) < 2:
            return np.zeros((0, 2))
        now = torch.from_numpy(self.sweeps[-1][0])
        keep = torch.ones(len(now), dtype=torch.bool)
        for older, _ in self.sweeps[:-1]:
            if len(older) == 0 or not keep.any():
                return np.zeros((0, 2))
            d = torch.cdist(now[keep], torch.from_numpy(older)).amin(1)
            keep[keep.clone()] = d <= self.radius
        return now[keep].numpy()

    def maps(self, actions) -> torch.Tensor:
        """`actions [K, T, 3]` (ego-motion from the newest sweep's pose) -> `[K, T, H, W]` {0, 1}: cells of each
        step's LiDAR frame holding a standing-still return."""
        a = np.asarray(torch.as_tensor(actions).detach().cpu(), dtype=np.float64)
        if a.ndim != 3 or a.shape[-1] != 3:
            raise ValueError(f"ObservedStatic.maps: actions must be [K, T, 3], got {a.shape}")
        if self.pose is None:
            raise RuntimeError("ObservedStatic.maps: no sweep added yet (call add() first)")
        K, T, _ = a.shape
        C, g = self.grid.bev_size, self.grid
        out = torch.zeros(K * T * C * C)
        pts = self.static_points()
        if len(pts) == 0:
            return out.view(K, T, C, C)
        # world -> each step's LiDAR frame: inv(pose_now @ P_kt @ L); only the planar part matters here
        lidar_world = np.asarray(self.pose) @ chain_poses(np.eye(4), a).reshape(K * T, 4, 4) @ self.lidar_to_ego
        R, t = lidar_world[:, :2, :2], lidar_world[:, :2, 3]  # [KT, 2, 2], [KT, 2]
        local = np.einsum("kji,knj->kni", R, pts[None] - t[:, None])  # R^T (p - t): [KT, n, 2]
        idx = np.floor((local + g.xy_range) / g.cell_xy).astype(np.int64)
        inside = ((idx >= 0) & (idx < C)).all(-1)
        flat = np.arange(K * T)[:, None] * C * C + idx[..., 0] * C + idx[..., 1]
        out[torch.from_numpy(np.unique(flat[inside]))] = 1.0
        return out.view(K, T, C, C)

    def hits(self, actions, footprint: Footprint | None = None, substeps: int = 4, start_pose=None) -> torch.Tensor:
        """`actions [K, T, 3]` -> bool `[K, T]`: some standing-still return lies inside the ego box (`footprint`)
        at one of `substeps` poses along step t (the end pose and the fractions before it). The actions start
        at `start_pose` (world-from-ego `[4, 4]`; default the newest sweep's pose)."""
        a = np.asarray(torch.as_tensor(actions).detach().cpu(), dtype=np.float64)
        if a.ndim != 3 or a.shape[-1] != 3:
            raise ValueError(f"ObservedStatic.hits: actions must be [K, T, 3], got {a.shape}")
        if self.pose is None:
            raise RuntimeError("ObservedStatic.hits: no sweep added yet (call add() first)")
        f = footprint or Footprint()
        K, T, _ = a.shape
        out = np.zeros((K, T), bool)
        pts = self.static_points()
        if len(pts) == 0:
            return torch.from_numpy(out)
        start = self.pose if start_pose is None else np.asarray(start_pose, dtype=np.float64)
        ends = chain_poses(start, a)
        for k in range(K):
            for t in range(T):
                prev = ends[k, t - 1] if t else start
                for q in substep_poses(prev, a[k, t], substeps):
                    local = (pts - q[:2, 3]) @ q[:2, :2]  # world -> ego frame: R^T (p - t)
                    if ((np.abs(local[:, 0] - f.center_x) <= f.length / 2) & (np.abs(local[:, 1]) <= f.width / 2)).any():
                        out[k, t] = True
                        break
        return torch.from_numpy(out)


__all__ = ["ObservedStatic"]

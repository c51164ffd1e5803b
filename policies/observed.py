"""What the ego's own LiDAR saw standing still, carried into every planned step.

The imagined map misses thin obstacles (poles and trunks: a 0.3 m pole in a 1.6 m cell) and
fades what it does see (docs/fidelity.md). The ego does not plan blind, though: it has the
sweeps it measured itself. `OwnSweeps` keeps the last few true sweeps (the clip's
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


class OwnSweeps:
    """The last `frames` true sweeps and the obstacle points among them that stood still.

    `radius`: metres in the world plane within which an older sweep must have a return for a
    newest-sweep return to count as standing still. `obstacle_z`: ego-frame heights of the
    returns kept (the cost's obstacle band).
    """

    def __init__(self, grid: ForecastGrid, lidar_to_ego, frames: int = 3, radius: float = 0.5,
                 obstacle_z: tuple[float, float] = OBSTACLE_BAND, moving: bool = False):
        if int(frames) < 2:
            raise ValueError(f"OwnSweeps: frames must be >= 2 (standing still needs two sweeps), got {frames}")
        if not radius > 0:
            raise ValueError(f"OwnSweeps: radius must be > 0 m, got {radius}")
        self.grid, self.frames, self.radius = grid, int(frames), float(radius)
        self.lidar_to_ego = np.asarray(lidar_to_ego, dtype=np.float64)
        if self.lidar_to_ego.shape != (4, 4):
            raise ValueError(f"OwnSweeps: lidar_to_ego must be [4, 4], got {self.lidar_to_ego.shape}")
        self.obstacle_z = tuple(float(z) for z in obstacle_z)
        self.moving = bool(moving)  # also carry the returns that moved on at their measured velocity
        self.sweeps: list[tuple[np.ndarray, float]] = []  # (world xy of obstacle-band returns [n, 2], time)
        self._found: dict = {}  # _masks() of these sweeps
        self.pose: np.ndarray | None = None  # world-from-ego of the newest sweep
        self.free: np.ndarray | None = None  # [H, W] bool: what the newest sweep saw empty (its LiDAR frame)

    @classmethod
    def of_clip(cls, clip, grid: ForecastGrid, frames: int | None = None, **kw) -> "OwnSweeps":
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
            raise ValueError(f"OwnSweeps.add: expected points [N, 3] and valid [N], got {points.shape}, {valid.shape}")
        if self.sweeps and abs(self.sweeps[-1][1] - float(time)) < 1e-6:
            return
        ego = points @ self.lidar_to_ego[:3, :3].T + self.lidar_to_ego[:3, 3]
        keep = valid & np.isfinite(ego).all(1) & (ego[:, 2] >= self.obstacle_z[0]) & (ego[:, 2] <= self.obstacle_z[1])
        pose = np.asarray(ego_pose, dtype=np.float64)
        world = ego[keep] @ pose[:3, :3].T + pose[:3, 3]
        self.sweeps = (self.sweeps + [(world[:, :2], float(time))])[-self.frames:]
        self.pose = pose
        self.free = self._seen_free(points[valid & np.isfinite(points).all(1)])
        self._found = {}  # new sweeps: _masks() again

    def static_points(self) -> np.ndarray:
        """World xy `[n, 2]` of the newest sweep's obstacle returns that every older kept sweep also saw within
        `radius`; with a single sweep held, none (nothing has been seen standing still yet)."""
        return self.sweeps[-1][0][self._masks()["static"]] if self.sweeps else np.zeros((0, 2))

    def _seen_free(self, returns: np.ndarray, samples: int = 64, margin: float = 0.5) -> np.ndarray:
        """Bool `[H, W]` in the sweep's LiDAR frame: cells a ray crossed inside the obstacle band, more than
        `margin` m before its return, and holding no obstacle-band return: seen empty at the sweep's time."""
        g, C = self.grid, self.grid.bev_size
        free = np.zeros((C, C), bool)
        if len(returns) == 0:
            return free
        dist = np.linalg.norm(returns, axis=1, keepdims=True)
        s = (np.arange(samples) + 0.5) / samples  # fractions of each ray
        along = returns[:, None, :] * s[None, :, None]  # [n, samples, 3]
        ego_z = along[..., 2] + self.lidar_to_ego[2, 3]
        ok = (s[None, :] * dist < dist - margin) & (ego_z >= self.obstacle_z[0]) & (ego_z <= self.obstacle_z[1])
        ij = np.floor((along[ok][:, :2] + g.xy_range) / g.cell_xy).astype(np.int64)
        ij = ij[((ij >= 0) & (ij < C)).all(1)]
        free[ij[:, 0], ij[:, 1]] = True
        hit_z = returns[:, 2] + self.lidar_to_ego[2, 3]
        hit = returns[(hit_z >= self.obstacle_z[0]) & (hit_z <= self.obstacle_z[1])]
        hj = np.floor((hit[:, :2] + g.xy_range) / g.cell_xy).astype(np.int64)
        hj = hj[((hj >= 0) & (hj < C)).all(1)]
        free[hj[:, 0], hj[:, 1]] = False
        return free

    def free_maps(self, actions) -> torch.Tensor:
        """`actions [K, T, 3]` -> `[K, T, H, W]` {0, 1}: cells of each step's LiDAR frame whose centre fell in a cell
        the newest sweep saw empty (`_seen_free`; nearest cell)."""
        a = np.asarray(torch.as_tensor(actions).detach().cpu(), dtype=np.float64)
        if a.ndim != 3 or a.shape[-1] != 3:
            raise ValueError(f"OwnSweeps.free_maps: actions must be [K, T, 3], got {a.shape}")
        if self.pose is None:
            raise RuntimeError("OwnSweeps.free_maps: no sweep added yet (call add() first)")
        K, T, _ = a.shape
        g, C = self.grid, self.grid.bev_size
        c = -g.xy_range + (np.arange(C) + 0.5) * g.cell_xy
        cells = np.stack(np.meshgrid(c, c, indexing="ij"), -1).reshape(-1, 2)  # [HW, 2] (x rows, y columns)
        L = self.lidar_to_ego
        rel = np.linalg.inv(L) @ chain_poses(np.eye(4), a).reshape(K * T, 4, 4) @ L  # step t's LiDAR -> newest's
        xy = np.einsum("kij,nj->kni", rel[:, :2, :2], cells) + rel[:, None, :2, 3]
        ij = np.floor((xy + g.xy_range) / g.cell_xy).astype(np.int64)
        inside = ((ij >= 0) & (ij < C)).all(-1)
        out = np.zeros(inside.shape, bool)
        out[inside] = self.free[ij[..., 0][inside], ij[..., 1][inside]]
        return torch.from_numpy(out.reshape(K, T, C, C).astype(np.float32))

    def moving_tracks(self) -> tuple[np.ndarray, np.ndarray]:
        """`(points [m, 2], velocity [m, 2])`, world xy and m/s: the newest sweep's returns on objects that moved.

        The newest sweep's returns that the sweep before it did not see within `radius` are grouped into clusters
        (returns within `LINK` m of each other, at least `MIN_POINTS`); so are the earlier sweep's returns that the
        newest did not see. A new cluster is matched to the nearest earlier one within `MAX_SPEED` m/s with 1/3-3x
        its returns, comparing the centroids of the whole objects they belong to (each grown along links shorter
        than `LINK` m in its sweep: a moving car's side overlaps itself between sweeps, so its new and vacated
        returns alone are its two ends, whose centroids differ by more than the car moved). The whole newest
        object then moves at that velocity. An unmatched cluster (a surface the ego has only now come to see) is
        not moving."""
        m = self._masks()
        new = self.sweeps[-1][0] if self.sweeps else np.zeros((0, 2))
        return new[m["moving"]], m["velocity"][m["moving"]]

    def points_at(self, ahead: float) -> np.ndarray:
        """World xy `[n, 2]` of what the sweeps show `ahead` s after the newest: the standing-still returns and,
        with `moving`, also the newly seen surfaces and the moving objects carried on at their velocity (whose
        returns then no longer count as standing still: a slow car's side overlaps itself)."""
        if not self.sweeps:
            return np.zeros((0, 2))
        m, new = self._masks(), self.sweeps[-1][0]
        if not self.moving:
            return new[m["static"]]
        stay = (m["static"] | m["fresh"]) & ~m["moving"]
        return np.concatenate([new[stay], new[m["moving"]] + m["velocity"][m["moving"]] * float(ahead)])

    def _masks(self) -> dict:
        """Per return of the newest sweep: `static`, `fresh` (unseen by the sweep before), `moving` (on a matched
        moving object) `[n]` bool and `velocity` `[n, 2]` m/s; computed once per set of sweeps."""
        if self._found:
            return self._found
        new = self.sweeps[-1][0] if self.sweeps else np.zeros((0, 2))
        n = len(new)
        m = {"static": np.zeros(n, bool), "fresh": np.zeros(n, bool), "moving": np.zeros(n, bool),
             "velocity": np.zeros((n, 2))}
        if len(self.sweeps) >= 2 and n:
            keep = np.ones(n, bool)
            for older, _ in self.sweeps[:-1]:
                keep &= _nearest(new, older) <= self.radius
            m["static"] = keep
            (old, t0), t1 = self.sweeps[-2], self.sweeps[-1][1]
            m["fresh"] = _nearest(new, old) > self.radius
            if self.moving and len(old):
                self._match_objects(new, old, max(t1 - t0, 1e-6), m)
        self._found = m
        return m

    def _match_objects(self, new: np.ndarray, old: np.ndarray, dt: float, m: dict) -> None:
        fresh = np.flatnonzero(m["fresh"])
        gone = np.flatnonzero(_nearest(old, new) > self.radius)
        before = [grown(old, gone[c]) for c in clusters(old[gone]) if len(c) >= MIN_POINTS]
        if not before:
            return
        centres = np.array([old[o].mean(0) for o in before])
        sizes = np.array([len(o) for o in before])
        for c in clusters(new[fresh]):
            if len(c) < MIN_POINTS:
                continue
            obj = grown(new, fresh[c])
            dist = np.linalg.norm(centres - new[obj].mean(0), axis=1)
            j = int(np.argmin(dist))
            if dist[j] <= MAX_SPEED * dt and 1 / 3 <= len(obj) / sizes[j] <= 3:
                m["moving"][obj] = True
                m["velocity"][obj] = (new[obj].mean(0) - centres[j]) / dt

    def maps(self, actions) -> torch.Tensor:
        """`actions [K, T, 3]` (ego-motion from the newest sweep's pose) -> `[K, T, H, W]` {0, 1}: cells of each
        step's LiDAR frame holding a standing-still return."""
        a = np.asarray(torch.as_tensor(actions).detach().cpu(), dtype=np.float64)
        if a.ndim != 3 or a.shape[-1] != 3:
            raise ValueError(f"OwnSweeps.maps: actions must be [K, T, 3], got {a.shape}")
        if self.pose is None:
            raise RuntimeError("OwnSweeps.maps: no sweep added yet (call add() first)")
        K, T, _ = a.shape
        C, g = self.grid.bev_size, self.grid
        out = torch.zeros(K, T, C * C)
        # world -> each step's LiDAR frame: inv(pose_now @ P_kt @ L); only the planar part matters here
        lidar_world = (np.asarray(self.pose) @ chain_poses(np.eye(4), a).reshape(K * T, 4, 4) @ self.lidar_to_ego).reshape(K, T, 4, 4)
        for t in range(T):
            pts = self.points_at(KEYFRAME_DT * (t + 1))
            if len(pts) == 0:
                continue
            R, tr = lidar_world[:, t, :2, :2], lidar_world[:, t, :2, 3]  # [K, 2, 2], [K, 2]
            local = np.einsum("kji,knj->kni", R, pts[None] - tr[:, None])  # R^T (p - t): [K, n, 2]
            idx = np.floor((local + g.xy_range) / g.cell_xy).astype(np.int64)
            inside = ((idx >= 0) & (idx < C)).all(-1)
            k = np.broadcast_to(np.arange(K)[:, None], inside.shape)
            out[torch.from_numpy(k[inside]), t, torch.from_numpy((idx[..., 0] * C + idx[..., 1])[inside])] = 1.0
        return out.view(K, T, C, C)

    def hits(self, actions, footprint: Footprint | None = None, substeps: int = 4, start_pose=None) -> torch.Tensor:
        """`actions [K, T, 3]` -> bool `[K, T]`: some standing-still return lies inside the ego box (`footprint`)
        at one of `substeps` poses along step t (the end pose and the fractions before it). The actions start
        at `start_pose` (world-from-ego `[4, 4]`; default the newest sweep's pose)."""
        a = np.asarray(torch.as_tensor(actions).detach().cpu(), dtype=np.float64)
        if a.ndim != 3 or a.shape[-1] != 3:
            raise ValueError(f"OwnSweeps.hits: actions must be [K, T, 3], got {a.shape}")
        if self.pose is None:
            raise RuntimeError("OwnSweeps.hits: no sweep added yet (call add() first)")
        f = footprint or Footprint()
        K, T, _ = a.shape
        out = np.zeros((K, T), bool)
        start = self.pose if start_pose is None else np.asarray(start_pose, dtype=np.float64)
        ends = chain_poses(start, a)
        at = {(t, s): self.points_at(KEYFRAME_DT * (t + (s + 1) / substeps)) for t in range(T) for s in range(substeps)}
        for k in range(K):
            for t in range(T):
                prev = ends[k, t - 1] if t else start
                for s, q in enumerate(substep_poses(prev, a[k, t], substeps)):
                    pts = at[t, s]
                    local = (pts - q[:2, 3]) @ q[:2, :2]  # world -> ego frame: R^T (p - t)
                    if ((np.abs(local[:, 0] - f.center_x) <= f.length / 2) & (np.abs(local[:, 1]) <= f.width / 2)).any():
                        out[k, t] = True
                        break
        return torch.from_numpy(out)


LINK, MIN_POINTS, MAX_SPEED = 1.0, 3, 15.0  # moving_tracks: cluster linkage (m), smallest cluster, top speed (m/s)


def _nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from each point of `a [n, 2]` to its nearest point of `b [m, 2]` (inf where `b` is empty)."""
    if len(b) == 0 or len(a) == 0:
        return np.full(len(a), np.inf)
    return torch.cdist(torch.from_numpy(a), torch.from_numpy(b)).amin(1).numpy()


def grown(xy: np.ndarray, seed: np.ndarray, link: float = LINK, reach: float = 6.0) -> np.ndarray:
    """Indices into `xy [n, 2]` of the object holding the points `seed` (indices): every point joined to them by
    links shorter than `link` m, within `reach` m of their centroid (an object's outline in its sweep, from a part)."""
    local = np.flatnonzero(np.linalg.norm(xy - xy[seed].mean(0), axis=1) <= reach)
    pts = torch.from_numpy(xy[local])
    near = (torch.cdist(pts, pts) <= link).numpy()
    member = np.isin(local, seed)
    while True:
        more = member | near[member].any(0)
        if (more == member).all():
            return np.union1d(local[member], seed)
        member = more


def clusters(xy: np.ndarray, link: float = LINK) -> list[np.ndarray]:
    """Index arrays of the groups of `xy [n, 2]` joined by links shorter than `link` m (single linkage)."""
    if len(xy) == 0:
        return []
    near = (torch.cdist(torch.from_numpy(xy), torch.from_numpy(xy)) <= link).numpy()
    label = -np.ones(len(xy), np.int64)
    for i in range(len(xy)):
        if label[i] >= 0:
            continue
        label[i], todo = i, [i]
        while todo:
            nb = np.flatnonzero(near[todo.pop()] & (label < 0))
            label[nb] = i
            todo.extend(nb.tolist())
    return [np.flatnonzero(label == v) for v in np.unique(label)]


__all__ = ["OwnSweeps", "clusters"]

"""What the ego's own LiDAR saw, carried into every planned step.

The imagined map misses thin obstacles (poles and trunks: a 0.3 m pole in a 1.6 m cell) and
the moving cars (docs/fidelity.md). The ego does not plan blind, though: it has the sweeps it
measured itself. `OwnSweeps` keeps the last few true sweeps (the clip's history at reset, then
one per driven step) and finds, among their returns in the obstacle band:

- the returns that **stood still**: every older kept sweep has a return within `radius` m in the
  world plane. Buildings, poles, trunks and parked cars; a slow car's side also overlaps itself
  between sweeps (at 3 m/s a 4.5 m car's side shares 1.5 m with where it was 1 s before), so a
  few of a moving car's returns can pass;
- with `moving=True`, the objects that **moved**: the newest returns the sweep before did not see,
  clustered and matched to that sweep's vanished returns (`moving_tracks`), carried on at their
  velocity; every other return of the newest sweep is kept where it is, a surface the ego has only
  now come to see included.

These world-fixed (or moving) points are binned into each planned step's LiDAR frame (`maps`) or
tested against the ego box itself (`hits`). `free_maps` are the cells the newest sweep saw empty.

Shapes: a sweep is `points [N, 3]` (own LiDAR frame), `valid [N]`; `maps(actions [K, T, 3])` and
`free_maps` -> `[K, T, H, W]` float in {0, 1}, each step's LiDAR frame, the cost's convention
(policies/costs.py); `hits(actions)` -> bool `[K, T]`, on the points themselves (no 1.6 m cells: a
pole beside the path is not a hit). The env's flag (`ViDAR-Imagine-v0(observed_collisions=True)`) and
the planners (`vidar_world.policies`) both use it.
"""
from __future__ import annotations

import numpy as np
import torch

from vidar_world.geometry import KEYFRAME_DT, OBSTACLE_BAND, ForecastGrid, chain_poses, substep_poses

from .rewards import EgoFootprint

LINK, MIN_POINTS, MAX_SPEED = 1.0, 3, 15.0  # moving_tracks: cluster linkage (m), smallest cluster, top speed (m/s)


class OwnSweeps:
    """The ego's last `frames` true sweeps: their returns that stood still and, with `moving`, those that moved.

    `radius`: metres in the world plane within which an older sweep must have a return for a newest-sweep
    return to count as standing still. `obstacle_z`: ego-frame heights of the returns kept (the cost's band).
    """

    def __init__(self, grid: ForecastGrid, lidar_to_ego, frames: int = 3, radius: float = 0.5,
                 obstacle_z: tuple[float, float] = OBSTACLE_BAND, moving: bool = False):
        check_frames(frames)
        if not radius > 0:
            raise ValueError(f"OwnSweeps: radius must be > 0 m, got {radius}")
        self.grid, self.frames, self.radius = grid, int(frames), float(radius)
        self.lidar_to_ego = np.asarray(lidar_to_ego, dtype=np.float64)
        if self.lidar_to_ego.shape != (4, 4):
            raise ValueError(f"OwnSweeps: lidar_to_ego must be [4, 4], got {self.lidar_to_ego.shape}")
        if not np.allclose(self.lidar_to_ego[:3, :3], np.eye(3), atol=1e-5):  # the heights below add only its offset
            raise ValueError("OwnSweeps: the LiDAR axes must be the ego's (lidar_to_ego a translation, as in clip.py)")
        self.obstacle_z = tuple(float(z) for z in obstacle_z)
        self.moving = bool(moving)
        self.sweeps: list[tuple[np.ndarray, float]] = []  # (world xy of obstacle-band returns [n, 2], time)
        self.pose: np.ndarray | None = None  # world-from-ego of the newest sweep
        self._returns = np.zeros((0, 3))  # the newest sweep's valid returns, its LiDAR frame (for free_maps)
        self._found: dict = {}  # what the sweeps held now show, computed once (_masks, free)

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
        ok = valid & np.isfinite(points).all(1)
        ego = points[ok] @ self.lidar_to_ego[:3, :3].T + self.lidar_to_ego[:3, 3]
        band = (ego[:, 2] >= self.obstacle_z[0]) & (ego[:, 2] <= self.obstacle_z[1])
        pose = np.asarray(ego_pose, dtype=np.float64)
        world = ego[band] @ pose[:3, :3].T + pose[:3, 3]
        self.sweeps = (self.sweeps + [(world[:, :2], float(time))])[-self.frames:]
        self.pose, self._returns, self._found = pose, points[ok], {}

    # ------------------------------------------------------------------ what the sweeps show
    def still_points(self) -> np.ndarray:
        """World xy `[n, 2]` of the newest sweep's obstacle returns that every older kept sweep also saw within
        `radius`; with a single sweep held, none (nothing has been seen standing still yet)."""
        return self._newest()[self._masks()["still"]]

    def moving_tracks(self) -> tuple[np.ndarray, np.ndarray]:
        """`(points [m, 2], velocity [m, 2])`, world xy and m/s: the newest sweep's returns on objects that moved.

        The newest sweep's returns that the sweep before it did not see within `radius` are grouped into clusters
        (returns within `LINK` m of each other, at least `MIN_POINTS`); so are the earlier sweep's returns that the
        newest did not see. Each new cluster is matched, one to one and nearest first, to an earlier one within
        `MAX_SPEED` m/s with 1/3-3x its returns, comparing the centroids of the whole objects they belong to (each
        grown along links shorter than `LINK` m: a moving car's side overlaps itself between sweeps, so its new and
        vacated returns alone are its two ends, whose centroids differ by more than the car moved; with 3 sweeps
        or more only over returns that did not stand still over all of them, so that a pole beside the road is not
        absorbed).
        The whole newest object then moves at that velocity. Needs `moving=True`."""
        m = self._masks()
        return self._newest()[m["moving"]], m["velocity"][m["moving"]]

    def points_at(self, ahead: float) -> np.ndarray:
        """World xy `[n, 2]` of what the sweeps show `ahead` s after the newest: the returns that stood still and,
        with `moving`, every other return of the newest sweep where it is, the moving objects' carried on at their
        velocity."""
        m, new = self._masks(), self._newest()
        if not self.moving:
            return new[m["still"]]
        return np.concatenate([new[~m["moving"]], new[m["moving"]] + m["velocity"][m["moving"]] * float(ahead)])

    @property
    def free(self) -> np.ndarray:
        """Bool `[H, W]` in the newest sweep's LiDAR frame: cells a ray crossed inside the obstacle band, more than
        0.5 m before its return, and holding no obstacle-band return: seen empty at the sweep's time."""
        if "free" not in self._found:
            self._found["free"] = self._seen_free(self._returns)
        return self._found["free"]

    # ------------------------------------------------------------------ in the planned steps
    def maps(self, actions) -> torch.Tensor:
        """`actions [K, T, 3]` (ego-motion from the newest sweep's pose) -> `[K, T, H, W]` {0, 1}: cells of each
        step's LiDAR frame holding a point of `points_at` that step's time."""
        a = self._check_actions(actions, "maps")
        K, T, _ = a.shape
        C, g = self.grid.bev_size, self.grid
        out = torch.zeros(K, T, C * C)
        # world -> each step's LiDAR frame: inv(pose_now @ P_kt @ L); only the planar part matters here
        lidar_world = (self.pose @ chain_poses(np.eye(4), a).reshape(K * T, 4, 4) @ self.lidar_to_ego).reshape(K, T, 4, 4)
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

    def free_maps(self, actions) -> torch.Tensor:
        """`actions [K, T, 3]` -> `[K, T, H, W]` {0, 1}: cells of each step's LiDAR frame whose centre falls in a
        cell the newest sweep saw empty (`free`; nearest cell)."""
        a = self._check_actions(actions, "free_maps")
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

    def hits(self, actions, footprint: EgoFootprint | None = None, substeps: int = 4, start_pose=None,
             start_ahead: float = 0.0) -> torch.Tensor:
        """`actions [K, T, 3]` -> bool `[K, T]`: a point of `points_at` lies inside the ego box (`footprint`, in the
        plane; default SynthTown's) at one
        of `substeps` poses along step t (the end pose and the fractions before it). The actions start at
        `start_pose` (world-from-ego `[4, 4]`; default the newest sweep's pose), `start_ahead` s after the
        newest sweep (where the moving objects then are)."""
        a = self._check_actions(actions, "hits")
        f = footprint or EgoFootprint()
        K, T, _ = a.shape
        out = np.zeros((K, T), bool)
        start = self.pose if start_pose is None else np.asarray(start_pose, dtype=np.float64)
        ends = chain_poses(start, a)
        at = {(t, s): self.points_at(start_ahead + KEYFRAME_DT * (t + (s + 1) / substeps))
              for t in range(T) for s in range(substeps)}
        for k in range(K):
            for t in range(T):
                prev = ends[k, t - 1] if t else start
                for s, q in enumerate(substep_poses(prev, a[k, t], substeps)):
                    local = (at[t, s] - q[:2, 3]) @ q[:2, :2]  # world -> ego frame: R^T (p - t)
                    if ((local[:, 0] >= f.x_min) & (local[:, 0] <= f.x_max) & (np.abs(local[:, 1]) <= f.half_width)).any():
                        out[k, t] = True
                        break
        return torch.from_numpy(out)

    # ------------------------------------------------------------------ internals
    def _newest(self) -> np.ndarray:
        return self.sweeps[-1][0] if self.sweeps else np.zeros((0, 2))

    def _check_actions(self, actions, name: str) -> np.ndarray:
        a = np.asarray(torch.as_tensor(actions).detach().cpu(), dtype=np.float64)
        if a.ndim != 3 or a.shape[-1] != 3:
            raise ValueError(f"OwnSweeps.{name}: actions must be [K, T, 3], got {a.shape}")
        if self.pose is None:
            raise RuntimeError(f"OwnSweeps.{name}: no sweep added yet (call add() first)")
        return a

    def _masks(self) -> dict:
        """Per return of the newest sweep: `still`, `moving` (on a matched moving object) `[n]` bool and
        `velocity` `[n, 2]` m/s; computed once per set of sweeps."""
        if "still" in self._found:
            return self._found
        new = self._newest()
        n = len(new)
        m = {"still": np.zeros(n, bool), "moving": np.zeros(n, bool), "velocity": np.zeros((n, 2))}
        if len(self.sweeps) >= 2 and n:
            m["still"] = np.all([_nearest(new, older) <= self.radius for older, _ in self.sweeps[:-1]], axis=0)
            (old, t0), t1 = self.sweeps[-2], self.sweeps[-1][1]
            if self.moving and len(old):
                self._match_objects(new, old, max(t1 - t0, 1e-6), m)
        self._found.update(m)
        return self._found

    def _match_objects(self, new: np.ndarray, old: np.ndarray, dt: float, m: dict) -> None:
        fresh = np.flatnonzero(_nearest(new, old) > self.radius)
        gone = np.flatnonzero(_nearest(old, new) > self.radius)
        # With 3 sweeps or more an object grows only over returns that did not stand still over all of them (a pole
        # beside the road is not carried along); over 2, a car's side that overlaps itself is "still" too, so then
        # it grows over every return.
        deep = len(self.sweeps) >= 3
        new_ok = ~m["still"] if deep else None
        old_ok = _nearest(old, new[m["still"]]) > self.radius if deep else None
        before = [grown(old, gone[c], old_ok) for c in clusters(old[gone]) if len(c) >= MIN_POINTS]
        after = [grown(new, fresh[c], new_ok) for c in clusters(new[fresh]) if len(c) >= MIN_POINTS]
        if not before or not after:
            return
        cb = np.array([old[o].mean(0) for o in before])
        ca = np.array([new[o].mean(0) for o in after])
        dist = np.linalg.norm(ca[:, None] - cb[None], axis=-1)  # [after, before]
        size = np.array([len(o) for o in after])[:, None] / np.array([len(o) for o in before])[None]
        dist[(dist > MAX_SPEED * dt) | (size < 1 / 3) | (size > 3)] = np.inf
        used_a, used_b = set(), set()
        for i, j in zip(*np.unravel_index(np.argsort(dist, axis=None), dist.shape)):  # nearest pairs first
            if not np.isfinite(dist[i, j]):
                break  # sorted: the rest are no match either
            if i in used_a or j in used_b:
                continue  # one to one
            used_a.add(i)
            used_b.add(j)
            m["moving"][after[i]] = True
            m["velocity"][after[i]] = (ca[i] - cb[j]) / dt

    def _seen_free(self, returns: np.ndarray, samples: int = 64, margin: float = 0.5) -> np.ndarray:
        g, C = self.grid, self.grid.bev_size
        free = np.zeros((C, C), bool)
        if len(returns) == 0:
            return free
        dist = np.linalg.norm(returns, axis=1, keepdims=True)
        s = (np.arange(samples) + 0.5) / samples  # fractions of each ray
        along = returns[:, None, :] * s[None, :, None]  # [n, samples, 3]
        ego_z = along[..., 2] + self.lidar_to_ego[2, 3]
        ok = (s[None, :] * dist < dist - margin) & (ego_z >= self.obstacle_z[0]) & (ego_z <= self.obstacle_z[1])
        free[_cells(along[ok][:, :2], g)] = True
        hit_z = returns[:, 2] + self.lidar_to_ego[2, 3]
        free[_cells(returns[(hit_z >= self.obstacle_z[0]) & (hit_z <= self.obstacle_z[1])][:, :2], g)] = False
        return free


def check_frames(frames) -> None:
    """`ValueError` unless `frames` (sweeps kept) is an integer >= 2: standing still needs two sweeps."""
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 2:
        raise ValueError(f"OwnSweeps: frames must be an integer >= 2 (standing still needs two sweeps), got {frames!r}")


def _cells(xy: np.ndarray, grid: ForecastGrid) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of the grid cells holding the points `xy [n, 2]` (LiDAR frame) inside the grid."""
    ij = np.floor((xy + grid.xy_range) / grid.cell_xy).astype(np.int64)
    ij = ij[((ij >= 0) & (ij < grid.bev_size)).all(1)]
    return ij[:, 0], ij[:, 1]


def _nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from each point of `a [n, 2]` to its nearest point of `b [m, 2]` (inf where `b` is empty)."""
    if len(b) == 0 or len(a) == 0:
        return np.full(len(a), np.inf)
    return torch.cdist(torch.from_numpy(a), torch.from_numpy(b)).amin(1).numpy()


def grown(xy: np.ndarray, seed: np.ndarray, allowed: np.ndarray | None = None, link: float = LINK,
          reach: float = 6.0) -> np.ndarray:
    """Indices into `xy [n, 2]` of the object holding the points `seed` (indices): every `allowed` point (bool
    `[n]`, default all) joined to them by links shorter than `link` m, within `reach` m of their centroid (an
    object's outline in its sweep, from a part of it)."""
    near_seed = np.linalg.norm(xy - xy[seed].mean(0), axis=1) <= reach
    local = np.flatnonzero(near_seed & (True if allowed is None else allowed))
    local = np.union1d(local, seed)
    pts = torch.from_numpy(xy[local])
    near = (torch.cdist(pts, pts) <= link).numpy()
    member = np.isin(local, seed)
    while True:
        more = member | near[member].any(0)
        if (more == member).all():
            return local[member]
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


__all__ = ["OwnSweeps", "check_frames", "clusters", "grown"]

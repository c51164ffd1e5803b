"""The true simulator as the planner's model (the upper bound of planning in imagination).

`synthtown_rollout(world, pose, time, grid, lidar_to_ego)` gives, for K action
sequences, the *true* obstacle map of every step (SynthTown's collision boxes:
buildings, poles, trunks, parked cars and the moving cars at that step's time,
which do not react to the ego) in that step's LiDAR frame, on the same grid as
the model's occupancy, plus `SynthTown.collides` at `substeps` points of every
step. The cost is then exactly the one used in imagination; only the map differs
(true and complete, where the model's is predicted and sees only surfaces).

Speed: the boxes are rasterised once per call into T world-aligned maps
(`raster` m per pixel) around the ego; the K x T grids are then looked up in
them, `supersample^2` points per cell (a cell is occupied when any of its
points is). Boxes are dilated by half the lookup spacing so a thin pole between
two lookup points is not missed.
"""
from __future__ import annotations

import numpy as np
import torch

from vidar_world.geometry import KEYFRAME_DT, ForecastGrid

from .rollouts import RolloutFn, chain_poses, substep_poses


def rasterize_boxes(center: np.ndarray, half: np.ndarray, yaw: np.ndarray, origin: np.ndarray, size: int, res: float,
                    dilate: float = 0.0) -> np.ndarray:
    """Oriented rectangles (centre `[M, 2]`, half extents `[M, 2]`, yaw `[M]`) -> bool map `[size, size]`.

    Pixel `(a, b)` covers world `x = origin[0] + (a + 0.5) * res`, `y = origin[1] + (b + 0.5) * res`;
    it is set when its centre lies in a box grown by `dilate` metres.
    """
    out = np.zeros((size, size), bool)
    for c, h, th in zip(np.atleast_2d(center), np.atleast_2d(half), np.atleast_1d(yaw)):
        h = h + dilate
        r = float(np.hypot(*h))
        a0, a1 = int(np.floor((c[0] - r - origin[0]) / res)), int(np.ceil((c[0] + r - origin[0]) / res))
        b0, b1 = int(np.floor((c[1] - r - origin[1]) / res)), int(np.ceil((c[1] + r - origin[1]) / res))
        a0, b0, a1, b1 = max(a0, 0), max(b0, 0), min(a1, size), min(b1, size)
        if a0 >= a1 or b0 >= b1:
            continue
        xs = origin[0] + (np.arange(a0, a1) + 0.5) * res - c[0]
        ys = origin[1] + (np.arange(b0, b1) + 0.5) * res - c[1]
        cs, sn = np.cos(th), np.sin(th)
        u = xs[:, None] * cs + ys[None, :] * sn
        v = -xs[:, None] * sn + ys[None, :] * cs
        out[a0:a1, b0:b1] |= (np.abs(u) <= h[0]) & (np.abs(v) <= h[1])
    return out


def synthtown_rollout(world, pose: np.ndarray, time: float, grid: ForecastGrid, lidar_to_ego=None, *,
                      substeps: int = 2, supersample: int = 2, raster: float = 0.4, exact_collision: bool = True) -> RolloutFn:
    """Rollout function over the true SynthTown `world` from the ego at `(pose [4, 4], time)` (module docstring)."""
    pose = np.asarray(pose, dtype=np.float64)
    L = np.asarray(world.lidar_to_ego if lidar_to_ego is None else lidar_to_ego, dtype=np.float64)
    ob = world.town.obstacles
    spacing = grid.cell_xy / supersample
    # sub-cell lookup points in the LiDAR frame: [H*W*S, 2]
    c = -grid.xy_range + (np.arange(grid.bev_size * supersample) + 0.5) * spacing
    gx, gy = np.meshgrid(c, c, indexing="ij")
    local = np.stack([gx, gy], -1)  # [H*s, W*s, 2]

    def rollout(actions: torch.Tensor) -> dict:
        a = np.asarray(torch.as_tensor(actions).detach().cpu(), dtype=np.float64)
        K, T, _ = a.shape
        poses = chain_poses(pose, a)  # [K, T, 4, 4]
        lidar_poses = poses @ L
        reach = grid.xy_range * np.sqrt(2.0) + 2.0
        lo = lidar_poses[..., :2, 3].reshape(-1, 2).min(0) - reach
        hi = lidar_poses[..., :2, 3].reshape(-1, 2).max(0) + reach
        size = int(np.ceil((hi - lo).max() / raster))
        near = np.all((ob.center > lo - 20) & (ob.center < hi + 20), axis=1)
        static = rasterize_boxes(ob.center[near], ob.half[near], ob.yaw[near], lo, size, raster, spacing / 2)
        occ = np.zeros((K, T, grid.bev_size, grid.bev_size), np.float32)
        coll = np.zeros((K, T), bool)
        s = supersample
        for t in range(T):
            tt = time + (t + 1) * KEYFRAME_DT
            cc, ch, cy = world.cars.footprints(tt)
            m = static.copy()
            if len(cc):
                sel = np.all((cc > lo - 10) & (cc < hi + 10), axis=1)
                if sel.any():
                    m |= rasterize_boxes(cc[sel], ch[sel], cy[sel], lo, size, raster, spacing / 2)
            R = lidar_poses[:, t, :2, :2]  # [K, 2, 2]
            w = np.einsum("kij,abj->kabi", R, local) + lidar_poses[:, t, None, None, :2, 3]  # [K, Hs, Ws, 2]
            ia = np.floor((w[..., 0] - lo[0]) / raster).astype(np.int64)
            ib = np.floor((w[..., 1] - lo[1]) / raster).astype(np.int64)
            inside = (ia >= 0) & (ia < size) & (ib >= 0) & (ib < size)
            hit = np.zeros(ia.shape, bool)
            hit[inside] = m[ia[inside], ib[inside]]
            occ[:, t] = hit.reshape(K, grid.bev_size, s, grid.bev_size, s).any(axis=(2, 4))
            if exact_collision:
                for k in range(K):
                    prev = poses[k, t - 1] if t else pose
                    subs = substep_poses(prev, a[k, t], substeps)
                    coll[k, t] = any(world.collides(q, tt - KEYFRAME_DT * (1 - (i + 1) / substeps)) for i, q in enumerate(subs))
        out = {"occupancy": torch.from_numpy(occ)}
        if exact_collision:
            out["collision"] = torch.from_numpy(coll)
        return out

    return rollout


__all__ = ["synthtown_rollout", "rasterize_boxes"]

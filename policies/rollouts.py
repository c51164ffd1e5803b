"""Rollout functions: what a planner plans with.

A *rollout function* maps K action sequences to what the world (imagined or
true) does under them:

    rollout(actions [K, T, 3] float32, ego-motion units) -> dict with any of
        "occupancy" [K, T, H, W] float in [0, 1]: BEV obstacle map, each step's LiDAR frame
        "logits"    [K, T, Z, H, W]: the model's occupancy logits
        "points"    [K, T, N, 3], "valid" [K, T, N]: clouds, each step's LiDAR frame
        "collision" [K, T] bool: exact collision flags (simulators only)

`make_objective(rollout, cost)` turns it into the planner's objective
`actions [K, T, 3] -> (costs [K], terms)`; the planners see nothing else, so
the same CEM/MPPI plans in imagination (`imagination_rollout`: one batched
ViDAR decoder rollout), in the true world (`simulator_rollout`: SynthTown ray
casts and its exact footprint check, the upper bound), or in an analytic
scene (`BoxWorld`, for tests).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from vidar_world.geometry import ForecastGrid, KEYFRAME_DT, chain_poses, se2_matrix, substep_poses

from .costs import CostConfig, Footprint, OccupancyCost, occupancy_from_logits, occupancy_from_points

RolloutFn = Callable[[torch.Tensor], dict]
Objective = Callable[[torch.Tensor], tuple]


def make_objective(rollout: RolloutFn, cost: OccupancyCost) -> Objective:
    """`actions [K, T, 3] -> (costs [K], terms)` from a rollout function and a cost.

    Builds the obstacle map from whatever the rollout gives (`occupancy`, `logits`,
    `points`/`valid`); several of them are combined by their union (cell-wise max).
    """

    def objective(actions: torch.Tensor):
        out = rollout(actions)
        maps = []
        if out.get("occupancy") is not None:
            maps.append(out["occupancy"].float())
        if out.get("logits") is not None:
            maps.append(occupancy_from_logits(out["logits"], cost.grid, cost.lidar_to_ego, cost.cfg))
        if out.get("points") is not None:
            maps.append(occupancy_from_points(out["points"], out["valid"], cost.grid, cost.lidar_to_ego, cost.cfg))
        if not maps:
            raise ValueError(f"rollout returned none of occupancy/logits/points (keys: {sorted(out)})")
        occ = maps[0] if len(maps) == 1 else torch.stack(maps).amax(0)  # several sources: their union
        return cost(actions, occ, out.get("collision"))

    return objective


def planning_fan(elevations_deg=(0.0, -3.0, -6.0), azimuths: int = 256) -> np.ndarray:
    """Unit rays `[len(elevations) * azimuths, 3]` near the horizontal: they hit obstacles at the
    ego's height within about 20 m of a 1.8 m high LiDAR (a -6 deg ray reaches the ground at 17 m)."""
    el = np.radians(np.asarray(elevations_deg, dtype=np.float64))[:, None]
    az = (np.arange(azimuths) * 2 * np.pi / azimuths)[None, :]
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) * np.ones_like(az)], -1)
    return d.reshape(-1, 3).astype(np.float32)


def imagination_rollout(model, state, source: str = "points", directions=None, calibration=None) -> RolloutFn:
    """Plan inside the ViDAR model: one batched `branch_rollout` per call.

    `state` is the encoded BEVState of the current history (batch 1).
    `source="points"` (default): the model's own argmax read-out along `directions`
    (default `planning_fan()`, 768 rays), binned into the obstacle map: the ray-wise
    cross-entropy only makes the *argmax along a ray* meaningful, not the logits' level.
    `source="logits"`: the logits, thresholded by the cost (`CostConfig.logit_threshold`);
    the read-out is then skipped (one ray). `source="both"`: the union of the two maps.
    `source="calibrated"`: `calibration` (an `OccupancyCalibration`) turns the logits into
    obstacle probabilities, returned as "occupancy" (for the risk-aware cost).
    """
    from vidar_world.envs.imagine import branch_rollout

    from .calibration import column_scores

    if source not in ("points", "logits", "both", "calibrated"):
        raise ValueError(f"imagination_rollout: source must be 'points', 'logits', 'both' or 'calibrated', got {source!r}")
    if source == "calibrated" and calibration is None:
        raise ValueError("imagination_rollout: source='calibrated' needs an OccupancyCalibration (calibration=...)")
    if source in ("points", "both"):
        directions = planning_fan() if directions is None else directions
    else:
        directions = np.array([[1.0, 0.0, 0.0]])

    def rollout(actions: torch.Tensor) -> dict:
        with torch.no_grad():
            out = branch_rollout(model, state, torch.as_tensor(actions, dtype=torch.float32), directions=directions,
                                 return_logits=source != "points")
        if source == "calibrated":
            L = state.lidar_to_ego[0].detach().cpu().numpy()
            scores = column_scores(out["logits"], model.config.grid, L, calibration.cost_config())
            return {"occupancy": calibration.probability(scores, model.config.grid)}
        res = {"logits": out["logits"]} if source != "points" else {}
        if source != "logits":
            res["points"], res["valid"] = out["points"], out["valid"]
        return res

    return rollout


def simulator_rollout(world, pose: np.ndarray, time: float, render: bool = True, substeps: int = 2) -> RolloutFn:
    """Plan with the true world as the model: SynthTown's exact footprint check (at
    `substeps` points of every step) and, with `render`, its true LiDAR ray casts at
    every imagined pose (K x T casts a call).
    """

    def rollout(actions: torch.Tensor) -> dict:
        a = np.asarray(torch.as_tensor(actions).detach().cpu(), dtype=np.float64)
        K, T, _ = a.shape
        poses = chain_poses(pose, a)
        coll = np.zeros((K, T), bool)
        pts, val = None, None
        for k in range(K):
            for t in range(T):
                tt = time + (t + 1) * KEYFRAME_DT
                prev = poses[k, t - 1] if t else np.asarray(pose, dtype=np.float64)
                subs = substep_poses(prev, a[k, t], substeps)
                coll[k, t] = any(world.collides(q, tt - KEYFRAME_DT * (1 - (s + 1) / substeps)) for s, q in enumerate(subs))
                if render:
                    p, v = world.render_lidar(poses[k, t], tt)
                    if pts is None:
                        pts = np.zeros((K, T) + p.shape, np.float32)
                        val = np.zeros((K, T) + v.shape, bool)
                    pts[k, t], val[k, t] = p, v
        out = {"collision": torch.from_numpy(coll)}
        if render:
            out["points"], out["valid"] = torch.from_numpy(pts), torch.from_numpy(val)
        else:  # collision only: an empty cloud, the flags carry the cost
            out["points"] = torch.zeros((K, T, 1, 3))
            out["valid"] = torch.zeros((K, T, 1), dtype=torch.bool)
        return out

    return rollout


@dataclass
class Box:
    """An obstacle rectangle in the world plane: centre, yaw, size (m), velocity (m/s)."""

    x: float
    y: float
    length: float
    width: float
    yaw: float = 0.0
    vx: float = 0.0
    vy: float = 0.0

    def corners(self, time: float = 0.0) -> np.ndarray:
        """`[4, 2]` corners at `time`."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        hl, hw = self.length / 2, self.width / 2
        local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        return local @ np.array([[c, s], [-s, c]]) + [self.x + self.vx * time, self.y + self.vy * time]

    def contains(self, xy: np.ndarray, time: float = 0.0) -> np.ndarray:
        """`xy [..., 2]` world points -> bool `[...]` inside the box."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        d = np.asarray(xy) - [self.x + self.vx * time, self.y + self.vy * time]
        u = d[..., 0] * c + d[..., 1] * s
        v = -d[..., 0] * s + d[..., 1] * c
        return (np.abs(u) <= self.length / 2) & (np.abs(v) <= self.width / 2)


def _polygons_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test for two convex polygons `[4, 2]`."""
    for poly in (a, b):
        for i in range(len(poly)):
            e = poly[(i + 1) % len(poly)] - poly[i]
            n = np.array([-e[1], e[0]])
            pa, pb = a @ n, b @ n
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


@dataclass
class BoxWorld:
    """An analytic world of rectangles: exact obstacle maps and collisions, no ray casting.

    The unit tests plant a box in front of the ego with it; it is also a cheap
    stand-in for a simulator when trying cost weights.
    """

    boxes: list[Box]
    grid: ForecastGrid
    lidar_to_ego: np.ndarray = field(default_factory=lambda: np.eye(4))
    footprint: Footprint = field(default_factory=Footprint)

    def footprint_corners(self, pose: np.ndarray) -> np.ndarray:
        f = self.footprint
        local = np.array([[f.center_x + f.length / 2, f.width / 2], [f.center_x - f.length / 2, f.width / 2],
                          [f.center_x - f.length / 2, -f.width / 2], [f.center_x + f.length / 2, -f.width / 2]])
        return local @ pose[:2, :2].T + pose[:2, 3]

    def collides(self, pose: np.ndarray, time: float = 0.0) -> bool:
        fp = self.footprint_corners(pose)
        return any(_polygons_overlap(fp, b.corners(time)) for b in self.boxes)

    def collides_on_step(self, pose_prev: np.ndarray, action, time: float, substeps: int = 8) -> bool:
        """Collision anywhere along one step from `pose_prev` at `time` (checked at `substeps` points)."""
        return any(self.collides(q, time + KEYFRAME_DT * (s + 1) / substeps)
                   for s, q in enumerate(substep_poses(pose_prev, action, substeps)))

    def occupancy(self, pose: np.ndarray, time: float = 0.0) -> np.ndarray:
        """Obstacle map `[H, W]` {0, 1} in the LiDAR frame of the ego at `pose`: cells whose centre is in a box."""
        xs = -self.grid.xy_range + (np.arange(self.grid.bev_size) + 0.5) * self.grid.cell_xy
        gx, gy = np.meshgrid(xs, xs, indexing="ij")
        lidar_pose = pose @ np.asarray(self.lidar_to_ego, dtype=np.float64)
        wx = lidar_pose[0, 0] * gx + lidar_pose[0, 1] * gy + lidar_pose[0, 3]
        wy = lidar_pose[1, 0] * gx + lidar_pose[1, 1] * gy + lidar_pose[1, 3]
        occ = np.zeros(gx.shape, bool)
        for b in self.boxes:
            occ |= b.contains(np.stack([wx, wy], -1), time)
        return occ.astype(np.float32)

    def rollout(self, pose: np.ndarray, time: float = 0.0, substeps: int = 4) -> RolloutFn:
        """Rollout function from the ego at `(pose, time)`: exact maps and collision flags
        (checked at `substeps` points along every step)."""

        def rollout(actions: torch.Tensor) -> dict:
            a = np.asarray(torch.as_tensor(actions).detach().cpu(), dtype=np.float64)
            K, T, _ = a.shape
            poses = chain_poses(pose, a)
            occ = np.zeros((K, T, self.grid.bev_size, self.grid.bev_size), np.float32)
            coll = np.zeros((K, T), bool)
            for k in range(K):
                for t in range(T):
                    tt = time + (t + 1) * KEYFRAME_DT
                    occ[k, t] = self.occupancy(poses[k, t], tt)
                    prev = poses[k, t - 1] if t else pose
                    coll[k, t] = self.collides_on_step(prev, a[k, t], tt - KEYFRAME_DT, substeps)
            return {"occupancy": torch.from_numpy(occ), "collision": torch.from_numpy(coll)}

        return rollout


def straight_ahead_scene(distance: float = 16.0, grid: ForecastGrid | None = None) -> tuple[BoxWorld, np.ndarray]:
    """A box across the ego's lane `distance` m ahead (a car-sized wall, 4 m wide): `(world, start pose)`."""
    grid = grid or ForecastGrid(bev_size=64, z_bins=4, xy_range=25.6)
    return BoxWorld([Box(x=distance, y=0.0, length=2.0, width=4.0)], grid), se2_matrix(0.0, 0.0, 0.0)


__all__ = [
    "RolloutFn", "Objective", "make_objective", "chain_poses", "imagination_rollout", "planning_fan", "simulator_rollout",
    "Box", "BoxWorld", "straight_ahead_scene", "CostConfig", "OccupancyCost",
]

"""Sensors: the camera ring, the spinning LiDAR, and ray casting through trimesh's embree backend.

One ray engine serves both sensors. `RayScene` wraps an embree scene built
once per triangle set (the static town once per town; the few moving cars once
per time step) and returns hit distance, triangle id and geometric normal.
Casting against several scenes keeps the nearest hit (`cast_nearest`).

Camera frames are OpenCV (x right, y down, z forward). Pixel (row i, col j)
covers `u in [j, j+1), v in [i, i+1)`; its ray goes through the pixel centre
`(j + 0.5, i + 0.5)`, with `cx = w / 2, cy = h / 2`, so a 3-D point projecting to
`(u, v)` lands in pixel `(floor(v), floor(u))`.
"""
from __future__ import annotations

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from vidar_world.clip import CAMERA_NAMES
from vidar_world.world.config import CameraConfig, LidarConfig

MISS = np.inf


class RayScene:
    """An embree scene over triangles `vertices [V, 3]`, `faces [F, 3]` (world metres).

    Embree works in float32; the town is centred at the origin, so a few hundred
    metres of extent keep the hit positions at sub-millimetre precision.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.num_faces = int(len(faces))
        self.scene = None
        if self.num_faces:
            self.scene = rtcore_scene.EmbreeScene()
            TriangleMesh(scene=self.scene, vertices=np.ascontiguousarray(vertices, np.float32), indices=np.ascontiguousarray(faces, np.int32))

    def cast(self, origins: np.ndarray, directions: np.ndarray, t_max) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rays `[N, 3]` (unit directions) -> (distance [N] float64, inf on miss; face id [N], -1 on miss; normal [N, 3]).

        `t_max` (scalar or `[N]`): only hits nearer than this are reported.
        """
        n = len(origins)
        tmax = np.broadcast_to(np.asarray(t_max, np.float32), (n,)).copy()
        if self.scene is None or n == 0:
            return np.full(n, MISS), np.full(n, -1, np.int64), np.zeros((n, 3), np.float32)
        o = np.ascontiguousarray(origins, np.float32)
        d = np.ascontiguousarray(directions, np.float32)
        res = self.scene.run(o, d, dists=tmax, output=1)
        prim = res["primID"].astype(np.int64)
        t = np.where(prim >= 0, res["tfar"].astype(np.float64), MISS)
        return t, prim, res["Ng"]


def cast_nearest(scenes: list[RayScene], origins, directions, t_max):
    """Nearest hit over several scenes -> (distance [N], scene index [N] (-1 miss), face id [N], normal [N, 3])."""
    n = len(origins)
    best_t = np.full(n, MISS)
    which = np.full(n, -1, np.int64)
    prim = np.full(n, -1, np.int64)
    normal = np.zeros((n, 3), np.float32)
    limit = np.broadcast_to(np.asarray(t_max, np.float64), (n,)).copy()
    for k, sc in enumerate(scenes):
        t, p, ng = sc.cast(origins, directions, np.minimum(limit, np.where(np.isfinite(best_t), best_t, limit)))
        closer = (p >= 0) & (t < best_t)
        best_t[closer], which[closer], prim[closer], normal[closer] = t[closer], k, p[closer], ng[closer]
    return best_t, which, prim, normal


# --------------------------------------------------------------------------- cameras

# nuScenes-like ring: name -> (yaw in degrees, mount x, mount y). Order = clip.CAMERA_NAMES.
CAMERA_LAYOUT = {
    "CAM_FRONT": (0.0, 1.7, 0.0),
    "CAM_FRONT_LEFT": (55.0, 1.5, 0.5),
    "CAM_FRONT_RIGHT": (-55.0, 1.5, -0.5),
    "CAM_BACK": (180.0, -0.3, 0.0),
    "CAM_BACK_LEFT": (110.0, 1.0, 0.6),
    "CAM_BACK_RIGHT": (-110.0, 1.0, -0.6),
}


class CameraRig:
    """Six pinhole cameras: `.intrinsics [6, 3, 3]`, `.cam_to_ego [6, 4, 4]` (float64), per-pixel rays."""

    def __init__(self, cfg: CameraConfig):
        self.cfg = cfg
        h, w = cfg.height, cfg.width
        K, T = [], []
        for name in CAMERA_NAMES:
            yaw_deg, mx, my = CAMERA_LAYOUT[name]
            fov = np.deg2rad(cfg.back_fov_deg if name == "CAM_BACK" else cfg.fov_deg)
            f = (w / 2.0) / np.tan(fov / 2.0)
            K.append([[f, 0, w / 2.0], [0, f, h / 2.0], [0, 0, 1]])
            yaw = np.deg2rad(yaw_deg)
            fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
            right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
            down = np.array([0.0, 0.0, -1.0])
            m = np.eye(4)
            m[:3, :3] = np.stack([right, down, fwd], axis=1)  # columns: camera x, y, z axes in ego coordinates
            m[:3, 3] = (mx, my, cfg.mount_height)
            T.append(m)
        self.intrinsics = np.asarray(K, np.float64)
        self.cam_to_ego = np.asarray(T, np.float64)
        jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        pix = np.stack([jj, ii, np.ones_like(jj)], -1).reshape(-1, 3)  # [h*w, 3]
        rays = []
        for c in range(6):
            d_cam = pix @ np.linalg.inv(self.intrinsics[c]).T
            d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
            rays.append(d_cam @ self.cam_to_ego[c, :3, :3].T)
        self.rays_ego = np.stack(rays)  # [6, h*w, 3] unit directions in the ego frame
        self.origins_ego = self.cam_to_ego[:, :3, 3]  # [6, 3]

    def project(self, points_ego: np.ndarray, cam: int) -> tuple[np.ndarray, np.ndarray]:
        """Ego-frame points `[N, 3]` -> (pixel coordinates (u, v) `[N, 2]`, depth along the optical axis `[N]`)."""
        T = np.linalg.inv(self.cam_to_ego[cam])
        pc = points_ego @ T[:3, :3].T + T[:3, 3]
        uvw = pc @ self.intrinsics[cam].T
        return uvw[:, :2] / uvw[:, 2:3], pc[:, 2]


# --------------------------------------------------------------------------- LiDAR


class LidarRig:
    """Spinning LiDAR: `beams` elevations x `azimuths` angles, beam-major ray order.

    Ray `b * azimuths + a` has elevation `elev[b]` (ascending from `elev_min_deg`) and
    azimuth `2 pi a / azimuths` counter-clockwise from the x axis (forward).
    """

    def __init__(self, cfg: LidarConfig):
        self.cfg = cfg
        self.lidar_to_ego = np.eye(4)
        self.lidar_to_ego[:3, 3] = cfg.mount
        self.elevations = np.deg2rad(np.linspace(cfg.elev_min_deg, cfg.elev_max_deg, cfg.beams))
        self.azimuth_angles = 2 * np.pi * np.arange(cfg.azimuths) / cfg.azimuths
        el, az = np.meshgrid(self.elevations, self.azimuth_angles, indexing="ij")
        self._dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
        self._dirs.setflags(write=False)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.cfg.beams, self.cfg.azimuths)

    @property
    def num_rays(self) -> int:
        return self.cfg.beams * self.cfg.azimuths

    def directions(self) -> np.ndarray:
        """`[N, 3]` unit ray directions in the LiDAR frame (float64)."""
        return self._dirs.copy()


def lidar_scan(scenes: list[RayScene], rig: LidarRig, ego_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cast the rig from `ego_pose [4, 4]` -> (points [N, 3] float32 in the LiDAR frame, valid [N] bool)."""
    world_from_lidar = ego_pose @ rig.lidar_to_ego
    d_l = rig._dirs
    d_w = d_l @ world_from_lidar[:3, :3].T
    o_w = np.broadcast_to(world_from_lidar[:3, 3], d_w.shape)
    t, _, _, _ = cast_nearest(scenes, o_w, d_w, rig.cfg.max_range)
    valid = np.isfinite(t) & (t <= rig.cfg.max_range)
    pts = np.where(valid[:, None], d_l * np.where(valid, t, 0.0)[:, None], 0.0).astype(np.float32)
    return pts, valid

"""A synthetic `Batch` (random images, a plausible 6-camera rig, random LiDAR points) for tests
and benchmarks of the model without the world simulator."""
from __future__ import annotations

import math

import numpy as np
import torch

from vidar_world.clip import Batch
from vidar_world.model.config import ModelConfig

CAMERA_YAWS_DEG = (0.0, 55.0, -55.0, 180.0, 110.0, -110.0)  # front, front-left, front-right, back, back-left, back-right


def camera_rig(image_size: tuple, fov_deg: float = 70.0):
    """nuScenes-like rig: `intrinsics [6, 3, 3]`, `cam_to_ego [6, 4, 4]`, `lidar_to_ego [4, 4]` (float32)."""
    h, w = image_size
    f = w / 2 / math.tan(math.radians(fov_deg) / 2)
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], np.float32)
    # Camera axes (x right, y down, z forward) in ego coordinates for a forward camera.
    R0 = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], np.float64)
    cams = []
    for yaw in CAMERA_YAWS_DEG:
        c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        m = np.eye(4)
        m[:3, :3] = Rz @ R0
        m[:3, 3] = [1.0 + 0.8 * c, 0.8 * s, 1.6]
        cams.append(m)
    L = np.eye(4)
    L[:3, 3] = [1.0, 0.0, 1.8]
    return np.stack([K] * 6), np.stack(cams).astype(np.float32), L.astype(np.float32)


def synthetic_batch(cfg: ModelConfig, batch_size: int = 1, num_history: int = 2, num_future: int = 3,
                    num_points: int = 2000, seed: int = 0) -> Batch:
    """Random but well-formed `Batch` for `cfg` (same bytes for the same seed)."""
    g = torch.Generator().manual_seed(seed)
    B, H, F = batch_size, num_history, num_future
    h, w = cfg.image_size
    K, C2E, L = camera_rig(cfg.image_size)
    K, C2E, L = (torch.from_numpy(a) for a in (K, C2E, L))

    def actions(n):
        a = torch.rand(B, n, 3, generator=g)
        return torch.stack([2 + 4 * a[..., 0], -0.5 + a[..., 1], -0.2 + 0.4 * a[..., 2]], -1)

    def cloud(n_frames):
        # Points on rays from the sensor: downward rays hit the ground 1.8 m below, others a wall.
        d = torch.randn(B, n_frames, num_points, 3, generator=g)
        d[..., 2] = -0.3 * d[..., 2].abs() - 0.02
        d = d / d.norm(dim=-1, keepdim=True)
        ground = -1.8 / d[..., 2]
        r = torch.minimum(ground, 5 + 40 * torch.rand(B, n_frames, num_points, generator=g))
        return d * r[..., None], torch.rand(B, n_frames, num_points, generator=g) > 0.05

    fp, fv = cloud(F)
    hp, hv = cloud(H)
    return Batch(
        images=torch.rand(B, H, cfg.num_cameras, 3, h, w, generator=g),
        intrinsics=K.expand(B, -1, -1, -1).clone(),
        cam_to_ego=C2E.expand(B, -1, -1, -1).clone(),
        lidar_to_ego=L.expand(B, -1, -1).clone(),
        history_actions=actions(H - 1),
        future_actions=actions(F),
        future_points=fp,
        future_valid=fv,
        history_points=hp,
        history_valid=hv,
    )

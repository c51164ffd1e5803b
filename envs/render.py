"""Render modes of the driving envs.

- ``"rgb_array"``: `render_bev`, a top-down picture `[H, W, 3]` uint8 of the
  current cloud (coloured by height, viridis) with the ego box in red, x
  (forward) pointing up, y (left) pointing left, +-51.2 m. Pure numpy, so it is
  cheap and deterministic.
- ``"rerun"``: `RerunHook` logs every rendered step through
  `vidar_world.viz.rerun_log.RerunLogger.log_step` (cloud, ego pose, reward and
  its terms, imagined occupancy) and returns ``None``. The sink is chosen with
  the env keyword ``rerun={"sink": "file", "path": "out/run.rrd"}`` (any
  `RerunLogger.open` argument); default: a file under ``out/rerun/``.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .rewards import EgoFootprint

_VIRIDIS = None


def _colormap() -> np.ndarray:
    global _VIRIDIS
    if _VIRIDIS is None:
        from matplotlib import colormaps

        _VIRIDIS = (colormaps["viridis"](np.linspace(0, 1, 256))[:, :3] * 255).astype(np.uint8)
    return _VIRIDIS


def render_bev(obs: dict, lidar_to_ego: np.ndarray, *, size: int = 256, extent: float = 51.2,
               z_range: tuple[float, float] = (-3.0, 3.0), title: str | None = None) -> np.ndarray:
    """Observation -> BEV picture `[size, size, 3]` uint8 (see the module docstring). `title` is ignored (no text)."""
    img = np.full((size, size, 3), 24, np.uint8)
    # range rings every 10 m, so distances can be read off the picture
    yy, xx = np.mgrid[0:size, 0:size]
    r = np.hypot(yy - size / 2 + 0.5, xx - size / 2 + 0.5) * (2 * extent / size)
    img[np.abs(r - np.round(r / 10.0) * 10.0) < extent / size] = 48
    p = np.asarray(obs["points"], dtype=np.float64).reshape(-1, 3)[np.asarray(obs["valid"]).astype(bool)]
    t = np.asarray(lidar_to_ego, dtype=np.float64)[:3, 3]
    p = p + t  # draw in the ego frame
    row = np.floor((extent - p[:, 0]) / (2 * extent) * size).astype(np.int64)
    col = np.floor((extent - p[:, 1]) / (2 * extent) * size).astype(np.int64)
    keep = (row >= 0) & (row < size) & (col >= 0) & (col < size)
    z = np.clip((p[keep, 2] - z_range[0]) / (z_range[1] - z_range[0]), 0, 1)
    order = np.argsort(z)  # higher points drawn last
    img[row[keep][order], col[keep][order]] = _colormap()[(z[order] * 255).astype(np.int64)]
    fp = EgoFootprint()
    r0 = int(np.floor((extent - fp.x_max) / (2 * extent) * size))
    r1 = int(np.ceil((extent - fp.x_min) / (2 * extent) * size))
    c0 = int(np.floor((extent - fp.half_width) / (2 * extent) * size))
    c1 = int(np.ceil((extent + fp.half_width) / (2 * extent) * size))
    img[r0:r1, c0:c1] = (220, 40, 40)
    return img


class RerunHook:
    """`render_mode="rerun"`: log each rendered step to a Rerun recording (kept small on purpose)."""

    def __init__(self, options: dict | None, grid=None):
        try:
            from vidar_world.viz import rerun_log
        except ImportError as e:  # the viz module or rerun-sdk is missing
            raise ValueError(f"render_mode='rerun' needs vidar_world.viz.rerun_log and rerun-sdk: {e}") from None
        opts = dict(options or {})
        opts.setdefault("sink", "file")
        if opts["sink"] == "file" and opts.get("path") is None:
            opts["path"] = Path("out") / "rerun" / f"env_{os.getpid()}_{id(self):x}.rrd"
        if grid is not None:
            opts.setdefault("grid", grid)
        self._rerun_log = rerun_log
        self._opts = opts
        self.logger = None
        self._offset = 0  # steps of earlier episodes, so the `step` timeline keeps growing
        self._last = -1

    def new_episode(self) -> None:
        self._offset = self._last + 1

    def log(self, env, row: int = 0) -> None:
        core = env.core
        if self.logger is None:
            # Clouds are in the LiDAR frame: give the logger the mount so they sit on the sensor, not the axle.
            self.logger = self._rerun_log.RerunLogger.open(lidar_to_ego=core.sim.lidar_to_ego, **self._opts)
        obs, info = core.last_obs[row], core.last_info[row]
        step = self._offset + int(core.t[row])
        # imagined steps are "pred"; the observed sweep of a reset and SynthTown's ray casts are "true"
        key = "pred" if core.sim.imagined and core.t[row] > 0 else "true"
        scalars = {k: v for k, v in info.items() if k in ("progress", "collision_penalty", "collision_prob")}
        occ = core.last_occupancy[row]
        self.logger.log_step(
            step, **{f"{key}_points": obs["points"].reshape(-1, 3), f"{key}_valid": obs["valid"].astype(bool)},
            ego_pose=core.poses[row], reward=float(core.last_reward[row]) if core.t[row] > 0 else None,
            occupancy=None if occ is None else occ.detach().cpu().numpy(), scalars=scalars,
        )
        self._last = step

    def close(self) -> None:
        if self.logger is not None:
            self.logger.close()
            self.logger = None

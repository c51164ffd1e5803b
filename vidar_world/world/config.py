"""SynthTown configuration: plain dataclasses, validated on construction.

Build from a dict with `config_utils.from_dict(WorldConfig, {...})`: unknown keys
raise `ValueError` naming them; bad values (negative resolution, empty FOV, ...)
raise `ValueError` naming the field.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from vidar_world.config_utils import from_dict


def _positive(where: str, **values) -> None:
    for name, v in values.items():
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not v > 0:
            raise ValueError(f"{where}.{name} must be a positive number, got {v!r}")


def _positive_int(where: str, **values) -> None:
    for name, v in values.items():
        if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
            raise ValueError(f"{where}.{name} must be a positive integer, got {v!r}")


@dataclass
class CameraConfig:
    """Six pinhole cameras in a nuScenes-like ring (OpenCV camera frames)."""

    height: int = 64  # image rows
    width: int = 112  # image columns
    fov_deg: float = 70.0  # horizontal FOV of the five non-back cameras
    back_fov_deg: float = 110.0  # horizontal FOV of CAM_BACK (wider, as nuScenes)
    mount_height: float = 1.6  # metres above the ground (ego z = 0 is the ground)

    def __post_init__(self):
        _positive_int("CameraConfig", height=self.height, width=self.width)
        _positive("CameraConfig", fov_deg=self.fov_deg, back_fov_deg=self.back_fov_deg, mount_height=self.mount_height)
        for name in ("fov_deg", "back_fov_deg"):
            if getattr(self, name) >= 170.0:
                raise ValueError(f"CameraConfig.{name} must be below 170 degrees for a pinhole camera, got {getattr(self, name)}")


@dataclass
class LidarConfig:
    """A spinning multi-beam LiDAR, beams evenly spaced in elevation."""

    beams: int = 32
    azimuths: int = 512  # rays per beam per revolution
    elev_min_deg: float = -30.67
    elev_max_deg: float = 10.67
    max_range: float = 70.0
    mount: tuple = (0.9, 0.0, 1.8)  # lidar_to_ego translation (x, y, z), no rotation

    def __post_init__(self):
        _positive_int("LidarConfig", beams=self.beams, azimuths=self.azimuths)
        _positive("LidarConfig", max_range=self.max_range)
        if not self.elev_min_deg < self.elev_max_deg:
            raise ValueError(f"LidarConfig: elev_min_deg {self.elev_min_deg} must be below elev_max_deg {self.elev_max_deg}")
        if not (-90 < self.elev_min_deg and self.elev_max_deg < 90):
            raise ValueError(f"LidarConfig: elevations must lie in (-90, 90) degrees, got [{self.elev_min_deg}, {self.elev_max_deg}]")
        self.mount = tuple(float(v) for v in self.mount)
        if len(self.mount) != 3:
            raise ValueError(f"LidarConfig.mount must be (x, y, z), got {self.mount}")
        if self.mount[2] <= 0:
            raise ValueError(f"LidarConfig.mount z must be above the ground, got {self.mount[2]}")


@dataclass
class TownConfig:
    """Procedural town: a jittered grid of roads with blocks between them."""

    grid: int = 5  # intersections per axis (grid x grid)
    block_min: float = 55.0  # distance between neighbouring road centrelines, metres
    block_max: float = 90.0
    lanes: int = 2  # driving lanes per direction
    lane_width: float = 3.5
    parking_width: float = 2.4  # parking strip along each curb
    sidewalk_width: float = 3.0
    curb_height: float = 0.15
    moving_cars: int = 40
    parked_car_prob: float = 0.35  # chance per parking slot
    trees_per_100m: float = 4.0  # along sidewalks
    poles_per_100m: float = 3.0
    time_span: float = 60.0  # clip start times are drawn from [0, time_span) seconds

    def __post_init__(self):
        _positive_int("TownConfig", grid=self.grid, lanes=self.lanes)
        if self.grid < 2:
            raise ValueError(f"TownConfig.grid must be at least 2, got {self.grid}")
        _positive(
            "TownConfig",
            block_min=self.block_min,
            block_max=self.block_max,
            lane_width=self.lane_width,
            sidewalk_width=self.sidewalk_width,
            curb_height=self.curb_height,
            time_span=self.time_span,
        )
        if self.block_max < self.block_min:
            raise ValueError(f"TownConfig: block_max {self.block_max} < block_min {self.block_min}")
        road_width = 2 * (self.lanes * self.lane_width + self.parking_width)
        if self.block_min < road_width + 2 * self.sidewalk_width + 10:
            raise ValueError(f"TownConfig.block_min {self.block_min} too small for roads {road_width} m wide plus sidewalks")
        for name in ("moving_cars", "parking_width"):
            if getattr(self, name) < 0:
                raise ValueError(f"TownConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("parked_car_prob",):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"TownConfig.{name} must lie in [0, 1], got {getattr(self, name)}")
        for name in ("trees_per_100m", "poles_per_100m"):
            if getattr(self, name) < 0:
                raise ValueError(f"TownConfig.{name} must be >= 0, got {getattr(self, name)}")


@dataclass
class WorldConfig:
    camera: CameraConfig = field(default_factory=CameraConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    town: TownConfig = field(default_factory=TownConfig)
    num_history: int = 2  # frames with cameras (1 s at 2 Hz)
    num_future: int = 6  # LiDAR-only future frames (3 s)
    clips_per_town: int = 16  # SynthTownDataset draws this many clips from each town seed

    def __post_init__(self):
        for name, cls in (("camera", CameraConfig), ("lidar", LidarConfig), ("town", TownConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ValueError(f"WorldConfig.{name} must be a {cls.__name__}, got {type(getattr(self, name)).__name__}")
        _positive_int("WorldConfig", num_history=self.num_history, clips_per_town=self.clips_per_town)
        if not isinstance(self.num_future, int) or self.num_future < 0:
            raise ValueError(f"WorldConfig.num_future must be an integer >= 0, got {self.num_future!r}")


def load_world_config(spec: str | None) -> WorldConfig:
    """`None` -> defaults; a JSON file path or an inline JSON object -> `from_dict(WorldConfig, ...)`."""
    if spec is None:
        return WorldConfig()
    text = Path(spec).read_text() if not spec.lstrip().startswith("{") else spec
    return from_dict(WorldConfig, json.loads(text))

"""SynthTown, the procedural ground-truth world.

Modules: `config` (WorldConfig), `town` (road grid + static mesh), `routes` (lane-level
paths), `actors` (moving cars), `ego` (kinematic ego + driving policy, footprint),
`sensors` (cameras, LiDAR, embree ray casting), `shading` (camera colours),
`synthtown` (the `SynthTown` class), `demo` (the `world-demo` command).
"""
from vidar_world.world.config import CameraConfig, LidarConfig, TownConfig, WorldConfig  # noqa: F401


def __getattr__(name):
    # `SynthTown` imports embree; load it only when asked for
    if name == "SynthTown":
        from vidar_world.world.synthtown import SynthTown

        return SynthTown
    raise AttributeError(f"module 'vidar_world.world' has no attribute {name!r}")

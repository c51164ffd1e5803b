"""The ViDAR model: `ViDAR`, `BEVState`, `ModelConfig`, `preset`."""
from vidar_world.model.config import ModelConfig, preset  # noqa: F401
from vidar_world.model.vidar import BEVState, ViDAR  # noqa: F401

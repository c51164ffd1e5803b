"""vidar-world: ViDAR visual point-cloud forecasting as a gymnasium world model.

`import vidar_world` registers the gymnasium ids `ViDAR-Imagine-v0` and
`SynthTown-v0` (gymnasium 1.x has no plugin hook; `gym.make("vidar_world:ViDAR-Imagine-v0")`
imports this module for you).
"""
__version__ = "0.1.0"

from vidar_world.geometry import ForecastGrid  # noqa: E402,F401


def load_pretrained(path=None, device="cpu"):
    """The shipped default ViDAR world model (`vidar_world/assets/vidar_default.pt`), in eval mode, no network."""
    from vidar_world.checkpoints import load_pretrained as _load  # lazy: `import vidar_world` stays light

    return _load(path, device)

# gymnasium ids ViDAR-Imagine-v0 and SynthTown-v0 (entry_point + vector_entry_point), see envs/__init__.py
from vidar_world.envs import register_envs as _register_envs  # noqa: E402

_register_envs()

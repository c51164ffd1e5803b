"""Gymnasium environments (installed as vidar_world.envs).

- ``ViDAR-Imagine-v0`` (`imagine.ImagineEnv`): the ViDAR model imagines the LiDAR of every step.
- ``SynthTown-v0`` (`synthtown_env.SynthTownEnv`): the same spaces, ground truth by ray casting.
- `vector.DrivingVectorEnv`: N envs in one batched forward (``gym.make_vec``).
- `sb3.SB3VecEnv`: a stable-baselines3 ``VecEnv`` over it.
- `wrappers`: kinematic (speed, steering) and discrete left / straight / right actions.
- `imagine.branch_rollout`: K action sequences from one encoded state, for planners.
- `spaces` (action mapping, out-of-bounds policy, observation), `rewards` (pluggable
  reward / termination), `readout` (the rig's batched ray read-out), `render`.

Registration lives in `vidar_world/__init__.py` (``import vidar_world``).
"""
IMAGINE_ID = "ViDAR-Imagine-v0"
SYNTHTOWN_ID = "SynthTown-v0"


def register_envs() -> None:
    """Register both ids with gymnasium (idempotent)."""
    import gymnasium as gym

    for env_id, entry, vec in (
        (IMAGINE_ID, "vidar_world.envs.imagine:ImagineEnv", "vidar_world.envs.vector:imagine_vector_entry_point"),
        (SYNTHTOWN_ID, "vidar_world.envs.synthtown_env:SynthTownEnv", "vidar_world.envs.vector:synthtown_vector_entry_point"),
    ):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry, vector_entry_point=vec, disable_env_checker=False)

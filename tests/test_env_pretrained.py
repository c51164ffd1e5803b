"""The shipped checkpoint behind ViDAR-Imagine-v0: on logged actions its clouds are close to SynthTown-v0's.

Skipped only when the asset file is absent. The bound is loose on purpose:
measured on this 2-core CPU, a randomly initialised "cpu" preset model scores a
mean squared Chamfer distance of 12-17 m^2 over 0.5-3 s on these scenes and the
learning-free ground-plane prior 3-5 m^2, the shipped checkpoint 1.78 m^2 (per step
1.3-3.6); the paper's model on nuScenes 1.1-2.0 m^2. The bound asks for better than the prior.
"""
import gymnasium as gym
import numpy as np
import pytest

import vidar_world
from vidar_world.checkpoints import DEFAULT_CHECKPOINT
from vidar_world.envs.core import get_world
from vidar_world.metrics import chamfer_distance

pytestmark = pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(), reason=f"shipped checkpoint {DEFAULT_CHECKPOINT} absent")

MEAN_CD_BOUND = 3.0  # m^2, mean over 2 scenes x 6 steps: below the ground-plane prior's 3-5


def test_imagined_clouds_close_to_synthtown_on_logged_actions():
    im = gym.make("ViDAR-Imagine-v0", action_mode="ego_motion", horizon=6)  # default model: load_pretrained()
    world_config = im.unwrapped.core.world_config
    tr = gym.make("SynthTown-v0", world_config=world_config, action_mode="ego_motion", horizon=6)
    grid = im.unwrapped.model.config.grid
    cds = []
    for seed in (0, 1):
        _, info = im.reset(seed=seed)
        _, info_t = tr.reset(seed=seed)
        assert (info["town_seed"], info["scene_index"]) == (info_t["town_seed"], info_t["scene_index"])
        clip = get_world(info["town_seed"], world_config).clip(info["scene_index"], num_future=6)
        for k in range(6):
            pred, *_ = im.step(clip.future_actions[k])
            true, *_ = tr.step(clip.future_actions[k])
            assert pred["valid"].mean() > 0.2, "the imagined cloud is nearly empty"
            cd = chamfer_distance(pred["points"][pred["valid"] == 1], true["points"][true["valid"] == 1], grid)
            assert np.isfinite(cd)
            cds.append(cd)
    assert float(np.mean(cds)) < MEAN_CD_BOUND, f"mean Chamfer {np.mean(cds):.2f} m^2 per step: {np.round(cds, 2)}"
    assert isinstance(vidar_world.load_pretrained(), type(im.unwrapped.model))

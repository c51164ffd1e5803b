"""Issue 13, envs: bad input that went on silently or failed unclearly.

Each test reproduces one reported case (the files' and CLI's cases are in
test_bad_input_files.py); docs/errors.md lists what each kind of bad input gets now.
"""
import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch

import vidar_world  # noqa: F401  (registers the ids)
from vidar_world.envs import rewards as R
from vidar_world.envs.imagine import branch_rollout
from vidar_world.envs.wrappers import DiscreteAction, KinematicAction
from vidar_world.geometry import EGO_MOTION_HIGH

TOWN = (1_000_000,)
WC = {"camera": {"height": 32, "width": 48}, "lidar": {"beams": 8, "azimuths": 32}}


def make_imagine(model, **kw):
    return gym.make("ViDAR-Imagine-v0", model=model, **{"world_config": WC, "town_seeds": TOWN, "horizon": 2, **kw})


def make_truth(**kw):
    return gym.make("SynthTown-v0", **{"world_config": WC, "town_seeds": TOWN, "horizon": 2, **kw})


# ----------------------------------------------------------------------------- item 5: list seeds in make_vec


@pytest.mark.parametrize("env_id", ["ViDAR-Imagine-v0", "SynthTown-v0"])
def test_make_vec_reset_accepts_a_list_of_seeds(model, env_id):
    extra = {"model": model} if env_id.startswith("ViDAR") else {}
    venv = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point", world_config=WC,
                        town_seeds=(1_000_000, 1_000_001), horizon=2, **extra)
    obs_l, info_l = venv.reset(seed=[1, 2, 3])
    obs_i, info_i = venv.reset(seed=1)  # int seed: rows get 1, 2, 3
    for k in ("town_seed", "scene_index"):
        assert info_l[k].tolist() == info_i[k].tolist()
    np.testing.assert_allclose(obs_l["points"], obs_i["points"], atol=1e-5)
    _, info_m = venv.reset(seed=np.array([7, 8, 9]))
    _, info_n = venv.reset(seed=[None, 2, None])  # row 1 reseeded with 2, like row 1 of seed=[1, 2, 3]
    assert info_n["scene_index"][1] == info_l["scene_index"][1] and info_n["town_seed"][1] == info_l["town_seed"][1]
    assert info_m["scene_index"].shape == (3,)
    with pytest.raises(ValueError, match="expected 3 seeds"):
        venv.reset(seed=[1, 2])
    with pytest.raises(ValueError, match=r"seed\[1\]"):
        venv.reset(seed=[1, "x", 3])
    venv.close()


# ----------------------------------------------------------------------------- item 9: episode end, clipping, dtypes


@pytest.mark.parametrize("make", ["imagine", "truth"])
def test_step_after_the_episode_ended_raises(model, make):
    # horizon 2: truncated after step 2; a termination_fn that always fires: terminated after step 1
    for term, steps, ends in ((R.never_terminate, 2, (False, True)), (lambda ctx: True, 1, (True, False))):
        env = make_imagine(model, termination_fn=term) if make == "imagine" else make_truth(termination_fn=term)
        env.reset(seed=0)
        for _ in range(steps):
            _, _, te, tr, _ = env.step(np.zeros(3, np.float32))
        assert (te, tr) == ends
        with pytest.raises(RuntimeError, match=r"episode ended.*reset\(\)"):
            env.step(np.zeros(3, np.float32))
        assert int(env.unwrapped.core.t[0]) == steps  # nothing advanced
        env.reset()
        env.step(np.zeros(3, np.float32))  # a reset starts a fresh episode


def test_branch_rollout_clips_actions_like_the_env(model):
    env = make_imagine(model, action_mode="ego_motion", horizon=4, termination_fn=R.never_terminate)
    env.reset(seed=1)
    state = env.unwrapped.state
    dirs = env.unwrapped.core.sim.directions
    wild = torch.tensor([[[1000.0, 0.0, 0.0], [4.0, -50.0, 3.0]]])
    tame = torch.tensor([[[EGO_MOTION_HIGH[0], 0.0, 0.0], [4.0, -2.0, 0.8]]])
    out = branch_rollout(model, state, wild, directions=dirs)
    ref = branch_rollout(model, state, tame, directions=dirs)
    torch.testing.assert_close(out["rewards"], ref["rewards"])
    torch.testing.assert_close(out["points"], ref["points"])
    assert out["action_clipped"].tolist() == [[True, True]] and ref["action_clipped"].tolist() == [[False, False]]
    for t in range(2):  # and the env, given the same wild actions, scores what branch_rollout scores
        _, r, _, _, info = env.step(wild[0, t].numpy())
        assert info["action_clipped"] and float(out["rewards"][0, t]) == pytest.approx(r, abs=1e-5)
    with torch.no_grad():
        custom = branch_rollout(model, state, wild, directions=dirs, reward_fn=lambda ctx: (float(ctx.ego_motion[0]), {}))
    assert custom["rewards"][0].tolist() == pytest.approx([EGO_MOTION_HIGH[0], 4.0])


def test_kinematic_action_keeps_the_action_clipped_flag():
    env = KinematicAction(make_truth(action_mode="ego_motion", horizon=10))
    env.reset(seed=0)
    assert env.step(np.array([0.0, 0.0]))[4]["action_clipped"] is False
    assert env.step(np.array([5.0, 0.0]))[4]["action_clipped"] is True  # outside its Box(-1, 1)
    assert env.step(np.array([0.0, -1.5]))[4]["action_clipped"] is True
    fast = KinematicAction(make_truth(horizon=10), max_speed=30.0)  # 30 m/s = 15 m per step > the 10 m bound
    fast.reset(seed=0)
    info = fast.step(np.array([1.0, 0.0]))[4]
    assert info["action_clipped"] is True and info["ego_motion"][0] == pytest.approx(EGO_MOTION_HIGH[0])
    assert fast.step(np.array([-0.5, 0.0]))[4]["action_clipped"] is False
    phys = KinematicAction(make_truth(horizon=10), normalized=False)
    phys.reset(seed=0)
    assert phys.step(np.array([25.0, 0.0]))[4]["action_clipped"] is True
    assert phys.step(np.array([10.0, 0.1]))[4]["action_clipped"] is False
    disc = DiscreteAction(make_truth(horizon=10), speed=40.0)
    disc.reset(seed=0)
    assert disc.step(1)[4]["action_clipped"] is True


@pytest.mark.parametrize("bad, match", [
    (np.array([0.1 + 1j, 0, 0]), "complex"), (np.array([True, False, True]), "bool"), ([1j, 0, 0], "complex"),
])
def test_complex_and_bool_actions_are_refused(model, bad, match):
    env = make_imagine(model)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.unwrapped.step(bad)
    venv = gym.make_vec("SynthTown-v0", num_envs=2, world_config=WC, town_seeds=TOWN, horizon=2)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        venv.step(np.stack([np.asarray(bad)] * 2))
    with pytest.raises(ValueError, match=match):
        branch_rollout(model, env.unwrapped.state, np.asarray(bad)[None, None])
    kin = KinematicAction(make_truth())
    kin.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        kin.step(np.asarray(bad)[:2])


# ----------------------------------------------------------------------------- item 10: unclear messages


def test_pickle_and_deepcopy_of_an_env_give_a_clear_error(model):
    for env in (make_imagine(model), make_truth(),
                gym.make_vec("SynthTown-v0", num_envs=2, world_config=WC, town_seeds=TOWN, horizon=2)):
        env.reset(seed=0)
        for op, target in ((pickle.dumps, env), (copy.deepcopy, env), (copy.copy, env.unwrapped)):
            with pytest.raises(TypeError, match=r"cannot be pickled or copied.*gym\.make"):
                op(target)


def test_all_false_reset_mask_is_a_clear_error(model):
    venv = gym.make_vec("ViDAR-Imagine-v0", num_envs=2, model=model, world_config=WC, town_seeds=TOWN, horizon=2)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="reset_mask.*at least one True"):
        venv.reset(options={"reset_mask": np.zeros(2, bool)})
    _, infos = venv.reset(options={"reset_mask": np.array([False, True])})
    assert infos["_scene_index"].tolist() == [False, True]


def test_branch_rollout_with_no_branch_or_no_step_is_a_clear_error(model):
    env = make_imagine(model)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"K=0"):
        branch_rollout(model, env.unwrapped.state, torch.zeros(0, 2, 3))
    with pytest.raises(ValueError, match=r"T=0"):
        branch_rollout(model, env.unwrapped.state, torch.zeros(2, 0, 3))


@pytest.mark.parametrize("seeds", [("abc",), (1.5,), 7, (None,), (True,)])
def test_bad_town_seeds_are_a_clear_error(seeds):
    with pytest.raises(ValueError, match="town_seeds"):
        make_truth(town_seeds=seeds)

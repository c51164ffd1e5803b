"""The batched vector envs (gym.make_vec, vector_entry_point), autoreset modes, and the stable-baselines3 adapter."""
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode

import vidar_world  # noqa: F401
from vidar_world.envs.sb3 import SB3VecEnv, make_sb3_vec_env
from vidar_world.envs.vector import DrivingVectorEnv

TOWN = (1_000_000,)
WC = {"camera": {"height": 32, "width": 48}, "lidar": {"beams": 8, "azimuths": 32}}




def kw(**extra):
    return {"world_config": WC, "town_seeds": TOWN, "horizon": 2, **extra}


def actions_for(n, steps, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (steps, n, 3)).astype(np.float32)


def run_singles(env_id, n, seed, acts, **k):
    """N single envs, env i reset with seed + i, reset again (no seed) when an episode ends: NEXT_STEP by hand."""
    envs = [gym.make(env_id, **k) for _ in range(n)]
    obs = [e.reset(seed=seed + i)[0] for i, e in enumerate(envs)]
    out = [(np.stack([o["points"] for o in obs]), np.zeros(n))]
    done = [False] * n
    for a in acts:
        pts, rew = [], []
        for i, e in enumerate(envs):
            if done[i]:
                o, _ = e.reset()
                r, done[i] = 0.0, False
            else:
                o, r, te, tr, _ = e.step(a[i])
                done[i] = te or tr
            pts.append(o["points"])
            rew.append(r)
        out.append((np.stack(pts), np.array(rew)))
    return out


def run_vector(env_id, n, seed, acts, **k):
    venv = gym.make_vec(env_id, num_envs=n, **k)
    obs, _ = venv.reset(seed=seed)
    out = [(obs["points"], np.zeros(n))]
    for a in acts:
        obs, r, te, tr, _ = venv.step(a)
        out.append((obs["points"], r))
    return out


def test_make_vec_uses_the_vector_entry_point(model):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        venv = gym.make_vec("ViDAR-Imagine-v0", num_envs=3, model=model, **kw())
    assert isinstance(venv.unwrapped, DrivingVectorEnv)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert venv.observation_space["points"].shape == (3, 256, 3) and venv.action_space.shape == (3, 3)
    obs, infos = venv.reset(seed=0)
    assert venv.observation_space.contains(obs)
    assert infos["scene_index"].shape == (3,) and infos["_scene_index"].all()


def test_batched_imagination_equals_n_single_envs(model):
    n, acts = 4, actions_for(4, 5)  # horizon 2: episodes end and autoreset inside the run
    singles = run_singles("ViDAR-Imagine-v0", n, 10, acts, model=model, **kw())
    batched = run_vector("ViDAR-Imagine-v0", n, 10, acts, model=model, **kw())
    for (p1, r1), (p2, r2) in zip(singles, batched):
        # one batched forward vs N forwards of batch 1: equal up to float round-off
        close = np.isclose(p1, p2, atol=1e-3).all(-1)
        assert close.mean() > 0.99
        np.testing.assert_allclose(r1, r2, atol=1e-5)


def test_batched_truth_equals_n_single_envs():
    n, acts = 3, actions_for(3, 4, seed=1)
    singles = run_singles("SynthTown-v0", n, 3, acts, **kw())
    batched = run_vector("SynthTown-v0", n, 3, acts, **kw())
    for (p1, r1), (p2, r2) in zip(singles, batched):
        np.testing.assert_array_equal(p1, p2)
        np.testing.assert_array_equal(r1, r2)


def test_next_step_autoreset_ignores_the_action_of_the_reset_step(model):
    venv = gym.make_vec("ViDAR-Imagine-v0", num_envs=2, model=model, **kw(horizon=1))
    venv.reset(seed=0)
    _, _, _, tr, _ = venv.step(np.zeros((2, 3), np.float32))
    assert tr.all()
    obs, r, te, tr, infos = venv.step(np.full((2, 3), 5.0, np.float32))  # these rows reset: action ignored
    assert (r == 0).all() and not te.any() and not tr.any()
    assert infos["_scene_index"].all() and "step" not in infos  # reset infos, not step infos


def test_same_step_and_disabled_modes(model):
    venv = gym.make_vec("SynthTown-v0", num_envs=2, autoreset_mode=AutoresetMode.SAME_STEP, **kw(horizon=1))
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    venv.reset(seed=0)
    obs, r, te, tr, infos = venv.step(np.zeros((2, 3), np.float32))
    assert tr.all() and infos["_final_obs"].all()
    assert infos["final_obs"][0]["points"].shape == (256, 3)
    assert infos["final_info"]["step"].tolist() == [1, 1]
    venv = gym.make_vec("SynthTown-v0", num_envs=2, autoreset_mode="Disabled", **kw(horizon=1))
    o0, _ = venv.reset(seed=0)
    o1, *_ = venv.step(np.zeros((2, 3), np.float32))
    o2, infos = venv.reset(options={"reset_mask": np.array([False, True])})
    np.testing.assert_array_equal(o2["points"][0], o1["points"][0])  # row 0 untouched
    assert infos["_scene_index"].tolist() == [False, True]


def test_vector_bad_input(model):
    venv = gym.make_vec("ViDAR-Imagine-v0", num_envs=2, model=model, **kw())
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros((2, 3)))
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        venv.step(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        venv.step(np.array([[0, 0, 0], [np.inf, 0, 0]]))
    with pytest.raises(ValueError, match="autoreset_mode"):
        gym.make_vec("SynthTown-v0", num_envs=2, autoreset_mode="sometimes", **kw())


def test_sb3_vec_env_and_a_short_ppo_run(model):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env.util import obs_space_info  # noqa: F401  (sb3 importable)

    venv = make_sb3_vec_env("ViDAR-Imagine-v0", num_envs=4, model=model, **kw())
    assert isinstance(venv, SB3VecEnv) and venv.num_envs == 4
    venv.seed(0)
    obs = venv.reset()
    assert obs["points"].shape == (4, 256 * 3)
    obs, rew, done, infos = venv.step(np.zeros((4, 3), np.float32))
    obs, rew, done, infos = venv.step(np.zeros((4, 3), np.float32))
    assert done.all() and rew.dtype == np.float32
    assert all("terminal_observation" in i and i["TimeLimit.truncated"] for i in infos)
    torch.manual_seed(0)
    agent = PPO("MultiInputPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu",
                policy_kwargs={"net_arch": [32]})
    agent.learn(total_timesteps=256)  # 2 rollouts x 32 steps x 4 envs
    assert agent.num_timesteps >= 256
    action, _ = agent.predict(venv.reset(), deterministic=True)
    assert action.shape == (4, 3)


def test_vector_render_and_shared_attributes(model):
    venv = gym.make_vec("SynthTown-v0", num_envs=2, render_mode="rgb_array", **kw())
    venv.reset(seed=0)
    frames = venv.render()
    assert len(frames) == 2 and frames[0].shape == (256, 256, 3) and frames[0].dtype == np.uint8
    sb3 = SB3VecEnv(venv.unwrapped)
    assert sb3.get_attr("horizon") == [2, 2] and sb3.env_is_wrapped(gym.Wrapper) == [False, False]
    assert len(sb3.get_images()) == 2
    with pytest.raises(ValueError, match="DrivingVectorEnv"):
        SB3VecEnv(gym.make("SynthTown-v0", **kw()))


def test_vector_reset_with_mixed_history_clips(model):
    """Rows may get caller clips of another history length or with futures: encoded per group, in row order."""
    venv = gym.make_vec("ViDAR-Imagine-v0", num_envs=3, model=model, **kw())
    world = vidar_world.envs.core.get_world(TOWN[0], venv.unwrapped.core.world_config)
    long_clip = world.clip(2, num_history=3, num_future=2)
    obs, infos = venv.reset(seed=0, options={"history": [None, long_clip, None]})
    single = gym.make("ViDAR-Imagine-v0", model=model, **kw())
    o1, _ = single.reset(options={"history": long_clip})
    np.testing.assert_array_equal(obs["points"][1], o1["points"])
    a = np.tile(np.array([0.2, 0.0, 0.0], np.float32), (3, 1))
    obs, *_ = venv.step(a)
    o1, *_ = single.step(a[1])
    np.testing.assert_allclose(obs["points"][1], o1["points"], atol=1e-4)
    o0, _ = single.reset(seed=0)
    assert infos["scene_index"][0] == single.unwrapped.core.last_info[0]["scene_index"]


def test_batched_observed_collisions_equal_n_single_envs(model):
    """`observed_collisions` ("moving" = True, and "still") in the vector env, with autoresets inside the run: each
    row's flag (here only the sweeps can raise it: the model's threshold is never reached) is the single env's of
    the same seed."""
    n, acts = 4, np.tile(np.array([[0.7, 0.0, -1.0]], np.float32), (6, 4, 1))  # 8.2 m a step, turning hard right
    for mode in (True, "still"):
        k = kw(observed_collisions=mode, collision_threshold=1 - 1e-6, world_config={**WC, "lidar": {"beams": 16, "azimuths": 128}})
        singles = run_singles("ViDAR-Imagine-v0", n, 3, acts, model=model, **k)  # seed 4 turns into a facade
        batched = run_vector("ViDAR-Imagine-v0", n, 3, acts, model=model, **k)
        penalties = sum(int((r < 0).sum()) for _, r in singles)
        assert penalties >= 1, mode  # some drive runs into what its history's sweeps saw
        for (_, r1), (_, r2) in zip(singles, batched):
            np.testing.assert_allclose(r1, r2, atol=1e-5)

"""ViDAR-Imagine-v0 and SynthTown-v0 as single envs: checkers, determinism, actions, bad input, rewards, render.

A tiny randomly initialised model and a small rig (8 x 32 rays) keep this fast;
the shipped checkpoint is exercised in test_env_pretrained.py.
"""
import dataclasses
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import vidar_world  # noqa: F401  (registers the ids)
from vidar_world.envs import rewards as R
from vidar_world.envs import spaces as S
from vidar_world.envs.imagine import branch_rollout, resample_to_rig
from vidar_world.envs.wrappers import DiscreteAction, KinematicAction, arc_motion
from vidar_world.geometry import EGO_MOTION_HIGH, EGO_MOTION_LOW, ForecastGrid

TOWN = (1_000_000,)
WC = {"camera": {"height": 32, "width": 48}, "lidar": {"beams": 8, "azimuths": 32}}




def make_imagine(model, **kw):
    kw = {"world_config": WC, "town_seeds": TOWN, "horizon": 2, **kw}
    return gym.make("ViDAR-Imagine-v0", model=model, **kw)


def make_truth(**kw):
    kw = {"world_config": WC, "town_seeds": TOWN, "horizon": 2, **kw}
    return gym.make("SynthTown-v0", **kw)


def no_warnings():
    ctx = warnings.catch_warnings()
    ctx.__enter__()
    warnings.simplefilter("error")
    return ctx


# ------------------------------------------------------------------ registration and checkers
def test_registered_ids_and_module_form(model):
    assert "ViDAR-Imagine-v0" in gym.registry and "SynthTown-v0" in gym.registry
    spec = gym.spec("ViDAR-Imagine-v0")
    assert spec.vector_entry_point.endswith("imagine_vector_entry_point")
    env = gym.make("vidar_world:SynthTown-v0", world_config=WC, town_seeds=TOWN)
    assert env.unwrapped.spec.id == "SynthTown-v0"


def test_module_form_registers_in_a_fresh_process():
    import subprocess
    import sys

    code = ("import gymnasium as gym; env = gym.make('vidar_world:SynthTown-v0', world_config=%r, town_seeds=%r); "
            "obs, _ = env.reset(seed=0); print(sorted(obs))" % (WC, TOWN))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "range_image" in out.stdout


def test_default_model_is_the_shipped_checkpoint_or_a_clear_error():
    from vidar_world.checkpoints import DEFAULT_CHECKPOINT

    if DEFAULT_CHECKPOINT.is_file():
        pytest.skip("the shipped checkpoint exists (covered by test_env_pretrained.py)")
    with pytest.raises(FileNotFoundError, match="checkpoint"):
        gym.make("ViDAR-Imagine-v0")


@pytest.mark.parametrize("render_mode", [None, "rgb_array", "rerun"])
def test_gymnasium_check_env_imagine(model, tmp_path, render_mode):
    env = make_imagine(model, bev=True, render_mode=render_mode, rerun={"path": str(tmp_path / "c.rrd")})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)  # also re-makes the env in every declared render mode
        env.reset(seed=3)  # the passive checker of gym.make's wrappers must stay silent too
        env.step(env.action_space.sample())
    assert env.unwrapped.spec.make().unwrapped.model is model  # re-made envs share the model, no deep copy
    env.close()


@pytest.mark.parametrize("render_mode", [None, "rgb_array", "rerun"])
def test_gymnasium_check_env_synthtown(tmp_path, render_mode):
    env = make_truth(bev=True, render_mode=render_mode, rerun={"path": str(tmp_path / "t.rrd")})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
        env.reset(seed=3)
        env.step(env.action_space.sample())
    env.close()


def test_sb3_check_env_both(model):
    from stable_baselines3.common.env_checker import check_env as sb3_check

    for env in (make_imagine(model, flat=True), make_truth(flat=True)):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            sb3_check(env.unwrapped)


# ------------------------------------------------------------------ spaces, determinism, same scene
def test_observation_layout(model):
    env = make_imagine(model, bev=True)
    obs, info = env.reset(seed=0)
    assert set(obs) == {"points", "valid", "range_image", "bev"}
    assert obs["points"].shape == (256, 3) and obs["range_image"].shape == (8, 32) and obs["bev"].shape == (16, 16, 1)
    assert env.observation_space.contains(obs)
    # range image = norm of the points, ray b * azimuths + a at [b, a]; invalid rays are zero
    np.testing.assert_allclose(obs["range_image"].ravel(), np.linalg.norm(obs["points"], axis=1), rtol=1e-6)
    assert np.all(obs["points"][obs["valid"] == 0] == 0)
    world = vidar_world.envs.core.get_world(TOWN[0], env.unwrapped.core.world_config)
    np.testing.assert_allclose(env.unwrapped.lidar_to_ego, world.lidar_to_ego)
    obs, *_ = env.step(np.zeros(3, np.float32))
    assert env.observation_space.contains(obs)


def test_same_seed_same_obs_and_rewards(model):
    env = make_imagine(model, horizon=3)
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=7)
        out = [obs]
        for a in ([0.2, 0.0, 0.1], [0.5, -0.2, -0.3]):
            o, r, *_ = env.step(np.array(a, np.float32))
            out += [o, r]
        runs.append(out)
    for x, y in zip(*runs):
        if isinstance(x, dict):
            for k in x:
                np.testing.assert_array_equal(x[k], y[k])
        else:
            assert x == y
    other, info = env.reset(seed=8)
    assert not np.array_equal(other["points"], runs[0][0]["points"])


def test_same_seed_same_scene_in_both_envs(model):
    im, tr = make_imagine(model), make_truth()
    for seed in (0, 5):
        o1, i1 = im.reset(seed=seed)
        o2, i2 = tr.reset(seed=seed)
        assert (i1["town_seed"], i1["scene_index"]) == (i2["town_seed"], i2["scene_index"])
        np.testing.assert_array_equal(o1["points"], o2["points"])  # reset: the observed current sweep
        a = np.array([0.1, 0.05, -0.2], np.float32)
        _, _, _, _, j1 = im.step(a)
        _, _, _, _, j2 = tr.step(a)
        np.testing.assert_allclose(j1["ego_pose"], j2["ego_pose"])
        assert j1["time"] == j2["time"]


def test_synthtown_step_is_the_true_future(model):
    """Logged actions in physical units replay SynthTown's logged future exactly."""
    env = make_truth(action_mode="ego_motion", horizon=3)
    obs, info = env.reset(seed=2)
    world = env.unwrapped.world
    clip = world.clip(info["scene_index"], num_history=2, num_future=3)
    for k in range(3):
        obs, *_ = env.step(clip.future_actions[k])
        np.testing.assert_array_equal(obs["points"], np.where(clip.future_valid[k][:, None], clip.future_points[k], 0))
        np.testing.assert_array_equal(obs["valid"].astype(bool), clip.future_valid[k])


# ------------------------------------------------------------------ actions
def test_action_mapping_is_linear_and_invertible():
    np.testing.assert_allclose(S.normalized_to_ego_motion([-1, -1, -1]), EGO_MOTION_LOW)
    np.testing.assert_allclose(S.normalized_to_ego_motion([1, 1, 1]), EGO_MOTION_HIGH)
    np.testing.assert_allclose(S.normalized_to_ego_motion([0, 0, 0]), (EGO_MOTION_LOW + EGO_MOTION_HIGH) / 2)
    m = np.array([[3.0, -0.5, 0.2], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(S.normalized_to_ego_motion(S.ego_motion_to_normalized(m)), m, atol=1e-12)


@pytest.mark.parametrize("bad, match", [
    (np.zeros(2), "shape"), (np.zeros((1, 3)), "shape"), (np.array([np.nan, 0, 0]), "NaN"),
    (np.array([0, np.inf, 0]), "NaN or infinite"), ("left", "float"),
])
def test_bad_actions_raise(model, bad, match):
    for env in (make_imagine(model), make_truth()):
        env.reset(seed=0)
        with pytest.raises(ValueError, match=match):
            env.unwrapped.step(bad)


def test_out_of_bounds_actions_are_clipped_and_reported(model):
    env = make_imagine(model)
    env.reset(seed=0)
    _, _, _, _, info = env.unwrapped.step(np.array([2.0, -3.0, 0.5]))
    assert info["action_clipped"] is True
    np.testing.assert_allclose(info["action_requested"], [2.0, -3.0, 0.5])
    np.testing.assert_allclose(info["ego_motion"], S.normalized_to_ego_motion([1.0, -1.0, 0.5]))
    _, _, _, _, info = env.unwrapped.step(np.array([0.5, 0.0, 0.0]))
    assert info["action_clipped"] is False
    phys = make_truth(action_mode="ego_motion")
    phys.reset(seed=0)
    _, _, _, _, info = phys.unwrapped.step(np.array([25.0, 0.0, -2.0]))
    assert info["action_clipped"] and np.allclose(info["ego_motion"], [EGO_MOTION_HIGH[0], 0, EGO_MOTION_LOW[2]])
    with pytest.raises(ValueError, match="action_mode"):
        make_truth(action_mode="speed")


def test_step_before_reset_raises(model):
    with pytest.raises(RuntimeError, match="reset"):
        make_imagine(model).unwrapped.step(np.zeros(3))


def test_wrappers_kinematic_and_discrete():
    np.testing.assert_allclose(arc_motion(8.0, 0.0), [4.0, 0.0, 0.0])
    m = arc_motion(8.0, 0.3)
    assert m[2] == pytest.approx(0.3) and m[1] > 0 and np.hypot(m[0], m[1]) < 4.0  # chord shorter than the arc
    env = KinematicAction(make_truth(action_mode="ego_motion"))
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.0, 0.0]))  # 10 m/s, no steering
    np.testing.assert_allclose(info["ego_motion"], [5.0, 0.0, 0.0], atol=1e-6)
    env = DiscreteAction(make_truth(horizon=3))  # normalised base env: the wrapper converts; 3 steps in one episode
    env.reset(seed=0)
    dyaw = [env.step(a)[4]["ego_motion"][2] for a in (0, 1, 2)]
    assert dyaw[0] == pytest.approx(0.25, abs=1e-6) and dyaw[1] == pytest.approx(0, abs=1e-6) and dyaw[2] == pytest.approx(-0.25, abs=1e-6)
    with pytest.raises(ValueError, match="left"):
        env.step(3)


# ------------------------------------------------------------------ history clips in options
def test_history_option_matches_the_seeded_draw(model):
    env = make_imagine(model)
    obs, info = env.reset(seed=4)
    a = np.array([0.3, 0.0, 0.1], np.float32)
    o1, r1, *_ = env.step(a)
    world = vidar_world.envs.core.get_world(info["town_seed"], env.unwrapped.core.world_config)
    clip = world.clip(info["scene_index"], num_history=2, num_future=0)
    obs2, _ = env.reset(options={"history": clip})
    np.testing.assert_array_equal(obs["points"], obs2["points"])
    o2, r2, *_ = env.step(a)
    np.testing.assert_array_equal(o1["points"], o2["points"])
    assert r1 == r2


def test_malformed_history_raises(model):
    env = make_imagine(model)
    env.reset(seed=0)
    world = vidar_world.envs.core.get_world(TOWN[0], env.unwrapped.core.world_config)
    clip = world.clip(1, num_history=2, num_future=0)
    with pytest.raises(ValueError, match="expected a vidar_world.clip.Clip"):
        env.reset(options={"history": {"images": clip.images}})
    with pytest.raises(ValueError, match="Clip.images"):
        env.reset(options={"history": dataclasses.replace(clip, images=clip.images[:, :5])})
    bad = dataclasses.replace(clip, intrinsics=clip.intrinsics.copy())
    bad.intrinsics[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="intrinsics.*NaN"):
        env.reset(options={"history": bad})
    with pytest.raises(ValueError, match="unknown key"):
        env.reset(options={"histroy": clip})
    # another image size is resized to the model's (vidar_world.data.resize)
    big = dataclasses.replace(clip, images=np.repeat(np.repeat(clip.images, 2, axis=2), 2, axis=3))
    big.intrinsics = clip.intrinsics * np.array([2, 2, 1], np.float32)[:, None]
    obs, _ = env.reset(options={"history": big})
    assert env.observation_space.contains(obs)
    # SynthTown-v0 can only continue a SynthTown clip
    tr = make_truth()
    with pytest.raises(ValueError, match="SynthTown clip"):
        tr.reset(options={"history": dataclasses.replace(clip, meta={})})


# ------------------------------------------------------------------ rewards and termination
def test_default_reward_terms_and_predicted_collision(model):
    env = make_imagine(model, action_mode="ego_motion", horizon=3)
    env.reset(seed=0)
    _, r, term, trunc, info = env.step(np.array([6.0, 0.0, 0.0]))
    assert info["progress"] == pytest.approx(0.6)
    assert r == pytest.approx(info["progress"] + info["collision_penalty"])
    assert info["predicted_collision"] == (info["collision_prob"] > 0.5) and term == info["predicted_collision"]
    # a threshold the tiny model always exceeds: every step is a predicted collision
    env = make_imagine(model, action_mode="ego_motion", collision_threshold=1e-6)
    env.reset(seed=0)
    _, r, term, trunc, info = env.step(np.array([6.0, 0.0, 0.0]))
    assert info["predicted_collision"] and term and not trunc
    assert r == pytest.approx(0.6 - 1.0) and info["collision_penalty"] == -1.0


def test_collision_threshold_defaults_to_the_checkpoints(model, monkeypatch):
    """Without `collision_threshold` the env and `branch_rollout` flag a collision where the footprint probability
    exceeds the model's own `ModelConfig.collision_threshold` (tuned per checkpoint); a keyword overrides it."""
    from vidar_world.envs.imagine import branch_rollout

    eager = model
    config = model.config
    monkeypatch.setattr(model, "config", dataclasses.replace(config, collision_threshold=1e-6))  # always exceeded
    env = make_imagine(eager, action_mode="ego_motion")
    env.reset(seed=0)
    _, _, term, _, info = env.step(np.array([6.0, 0.0, 0.0]))
    assert info["predicted_collision"] and term
    env = make_imagine(eager, action_mode="ego_motion", collision_threshold=1 - 1e-6)
    env.reset(seed=0)
    assert not env.step(np.array([6.0, 0.0, 0.0]))[4]["predicted_collision"]
    out = branch_rollout(eager, env.unwrapped.state, np.zeros((2, 2, 3), np.float32))
    assert out["collision"].all() and out["collision_prob"].max() < 1 - 1e-6
    with pytest.raises(ValueError, match="collision_threshold must lie in"):
        dataclasses.replace(config, collision_threshold=1.0)


def test_custom_reward_and_termination(model):
    seen = []

    def reward_fn(ctx: R.StepContext):
        seen.append(ctx)
        return -float(abs(ctx.ego_motion[2])), {"steer_cost": -float(abs(ctx.ego_motion[2]))}

    env = make_imagine(model, action_mode="ego_motion", reward_fn=reward_fn, termination_fn=lambda ctx: ctx.step >= 1)
    env.reset(seed=0)
    _, r, term, trunc, info = env.step(np.array([4.0, 0.0, 0.3]))
    assert r == pytest.approx(-0.3) and info["steer_cost"] == pytest.approx(-0.3) and term and not trunc
    ctx = seen[0]
    assert ctx.imagined and ctx.occupancy.shape == (4, 16, 16) and ctx.points.shape == (256, 3)
    tr = make_truth(reward_fn=reward_fn)
    tr.reset(seed=0)
    tr.step(np.zeros(3))
    assert not seen[-1].imagined and seen[-1].occupancy is None
    with pytest.raises(ValueError, match="callable"):
        make_truth(reward_fn=3)
    bad = make_truth(reward_fn=lambda ctx: 1.0)
    bad.reset(seed=0)
    with pytest.raises(ValueError, match=r"reward_fn must return \(reward, terms dict\)"):
        bad.step(np.zeros(3, np.float32))


def test_horizon_truncates(model):
    env = make_imagine(model, horizon=3, termination_fn=R.never_terminate)
    env.reset(seed=0)
    flags = [env.step(np.zeros(3, np.float32))[3] for _ in range(3)]
    assert flags == [False, False, True]
    with pytest.raises(ValueError, match="horizon"):
        make_truth(horizon=0)


def test_footprint_indices_against_a_slow_reference():
    grid = ForecastGrid(bev_size=16, z_bins=4)
    L = np.eye(4)
    L[:3, 3] = (0.9, 0.0, 1.8)
    fp = R.EgoFootprint()
    got = set(R.footprint_indices(grid, L, fp).tolist())
    want = set()
    for k in range(grid.z_bins):
        zc = grid.z_min + (k + 0.5) * grid.cell_z + 1.8
        for i in range(grid.bev_size):
            for j in range(grid.bev_size):
                x0, y0 = -grid.xy_range + i * grid.cell_xy + 0.9, -grid.xy_range + j * grid.cell_xy
                overlap = x0 < fp.x_max and x0 + grid.cell_xy > fp.x_min and y0 < fp.half_width and y0 + grid.cell_xy > -fp.half_width
                if overlap and fp.z_low <= zc <= fp.z_high + 1e-9:
                    want.add((k * 16 + i) * 16 + j)
    assert got == want and len(got) > 0
    logits = torch.full((2, 4, 16, 16), -5.0)
    logits[1].view(-1)[sorted(got)[0]] = 5.0
    p = R.footprint_occupancy(logits, torch.as_tensor(sorted(got)))
    assert p[0] < 0.01 and p[1] > 0.99


def test_box_occupancy_reads_inside_the_box_only():
    """`box_points` spans the ego box in the LiDAR frame; `box_occupancy` is the max of trilinear reads there
    (held to a loop over the points), so a voxel whose cell the box only grazes weighs less than in the
    cell rule, and one far from the box not at all."""
    from test_raycast import slow_trilinear

    grid = ForecastGrid(bev_size=16, z_bins=4)  # 6.4 m cells: a coarse grid makes the grazed cell obvious
    L = np.eye(4)
    L[:3, 3] = (0.9, 0.0, 1.8)
    fp = R.EgoFootprint()
    pts = R.box_points(L, fp, spacing=0.5)
    ego = pts.astype(np.float64) + L[:3, 3]
    assert np.isclose(ego[:, 0].min(), fp.x_min) and np.isclose(ego[:, 0].max(), fp.x_max)
    assert np.isclose(np.abs(ego[:, 1]).max(), fp.half_width) and np.isclose(ego[:, 2].min(), fp.z_low)
    assert np.isclose(ego[:, 2].max(), fp.z_high)
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 4, 16, 16, generator=g, dtype=torch.float64)
    got = R.box_occupancy(logits, torch.as_tensor(pts), grid)
    want = [1 / (1 + math.exp(-max(slow_trilinear(logits[b], p, grid) for p in pts.astype(np.float64)))) for b in range(2)]
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-6)
    # a high voxel in the cell behind the ego on the default 1.6 m grid: the cell rule counts it in full, though
    # its centre lies 0.55 m behind the box; the box read weighs it by the distance
    full = ForecastGrid()
    rear = torch.full((1, full.z_bins, full.bev_size, full.bev_size), -5.0, dtype=torch.float64)
    x_c = fp.x_min - L[0, 3] - 0.55  # LiDAR frame, the rear cell's centre
    i = int((x_c + full.xy_range) // full.cell_xy)
    assert np.isclose(-full.xy_range + (i + 0.5) * full.cell_xy, x_c)
    j = full.bev_size // 2  # y in [0, 1.6]
    k = int((1.0 - L[2, 3] - full.z_min) // full.cell_z)  # 1 m above the ground
    rear[0, k, i, j] = 5.0
    index = R.footprint_indices(full, L, fp)
    assert (k * full.bev_size + i) * full.bev_size + j in set(index.tolist())
    cells = float(R.footprint_occupancy(rear, torch.as_tensor(index)))
    box = float(R.box_occupancy(rear, torch.as_tensor(R.box_points(L, fp)), full))
    assert cells > 0.99 and box < 0.8
    far = torch.full((1, 4, 16, 16), -5.0, dtype=torch.float64)
    far[0, :, 0, 0] = 5.0  # the grid's corner, ~45 m away
    assert float(R.box_occupancy(far, torch.as_tensor(pts), grid)) < 0.01
    with pytest.raises(ValueError, match="spacing must be positive"):
        R.box_points(L, fp, spacing=0.0)


def test_resample_to_rig_identity_and_foreign_cloud():
    from vidar_world.world.config import LidarConfig
    from vidar_world.world.sensors import LidarRig

    rig = LidarRig(LidarConfig(beams=8, azimuths=32))
    d = rig.directions()
    rng = np.random.default_rng(0)
    r = rng.uniform(2, 40, len(d))
    v = rng.random(len(d)) > 0.2
    pts = (d * r[:, None]).astype(np.float32)
    p2, v2 = resample_to_rig(pts, v, rig)
    np.testing.assert_array_equal(v2, v)
    np.testing.assert_array_equal(p2[v], pts[v])
    # two returns near one ray: the nearer one is kept
    q = np.stack([d[5] * 10.0, d[5] * 3.0]).astype(np.float32)
    p3, v3 = resample_to_rig(q, np.ones(2, bool), rig)
    assert v3.sum() == 1 and v3[5] and np.allclose(p3[5], d[5] * 3.0, atol=1e-5)


# ------------------------------------------------------------------ render and branching
def test_render_rgb_and_rerun(model, tmp_path):
    env = make_imagine(model, render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (256, 256, 3) and img.dtype == np.uint8 and (img[..., 0] > 200).any()  # the red ego box
    path = tmp_path / "env.rrd"
    env = make_imagine(model, render_mode="rerun", rerun={"path": str(path)})
    env.reset(seed=0)
    assert env.render() is None
    env.step(np.zeros(3, np.float32))
    env.render()
    env.close()
    from vidar_world.viz.rerun_log import read_rrd_summary

    summary = read_rrd_summary(path)
    assert any("lidar/pred" in k for k in summary) and any("lidar/true" in k for k in summary)


def test_branch_rollout_matches_stepping_the_env(model):
    env = make_imagine(model, action_mode="ego_motion", horizon=4, termination_fn=R.never_terminate)
    env.reset(seed=1)
    state = env.unwrapped.state
    acts = torch.tensor([[[4.0, 0.0, 0.0], [4.0, 0.0, 0.1]], [[2.0, 0.5, -0.2], [1.0, 0.0, 0.0]], [[8.0, 0, 0], [8.0, 0, 0]]])
    rig_dirs = env.unwrapped.core.sim.directions
    out = branch_rollout(model, state, acts, directions=rig_dirs)
    assert out["points"].shape == (3, 2, 256, 3) and out["valid"].shape == (3, 2, 256)
    assert out["logits"].shape == (3, 2, 4, 16, 16) and out["rewards"].shape == (3, 2)
    for t in range(2):
        obs, r, _, _, info = env.step(acts[1, t].numpy())
        v = out["valid"][1, t].numpy()
        np.testing.assert_array_equal(obs["valid"].astype(bool), v)
        np.testing.assert_allclose(obs["points"][v], out["points"][1, t].numpy()[v], atol=1e-4)
        assert float(out["rewards"][1, t]) == pytest.approx(r, abs=1e-5)
    with pytest.raises(ValueError, match=r"\[K, T, 3\]"):
        branch_rollout(model, state, torch.zeros(3, 3))


def test_rig_readout_equals_the_models_read_out(model):
    from vidar_world.envs.readout import rig_readout
    from vidar_world.world.config import LidarConfig
    from vidar_world.world.sensors import LidarRig

    d = LidarRig(LidarConfig(beams=16, azimuths=64)).directions()
    torch.manual_seed(1)
    logits = torch.randn(3, 4, 16, 16) * 3
    p0, d0, v0 = model.read_out(logits, torch.as_tensor(d, dtype=torch.float32))
    ro = rig_readout(d, model.config.grid, model.config.ray_step)
    p1, d1, v1 = ro(logits)
    assert (v0 == v1).float().mean() > 0.999 and v0.any() and not v0.all()
    same = torch.isclose(d0, d1, atol=1e-4)
    assert same.float().mean() > 0.999
    torch.testing.assert_close(p1[same], p0[same], atol=1e-4, rtol=1e-5)
    assert rig_readout(d, model.config.grid, model.config.ray_step) is ro  # cached per rig
    with pytest.raises(ValueError, match="logits"):
        ro(torch.zeros(1, 4, 8, 8))


def test_step_context_occupancy_is_offset_like_branch_rollout(model):
    # a model with a null logit: the env's reward functions and branch_rollout see the same logits, minus the null
    from vidar_world.model import ViDAR, preset

    torch.manual_seed(0)
    m = ViDAR(preset("tiny", null_logit=True)).eval()
    with torch.no_grad():
        m.null.fill_(2.5)
    seen = []
    env = make_imagine(m, action_mode="ego_motion", horizon=2, termination_fn=R.never_terminate,
                       reward_fn=lambda ctx: (seen.append(ctx) or 0.0, {}))
    env.reset(seed=1)
    state, action = env.unwrapped.state, torch.tensor([[4.0, 0.0, 0.0]])
    with torch.no_grad():
        out = branch_rollout(m, state, action[None], directions=env.unwrapped.core.sim.directions)
        raw = m.occupancy(m.step(state, action))[0]
    _, _, _, _, info = env.step(action[0].numpy())
    torch.testing.assert_close(seen[0].occupancy, out["logits"][0, 0])
    torch.testing.assert_close(seen[0].occupancy, raw - 2.5)
    assert info["collision_prob"] == pytest.approx(float(out["collision_prob"][0, 0]), abs=1e-6)


def test_per_step_readout_offset_follows_each_envs_own_step():
    """`readout_null_offset` given per future step: each env of a vector env reads out with the offset of
    its own step since its history was encoded (envs reset at different times), and so does branch_rollout."""
    from vidar_world.model import ViDAR, preset

    torch.manual_seed(0)
    m = ViDAR(preset("tiny", null_logit=True, readout_null_offset=(-1e4, 1e4))).eval()  # step 1: every ray, then none
    venv = gym.make_vec("ViDAR-Imagine-v0", num_envs=2, model=m, world_config=WC, town_seeds=TOWN, horizon=5)
    venv.reset(seed=0)
    zero = np.zeros((2, 3), np.float32)
    obs = venv.step(zero)[0]
    assert obs["valid"].reshape(2, -1).sum(1).min() > 0  # both at step 1
    obs = venv.step(zero)[0]
    assert not obs["valid"].any()  # both at step 2
    venv.reset(options={"reset_mask": np.array([True, False])})
    obs = venv.step(zero)[0]
    returned = obs["valid"].reshape(2, -1).sum(1)
    assert returned[0] > 0 and returned[1] == 0  # env 0 at step 1 again, env 1 at step 3
    env = make_imagine(m, horizon=5)
    env.reset(seed=0)
    acts = torch.zeros(1, 2, 3)
    out = branch_rollout(m, env.unwrapped.state, acts, directions=np.eye(3))
    assert out["valid"][0, 0].any() and not out["valid"][0, 1].any()
    env.step(np.zeros(3, np.float32))
    assert env.unwrapped.steps_done == 1
    out = branch_rollout(m, env.unwrapped.state, acts, directions=np.eye(3), steps_done=env.unwrapped.steps_done)
    assert not out["valid"].any()  # its first step is the episode's second


def test_observed_collisions_flag_a_pole_the_history_sweeps_saw(model, monkeypatch):
    """With `observed_collisions` a return that stood still over the history's sweeps, inside the ego box along a
    step, is a predicted collision (probability 1) whatever the model says; a drive past it is not; without the
    option the same drive is not flagged. The default threshold is the checkpoint's observed one where it has one."""
    from vidar_world.envs.imagine import resolve_collision_threshold

    env0 = make_imagine(model)
    _, info = env0.reset(seed=4)
    world = vidar_world.envs.core.get_world(info["town_seed"], env0.unwrapped.core.world_config)
    clip = world.clip(info["scene_index"], num_history=3, num_future=0)
    now = clip.ego_poses[-1]
    pole = now @ np.array([9.0, 0.0, 0.0, 1.0])  # 9 m ahead of the ego at its last history frame, in the world
    pts, val = clip.history_points.copy(), clip.history_valid.copy()
    for k in range(3):  # every history sweep sees the pole at 1 m above the ground (ego frame)
        local = np.linalg.inv(clip.ego_poses[k] @ clip.lidar_to_ego) @ (pole + [0, 0, 1.0, 0])
        pts[k, :4], val[k, :4] = local[:3] + np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.3]]), True
    clip = dataclasses.replace(clip, history_points=pts, history_valid=val)
    never = 1 - 1e-6  # the model alone never flags
    cases = [(mode, straight, [False, straight]) for mode in (True, "still") for straight in (True, False)]
    for observed, straight, expect in cases + [(False, True, [False, False])]:
        env = make_imagine(model, action_mode="ego_motion", collision_threshold=never, observed_collisions=observed,
                           horizon=3)
        env.reset(options={"history": clip})
        a = np.array([4.0, 0.0, 0.0]) if straight else np.array([4.0, 2.0, 0.0])  # 2 m left a step: past it
        flags = [env.step(a)[4] for _ in range(2)]  # the box front reaches 1.3 + 2.25 + 4 = 7.55 m, then 11.55 m
        assert [f["predicted_collision"] for f in flags] == expect
        assert all((f["collision_prob"] == 1.0) == e for f, e in zip(flags, expect))
    cfg = model.config
    monkeypatch.setattr(model, "config", dataclasses.replace(cfg, collision_threshold=0.3, observed_collision_threshold=0.4))
    assert resolve_collision_threshold(model, None) == 0.3 and resolve_collision_threshold(model, None, "still") == 0.4
    assert resolve_collision_threshold(model, None, True) == 0.4  # no moving threshold: the still one
    monkeypatch.setattr(model, "config", dataclasses.replace(model.config, observed_moving_collision_threshold=0.6))
    assert resolve_collision_threshold(model, None, True) == resolve_collision_threshold(model, None, "moving") == 0.6
    assert resolve_collision_threshold(model, None, "still") == 0.4
    assert resolve_collision_threshold(model, 0.2, True) == 0.2
    for key in ("observed_collision_threshold", "observed_moving_collision_threshold"):
        with pytest.raises(ValueError, match=f"{key} must lie in"):
            dataclasses.replace(cfg, **{key: 1.5})
    for bad in ("sideways", 1, 0.0, None):
        with pytest.raises(ValueError, match=f"observed_collisions must be False, True, 'still' or 'moving', got {bad!r}"):
            make_imagine(model, observed_collisions=bad)


def test_observed_collisions_flag_a_car_the_history_sweeps_saw_coming(model):
    """With `observed_collisions=True` (= "moving") an object that moved between the two history sweeps is carried
    on at its velocity: an oncoming car 16 m ahead at 8 m/s reaches the box of a standing ego during the fourth step
    (its front at 3.55 m: 1.56 s) and raises the flag then, not before; with "still" it never does (it did not stand
    still). The history sweeps hold the car alone, so nothing else can raise the flag."""
    env0 = make_imagine(model)
    _, info = env0.reset(seed=4)
    world = vidar_world.envs.core.get_world(info["town_seed"], env0.unwrapped.core.world_config)
    clip = world.clip(info["scene_index"], num_history=2, num_future=0)
    now = clip.ego_poses[-1]
    side = [[0.0, y, 1.0] for y in np.linspace(-0.8, 0.8, 5)] + [[0.0, y, 1.5] for y in np.linspace(-0.8, 0.8, 5)]
    pts, val = clip.history_points.copy(), np.zeros_like(clip.history_valid)
    for k, x in enumerate((20.0, 16.0)):  # 0.5 s apart: -8 m/s along the ego's x
        world_pts = now @ np.c_[np.asarray(side) + [x, 0.0, 0.0], np.ones(len(side))].T  # [4, n]
        local = (np.linalg.inv(clip.ego_poses[k] @ clip.lidar_to_ego) @ world_pts).T[:, :3]
        pts[k, :len(side)], val[k, :len(side)] = local, True
    clip = dataclasses.replace(clip, history_points=pts, history_valid=val)
    for observed, expect in ((True, [False, False, False, True]), ("still", [False] * 4)):
        env = make_imagine(model, action_mode="ego_motion", collision_threshold=1 - 1e-6, observed_collisions=observed,
                           horizon=4)
        env.reset(options={"history": clip})
        flags = [env.step(np.zeros(3, np.float32))[4] for _ in range(4)]
        assert [f["predicted_collision"] for f in flags] == expect, observed

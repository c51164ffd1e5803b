"""Costs and scripted policies against hand-computed values and slow references."""
import numpy as np
import pytest
import torch

from vidar_world.geometry import EGO_MOTION_HIGH, EGO_MOTION_LOW, ForecastGrid
from vidar_world.policies.costs import (CostConfig, Footprint, OccupancyCost, footprint_masks, obstacle_bins,
                                        occupancy_from_logits, occupancy_from_points)
from vidar_world.policies.scripted import ConstantPolicy, LaneKeepingPolicy, from_normalized, left, right, straight, to_normalized

# 4 x 4 cells of 2 m: centres at -3, -1, 1, 3 in x (rows) and y (columns)
GRID = ForecastGrid(bev_size=4, z_bins=4, xy_range=4.0, z_min=-2.0, z_max=2.0)
FOOT = Footprint(length=2.0, width=2.0, center_x=1.0)  # x in [0, 2], y in [-1, 1]


def test_footprint_masks_by_hand():
    coll, clear = footprint_masks(GRID, FOOT, np.eye(4), CostConfig(margin=2.0))
    expect = np.zeros((4, 4), np.float32)
    expect[2, 1] = expect[2, 2] = 1  # row x=1 overlaps fully in x, half of each column y=+-1
    assert np.array_equal(coll.numpy(), expect)
    assert clear[3, 1] == pytest.approx(0.5)  # centre (3, -1): 1 m ahead of the box
    assert clear[1, 2] == pytest.approx(0.5)  # centre (-1, 1): 1 m behind
    assert clear[2, 0] == 0 and clear[3, 0] == 0 and clear[2, 1] == 0  # 2 m aside; corner sqrt(5); footprint itself
    # a LiDAR mounted 2 m ahead of the ego origin moves the footprint one row back in the LiDAR frame
    L = np.eye(4)
    L[0, 3] = 2.0
    coll2, _ = footprint_masks(GRID, FOOT, L, CostConfig(margin=2.0))
    assert coll2[1, 1] == 1 and coll2[2, 1] == 0


def test_cost_by_hand():
    cfg = CostConfig(collision=10, clearance=4, progress=1, lateral=0.2, yaw=2, margin=2.0, discount=0.5)
    cost = OccupancyCost(GRID, np.eye(4), cfg, FOOT)
    actions = torch.tensor([[[2.0, 0.0, 0.0], [2.0, 0.5, 0.1]]])
    occ = torch.zeros(1, 2, 4, 4)
    occ[0, 0, 3, 1] = 1  # step 0: obstacle 1 m ahead -> clearance 0.5
    occ[0, 1, 2, 2] = 1  # step 1: inside the footprint -> collision, no progress
    c, terms = cost(actions, occ)
    # step 0: 4 * 0.5 - 1 * 2 = 0; step 1: 0.5 * (10 + 0.2 * 0.5 + 2 * 0.1) = 5.15
    assert float(c[0]) == pytest.approx(5.15, abs=1e-5)
    assert float(terms["collision"][0]) == 1 and float(terms["clearance"][0]) == pytest.approx(0.5)
    assert float(terms["progress"][0]) == pytest.approx(2.0) and float(terms["control"][0]) == pytest.approx(0.3)
    # an exact simulator flag at step 0 stops all progress
    c2, t2 = cost(actions, torch.zeros(1, 2, 4, 4), collision=torch.tensor([[True, False]]))
    assert float(t2["progress"][0]) == 0 and float(t2["collision"][0]) == 1
    assert float(c2[0]) == pytest.approx(10 + 0.5 * 0.3, abs=1e-5)


def test_occupancy_from_points_matches_loop():
    rng = np.random.default_rng(0)
    grid = ForecastGrid(bev_size=8, z_bins=4, xy_range=8.0)
    L = np.eye(4)
    L[2, 3] = 1.5  # LiDAR 1.5 m above the ground
    cfg = CostConfig(obstacle_z=(0.5, 2.5), min_points=2)
    pts = rng.uniform([-10, -10, -2], [10, 10, 1.5], size=(2, 3, 200, 3)).astype(np.float32)
    val = rng.random((2, 3, 200)) > 0.2
    got = occupancy_from_points(torch.from_numpy(pts), torch.from_numpy(val), grid, L, cfg).numpy()
    ref = np.zeros((2, 3, 8, 8))
    for k in range(2):
        for t in range(3):
            for p, v in zip(pts[k, t], val[k, t]):
                z = p[2] + 1.5
                i, j = int(np.floor((p[0] + 8) / 2)), int(np.floor((p[1] + 8) / 2))
                if v and 0.5 <= z <= 2.5 and 0 <= i < 8 and 0 <= j < 8:
                    ref[k, t, i, j] += 1
    assert np.array_equal(got, (ref >= 2).astype(np.float32))


def test_occupancy_from_logits_by_hand():
    L = np.eye(4)
    L[2, 3] = 1.0  # bins (LiDAR z) centres -1.5, -0.5, 0.5, 1.5 -> ego z -0.5, 0.5, 1.5, 2.5
    cfg = CostConfig(obstacle_z=(0.4, 2.0), logit_threshold=1.0)
    assert obstacle_bins(GRID, L, cfg).tolist() == [False, True, True, False]
    logits = torch.full((1, 1, 4, 4, 4), -5.0)
    logits[0, 0, 0, 0, 0] = 9.0  # below the band: ground, ignored
    logits[0, 0, 3, 0, 1] = 9.0  # above the band: ignored
    logits[0, 0, 1, 1, 1] = 2.0  # in the band, above threshold
    logits[0, 0, 2, 2, 2] = 0.5  # in the band, below threshold
    occ = occupancy_from_logits(logits, GRID, L, cfg)[0, 0]
    assert occ.sum() == 1 and occ[1, 1] == 1
    soft = occupancy_from_logits(logits, GRID, L, CostConfig(obstacle_z=(0.4, 2.0), logit_threshold=1.0, logit_temperature=0.5))[0, 0]
    assert float(soft[2, 2]) == pytest.approx(1 / (1 + np.exp(1.0)), rel=1e-5)  # sigmoid((0.5 - 1) / 0.5)


def test_cost_bad_input():
    with pytest.raises(ValueError, match="obstacle_z"):
        obstacle_bins(GRID, np.eye(4), CostConfig(obstacle_z=(5.0, 6.0)))
    with pytest.raises(ValueError, match="margin"):
        CostConfig(margin=0)
    with pytest.raises(ValueError, match="lidar_to_ego"):
        OccupancyCost(GRID, np.eye(3))
    cost = OccupancyCost(GRID, np.eye(4), CostConfig(), FOOT)
    with pytest.raises(ValueError, match="actions"):
        cost(torch.zeros(2, 3, 2), torch.zeros(2, 3, 4, 4))
    with pytest.raises(ValueError, match="occupancy"):
        cost(torch.zeros(2, 3, 3), torch.zeros(2, 3, 5, 5))
    with pytest.raises(ValueError, match="points"):
        occupancy_from_points(torch.zeros(2, 5, 3), torch.zeros(2, 5, dtype=torch.bool), GRID, np.eye(4), CostConfig())


def test_constant_policies_and_action_mapping():
    assert np.array_equal(straight(5.0).act({}), [5.0, 0.0, 0.0])
    assert left().act({})[2] > 0 > right().act({})[2]  # y left, z up: positive yaw turns left
    with pytest.raises(ValueError, match="dx"):
        ConstantPolicy((20.0, 0.0, 0.0))
    assert np.allclose(to_normalized(EGO_MOTION_LOW), -1) and np.allclose(to_normalized(EGO_MOTION_HIGH), 1)
    a = np.array([3.0, -0.5, 0.2])
    assert np.allclose(from_normalized(to_normalized(a)), a)


def _cloud(xy, lidar_height=1.8, z_ego=1.0):
    pts = np.zeros((len(xy), 3), np.float32)
    pts[:, :2] = xy
    pts[:, 2] = z_ego - lidar_height
    return {"points": pts, "valid": np.ones(len(xy), bool)}


def test_lane_keeping_from_cloud():
    pol = LaneKeepingPolicy(lidar_height=1.8, speed=4.0)
    # open road: full speed straight ahead
    a = pol.act(_cloud(np.array([[0.0, 30.0]])))
    assert a[0] == pytest.approx(4.0) and a[2] == 0
    # a wall blocking the lane ahead and to the right, open to the left: turn left
    wall = np.stack([np.full(40, 12.0), np.linspace(-8, 1.5, 40)], 1)
    a = pol.act(_cloud(wall))
    assert a[2] > 0.05
    # walls 2 m left and 5 m right
    sides = np.concatenate([np.stack([np.linspace(1, 10, 20), np.full(20, 2.0)], 1),
                            np.stack([np.linspace(1, 10, 20), np.full(20, -5.0)], 1)])
    assert pol.act(_cloud(sides))[1] < 0  # the free middle is at y = -1.5: shift right (negative dy)
    # a wall straight ahead across the whole view at 7 m: (nearly) stop
    block = np.stack([np.full(200, 7.0), np.linspace(-40, 40, 200)], 1)
    assert pol.act(_cloud(block))[0] <= 0.5
    # ground points are not obstacles
    ground = _cloud(np.array([[5.0, 0.0]]), z_ego=0.0)
    assert pol.act(ground)[0] == pytest.approx(4.0)


def test_swept_footprint_catches_a_jump_over_an_obstacle():
    cost = OccupancyCost(GRID, np.eye(4), CostConfig(margin=2.0), FOOT)
    occ = torch.zeros(2, 1, 4, 4)
    occ[:, 0, 1, 1] = 1  # 2 m behind the footprint's end pose: the ego passed it during a 2 m step
    actions = torch.tensor([[[2.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]]])
    coll, clear = cost.step_terms(occ, None, actions)
    assert coll[:, 0].tolist() == [1.0, 0.0]  # the moving ego swept it; the standing ego did not
    assert clear[1, 0] == pytest.approx(0.5)
    # dx = 0 gives the static mask
    assert torch.equal(cost.swept_masks(torch.zeros(1, 1, 3))[0, 0], cost.collision_mask)


def test_normalized_mapping_matches_the_envs():
    from vidar_world.envs.spaces import ego_motion_to_normalized, normalized_to_ego_motion

    a = np.random.default_rng(0).uniform(-1, 1, (20, 3))
    assert np.allclose(from_normalized(a), normalized_to_ego_motion(a))
    m = from_normalized(a)
    assert np.allclose(to_normalized(m), ego_motion_to_normalized(m))


def test_sector_features_by_hand():
    from vidar_world.policies.learned import sector_features

    # LiDAR 1.8 m up; obstacle returns at z_ego = 1: 10 m ahead, 5 m to the left, and a ground return ahead at 2 m
    pts = np.array([[10.0, 0.0, -0.8], [0.0, 5.0, -0.8], [2.0, 0.0, -1.8], [-3.0, 0.0, -0.8]], np.float32)
    valid = np.array([True, True, True, False])
    f = sector_features(pts[None], valid[None], lidar_height=1.8, sectors=4, max_range=20.0)
    assert f.shape == (1, 4)
    assert np.allclose(f[0], [0.5, 0.25, 1.0, 1.0])  # ahead, left, behind (invalid return), right
    flat = sector_features(pts.reshape(1, -1), valid[None], lidar_height=1.8, sectors=4, max_range=20.0)
    assert np.array_equal(flat, f)


def _wall_ahead(distance: float, n: int = 8) -> dict:
    """A cloud (LiDAR 1.8 m up) with `n` obstacle returns `distance` m straight ahead and one invalid point."""
    pts = np.zeros((n + 1, 3), np.float32)
    pts[:n, 0], pts[:n, 1], pts[:n, 2] = distance, np.linspace(-0.5, 0.5, n), -0.8
    return {"points": pts, "valid": np.arange(n + 1) < n}


def test_lane_keeping_residual_by_hand():
    from vidar_world.policies.learned import LaneKeepingResidual

    res = LaneKeepingResidual(lidar_height=1.8, sectors=4)
    base = np.array([[4.0, 0.1, 0.05], [0.0, 0.0, 0.0]])
    assert np.array_equal(res.combine(base, np.zeros((2, 3))), base)  # a zero residual is lane keeping
    out = res.combine(base, np.array([[1.0, -1.0, 0.5], [1.0, 0.4, 3.0]]))
    assert np.allclose(out[0], [6.0, 0.1 - 0.25, 0.05 + 0.05])  # 1.5x speed, dy - 0.25, dyaw + 0.1 * 0.5
    assert out[1, 0] == 0.0 and np.allclose(out[1, 1:], [0.1, 0.1])  # a stopped base does not go forward (nudges remain); r clipped to 1
    obs = _wall_ahead(10.0)
    b = res.base_actions(obs["points"][None], obs["valid"][None])
    assert np.allclose(b[0], LaneKeepingPolicy(lidar_height=1.8).act(obs))
    assert b[0, 0] == pytest.approx(2.0)  # stops 6 m short at 2 m per step: (10 - 6) / 2
    f = res.features(obs["points"].reshape(1, -1), obs["valid"][None], b)
    assert f.shape == (1, 7) and res.space().contains(f[0])
    assert f[0, 0] == pytest.approx(2 * 10.0 / 30.0 - 1, abs=1e-4)  # sector ahead: 10 of 30 m, mapped to [-1, 1]
    assert np.allclose(f[0, 4:], to_normalized(b[0]))
    with pytest.raises(ValueError, match="speed_scale"):
        LaneKeepingResidual(speed_scale=1.5)


def test_residual_wrapper_steps_the_combined_action_and_the_policy_matches_it():
    from gymnasium import spaces
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv

    from vidar_world.policies.learned import LaneKeepingResidual, ResidualSB3Policy, make_feature_vec_env

    flat = lambda cs: {"points": np.stack([c["points"].reshape(-1) for c in cs]), "valid": np.stack([c["valid"] for c in cs])}
    # walls ahead (m) -> lane keeping's dx: 10 -> 2, 40 -> 4, 16 -> 4, 12 -> 3, 7 -> 0.5 (stops 6 m short, 4 m top speed)
    frames = [[_wall_ahead(10.0), _wall_ahead(40.0)], [_wall_ahead(16.0), _wall_ahead(12.0)]]
    terminal = _wall_ahead(7.0)  # env 0's last cloud before the same-step auto-reset to frames[1][0]

    class FakeVecEnv(VecEnv):  # two envs: reset -> frames[0]; the first step ends env 0's episode (SB3 autoreset)
        def __init__(self):
            n = len(terminal["valid"])
            obs_space = spaces.Dict({"points": spaces.Box(-100, 100, (3 * n,)), "valid": spaces.MultiBinary(n)})
            super().__init__(2, obs_space, spaces.Box(-1, 1, (3,)))
            self.received = []

        def reset(self):
            return flat(frames[0])

        def step_async(self, actions):
            self.received.append(np.asarray(actions))

        def step_wait(self):
            infos = [{"terminal_observation": {k: v[0] for k, v in flat([terminal]).items()}}, {}]
            return flat(frames[1]), np.zeros(2, np.float32), np.array([True, False]), infos

        def close(self):
            pass

        def get_attr(self, *a, **k):
            return [None, None]

        set_attr = env_method = get_attr

        def env_is_wrapped(self, *a, **k):
            return [False, False]

    res = LaneKeepingResidual(lidar_height=1.8)
    lk = lambda c: LaneKeepingPolicy(lidar_height=1.8).act(c)
    fake = FakeVecEnv()
    venv = make_feature_vec_env(fake, 1.8, residual=res)
    with pytest.raises(RuntimeError, match="before reset"):
        venv.step_async(np.zeros((2, 3), np.float32))
    assert venv.reset().shape == (2, 19)
    r = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]], np.float32)
    venv.step_async(r)
    obs, _, done, infos = venv.step_wait()
    sent = from_normalized(fake.received[0])
    assert np.allclose(sent[:, 0], [3.0, 2.0])  # 1.5 x 2 m and 0.5 x 4 m, the reset clouds' lane keeping
    assert np.allclose(sent[:, 1:], np.stack([lk(c) for c in frames[0]])[:, 1:])
    base_term = np.array([lk(terminal)])
    assert base_term[0, 0] == pytest.approx(0.5)
    assert np.allclose(infos[0]["terminal_observation"], res.features(terminal["points"][None], terminal["valid"][None], base_term)[0])
    venv.step_async(r)  # the next action acts on the auto-reset cloud, not on the terminal one nor the last step's
    assert np.allclose(from_normalized(fake.received[1])[:, 0], [6.0, 1.5])  # 1.5 x 4 m and 0.5 x 3 m

    class FixedAgent:
        def predict(self, features, deterministic=True):
            assert deterministic and np.allclose(features, obs[:1])
            return r[:1], None

    policy = ResidualSB3Policy(FixedAgent(), res)
    assert np.allclose(policy.act(frames[1][0]), from_normalized(fake.received[1])[0], atol=1e-5)  # scoring = training
    with pytest.raises(ValueError, match="normalised actions"):
        fake.action_space = spaces.Box(-2, 10, (3,))
        make_feature_vec_env(fake, 1.8, residual=res)
    with pytest.raises(ValueError, match="sectors"):
        fake.action_space = spaces.Box(-1, 1, (3,))
        make_feature_vec_env(fake, 1.8, sectors=8, residual=res)


def test_objective_unions_several_maps():
    from vidar_world.policies.rollouts import make_objective

    cost = OccupancyCost(GRID, np.eye(4), CostConfig(margin=2.0, obstacle_z=(0.4, 2.5)), FOOT)
    occ = torch.zeros(1, 1, 4, 4)
    logits = torch.full((1, 1, 4, 4, 4), -5.0)
    logits[0, 0, 3, 2, 1] = 5.0  # z bin 3 (centre 1.5 m): inside the footprint -> collision
    a = torch.tensor([[[0.0, 0.0, 0.0]]])
    only_occ = make_objective(lambda x: {"occupancy": occ}, cost)(a)[1]["collision"]
    both = make_objective(lambda x: {"occupancy": occ, "logits": logits}, cost)(a)[1]["collision"]
    assert float(only_occ[0]) == 0 and float(both[0]) == 1

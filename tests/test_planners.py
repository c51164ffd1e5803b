"""CEM and MPPI: determinism, bounds, one batched rollout per iteration, and a planted obstacle."""
import numpy as np
import pytest
import torch

from vidar_world.geometry import EGO_MOTION_HIGH, ForecastGrid, apply_action
from vidar_world.policies import (CEMPlanner, CostConfig, MPPIPlanner, OccupancyCost, PlannerConfig, RecedingHorizon,
                                  make_objective, straight)
from vidar_world.policies.mppi import mppi_weights
from vidar_world.policies.rollouts import Box, BoxWorld, straight_ahead_scene

SMALL = dict(num_samples=32, horizon=4, iterations=2, num_elites=6)


def quadratic(target):
    target = torch.as_tensor(target, dtype=torch.float32)

    def objective(actions):
        c = ((actions - target) ** 2).sum(dim=(1, 2))
        return c, {"sq": c}

    return objective


@pytest.mark.parametrize("cls", [CEMPlanner, MPPIPlanner])
def test_deterministic_and_seeded(cls):
    obj = quadratic([[3.0, 0.5, 0.1]] * 4)
    a = cls(PlannerConfig(seed=3, **SMALL)).plan(obj).actions
    b = cls(PlannerConfig(seed=3, **SMALL)).plan(obj).actions
    c = cls(PlannerConfig(seed=4, **SMALL)).plan(obj).actions
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    p = cls(PlannerConfig(seed=3, **SMALL))
    p.plan(obj)
    p.reset()  # reseeds and forgets the warm start
    assert np.array_equal(p.plan(obj).actions, a)


@pytest.mark.parametrize("cls", [CEMPlanner, MPPIPlanner])
def test_bounds_and_one_call_per_iteration(cls):
    cfg = PlannerConfig(low=(0.0, -0.5, -0.2), high=(6.0, 0.5, 0.2), init_std=(20.0, 5.0, 5.0), **SMALL)
    seen = []

    def obj(actions):
        seen.append(actions.clone())
        return quadratic([[100.0, 9.0, -9.0]] * 4)(actions)

    res = cls(cfg).plan(obj)
    assert len(seen) == cfg.iterations and all(s.shape == (32, 4, 3) for s in seen)
    allx = torch.cat(seen)
    assert (allx >= torch.tensor(cfg.low) - 1e-6).all() and (allx <= torch.tensor(cfg.high) + 1e-6).all()
    assert (res.actions >= np.array(cfg.low) - 1e-6).all() and (res.actions <= np.array(cfg.high) + 1e-6).all()
    assert res.evaluations == 64 and res.seconds > 0


def test_cem_improves_on_quadratic():
    target = torch.tensor([[5.0, 0.3, 0.1], [5.0, -0.3, 0.0], [6.0, 0.0, -0.1], [4.0, 0.0, 0.0]])
    obj = quadratic(target)
    start = float(obj(torch.tensor([[[4.0, 0.0, 0.0]] * 4]))[0])
    res = CEMPlanner(PlannerConfig(num_samples=64, horizon=4, iterations=5, num_elites=8)).plan(obj)
    assert res.cost < 0.25 * start


def test_speed_anchors_drive_the_mean_path_at_each_speed():
    cfg = PlannerConfig(anchor_speeds=(0.0, 3.0, 9.0), **SMALL)
    mean = torch.tensor([[4.0, 0.2, 0.05], [4.0, -0.1, 0.0], [5.0, 0.0, -0.02], [5.0, 0.0, 0.0]])
    samples = CEMPlanner(cfg).sample(mean, torch.ones(4, 3))
    assert torch.equal(samples[0], mean) and torch.equal(samples[1], torch.zeros(4, 3))  # mean, stop
    for row, v in zip(samples[2:5], (0.0, 3.0, cfg.high[0])):  # 9 m is clamped to the top speed
        assert torch.allclose(row[:, 0], torch.full((4,), v)) and torch.equal(row[:, 1:], mean[:, 1:])
    with pytest.raises(ValueError, match="anchor"):
        PlannerConfig(num_samples=4, num_elites=2, anchor_speeds=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="anchor_speeds"):
        PlannerConfig(anchor_speeds=(-1.0,))


def test_speed_anchors_find_the_fastest_admissible_speed():
    # a speed limit of 3.05 m per step on every step, progress rewarded: random samples around the
    # 4 m nominal almost never keep all four steps under it, the 3 m anchor does
    def objective(actions):
        dx = actions[..., 0]
        c = -dx.sum(1) + 1000.0 * (dx.amax(1) > 3.05).float()
        return c, {"progress": dx.sum(1)}

    cfg = dict(num_samples=8, horizon=4, iterations=1, num_elites=2, seed=0)
    plain = CEMPlanner(PlannerConfig(**cfg)).plan(objective)
    anchored = CEMPlanner(PlannerConfig(anchor_speeds=(1.5, 3.0, 4.5), **cfg)).plan(objective)
    assert anchored.cost == pytest.approx(-12.0) and np.allclose(anchored.actions[:, 0], 3.0)
    assert plain.cost > -6.0  # without the ladder: standing still or a slow random sequence


def test_mppi_weights_by_hand():
    w = mppi_weights(torch.tensor([1.0, 2.0, float("inf")]), temperature=1.0)
    e = np.exp(-1.0)
    assert np.allclose(w.numpy(), [1 / (1 + e), e / (1 + e), 0.0], atol=1e-6)


def test_config_bad_input():
    with pytest.raises(ValueError, match="bounds"):
        PlannerConfig(high=(EGO_MOTION_HIGH[0] + 1, 0.0, 0.0))
    with pytest.raises(ValueError, match="num_elites"):
        PlannerConfig(num_samples=4, num_elites=8)
    with pytest.raises(ValueError, match="init"):
        CEMPlanner(PlannerConfig(**SMALL)).plan(quadratic([[0.0, 0, 0]] * 4), init=np.zeros((3, 3)))


def _drive(world, pose, policy, steps):
    """Execute `policy` in the analytic world; returns (collided, final pose)."""
    t = 0.0
    for _ in range(steps):
        a = policy.act({}, None) if not isinstance(policy, RecedingHorizon) else policy.act({"pose": pose, "time": t})
        if world.collides_on_step(pose, a, t):  # anywhere along the step, not only at keyframes
            return True, apply_action(pose, a)
        pose = apply_action(pose, a)
        t += 0.5
    return False, pose


@pytest.mark.parametrize("cls", [CEMPlanner, MPPIPlanner])
def test_planner_avoids_planted_obstacle_that_constant_policy_hits(cls):
    # a 4 m wide box 16 m ahead in the ego's lane; 0.8 m cells
    world, pose = straight_ahead_scene(distance=16.0)
    hit, _ = _drive(world, pose, straight(4.0), steps=6)
    assert hit  # the constant policy drives into it within 3 s
    cost = OccupancyCost(world.grid, world.lidar_to_ego, CostConfig(), world.footprint)
    mpc = RecedingHorizon(cls(PlannerConfig(num_samples=32, horizon=4, iterations=2, num_elites=6, seed=0)),
                          lambda obs, env: make_objective(world.rollout(obs["pose"], obs["time"]), cost))
    hit, end = _drive(world, pose, mpc, steps=6)
    assert not hit
    assert end[0, 3] > 20.0  # it went past the box, it did not just stop in front of it
    assert mpc.last is not None and len(mpc.plan_seconds) == 6


def test_planner_stops_when_the_road_is_walled_off():
    # a wall across the whole view 14 m ahead: the stop anchor keeps it safe
    grid = ForecastGrid(bev_size=64, z_bins=4, xy_range=25.6)
    world = BoxWorld([Box(x=14.0, y=0.0, length=2.0, width=400.0)], grid)
    cost = OccupancyCost(grid, world.lidar_to_ego, CostConfig(), world.footprint)
    mpc = RecedingHorizon(CEMPlanner(PlannerConfig(**SMALL)),
                          lambda obs, env: make_objective(world.rollout(obs["pose"], obs["time"]), cost))
    hit, end = _drive(world, np.eye(4), mpc, steps=6)
    assert not hit and end[0, 3] < 13.0  # stopped short of the wall (x in [13, 15])


def test_replan_every_executes_the_plan_between_plans():
    world, pose = straight_ahead_scene(distance=40.0)
    cost = OccupancyCost(world.grid, world.lidar_to_ego, CostConfig(), world.footprint)
    calls = []

    def factory(obs, env):
        calls.append(1)
        return make_objective(world.rollout(obs["pose"], obs["time"]), cost)

    mpc = RecedingHorizon(CEMPlanner(PlannerConfig(**SMALL)), factory, replan_every=2)
    first = mpc.act({"pose": pose, "time": 0.0})
    second = mpc.act({"pose": pose, "time": 0.5})
    assert len(calls) == 1 and np.array_equal(second, mpc.last.actions[1])
    mpc.act({"pose": pose, "time": 1.0})
    assert len(calls) == 2
    with pytest.raises(ValueError, match="replan_every"):
        RecedingHorizon(CEMPlanner(PlannerConfig(**SMALL)), factory, replan_every=9)


def test_rasterize_boxes_matches_point_in_box():
    from vidar_world.policies.truth import rasterize_boxes

    rng = np.random.default_rng(1)
    M = 6
    centre, half, yaw = rng.uniform(-8, 8, (M, 2)), rng.uniform(0.1, 3, (M, 2)), rng.uniform(-3, 3, M)
    got = rasterize_boxes(centre, half, yaw, np.array([-10.0, -10.0]), 50, 0.4)
    xs = -10 + (np.arange(50) + 0.5) * 0.4
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    ref = np.zeros((50, 50), bool)
    for c, h, th in zip(centre, half, yaw):
        ref |= Box(c[0], c[1], 2 * h[0], 2 * h[1], th).contains(np.stack([gx, gy], -1))
    assert np.array_equal(got, ref)


def _as_source(rollout, source, grid):
    """Re-express an analytic rollout's obstacle map as model-like logits or as a point cloud."""

    def wrapped(actions):
        out = rollout(actions)
        occ = out["occupancy"]  # [K, T, H, W]
        if source == "logits":  # +5 in every height bin where occupied, -5 elsewhere (the cost keeps the obstacle band)
            return {"logits": (occ[:, :, None] * 10 - 5).expand(-1, -1, grid.z_bins, -1, -1)}
        K, T, H, W = occ.shape
        c = -grid.xy_range + (torch.arange(H) + 0.5) * grid.cell_xy
        gx, gy = torch.meshgrid(c, c, indexing="ij")
        pts = torch.stack([gx, gy, torch.full_like(gx, 1.0)], -1).reshape(1, 1, H * W, 3).expand(K, T, -1, -1)
        return {"points": pts, "valid": occ.reshape(K, T, H * W) > 0}  # z = 1 m in the LiDAR (= ego) frame

    return wrapped


@pytest.mark.parametrize("source", ["logits", "points"])
def test_planner_avoids_obstacle_through_logits_and_points(source):
    world, pose = straight_ahead_scene(distance=16.0)
    grid = world.grid
    cost = OccupancyCost(grid, world.lidar_to_ego, CostConfig(), world.footprint)
    # no exact collision flags: the planner sees the obstacle only through the map
    mpc = RecedingHorizon(CEMPlanner(PlannerConfig(num_samples=32, horizon=4, iterations=2, num_elites=6, seed=1)),
                          lambda obs, env: make_objective(_as_source(world.rollout(obs["pose"], obs["time"]), source, grid), cost))
    hit, end = _drive(world, pose, mpc, steps=6)
    assert not hit and end[0, 3] > 20.0


def test_planning_fan():
    from vidar_world.policies.rollouts import planning_fan

    d = planning_fan((0.0, -6.0), azimuths=8)
    assert d.shape == (16, 3) and np.allclose(np.linalg.norm(d, axis=1), 1, atol=1e-6)
    assert np.allclose(d[:8, 2], 0) and np.allclose(d[8:, 2], -np.sin(np.radians(6.0)), atol=1e-6)
    assert np.allclose(d[0], [1, 0, 0]) and np.allclose(d[2], [0, 1, 0], atol=1e-6)  # azimuth counter-clockwise

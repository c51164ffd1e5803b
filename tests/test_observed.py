"""`OwnSweeps`: which returns stood still, and where they land in each planned step's frame."""
import numpy as np
import pytest
import torch

from vidar_world.geometry import ForecastGrid, apply_action, se2_matrix
from vidar_world.policies import Box, BoxWorld, CEMPlanner, CostConfig, OccupancyCost, PlannerConfig, make_objective
from vidar_world.envs.observed import OwnSweeps, clusters
from vidar_world.policies.imagination import _with_observed

GRID = ForecastGrid(bev_size=64, z_bins=4, xy_range=25.6)
LIDAR = np.array([[1, 0, 0, 0.5], [0, 1, 0, 0.0], [0, 0, 1, 1.8], [0, 0, 0, 1.0]])  # 0.5 m ahead, 1.8 m up


def sweep(world_xy, pose, z_ego=1.0):
    """LiDAR-frame points `[N, 3]` of world points `[N, 2]` at ego-frame height `z_ego`, seen from `pose`."""
    w = np.c_[np.asarray(world_xy, float), np.full(len(world_xy), z_ego), np.ones(len(world_xy))]
    local = np.linalg.inv(pose @ LIDAR) @ w.T
    return local[:3].T.astype(np.float32), np.ones(len(world_xy), bool)


def drive(n, dx=3.0):
    """Ego poses of `n` frames driving straight at `dx` m a frame, with a little yaw."""
    poses = [se2_matrix(0.0, 0.0, 0.1)]
    for _ in range(n - 1):
        poses.append(apply_action(poses[-1], (dx, 0.2, 0.05)))
    return poses


def test_poles_stand_still_cars_that_moved_do_not():
    pole, wall = [[20.0, 3.0]], [[15.0, -4.0 + 0.3 * i] for i in range(10)]
    obs = OwnSweeps(GRID, LIDAR, frames=3, radius=0.5)
    for k, pose in enumerate(drive(3)):
        car = [[10.0 + 2.0 * k, 6.0], [11.0 + 2.0 * k, 6.0]]  # 4 m/s: moves 2 m a frame
        jitter = np.random.default_rng(k).normal(0, 0.05, (13, 2))  # returns land on a surface at random spots
        obs.add(*sweep(np.r_[pole, wall, car] + jitter, pose), pose, 0.5 * k)
        obs.add(*sweep(np.r_[pole, wall], pose), pose, 0.5 * k)  # same time again: ignored (the env's frame twice)
    assert [len(w) for w, _ in obs.sweeps] == [13, 13, 13]  # the second add of each time changed nothing
    got = obs.still_points()
    assert len(obs.sweeps) == 3 and got.shape == (11, 2)
    assert np.abs(got[:, 0] - 15.0).max() > 4.0  # the pole is in
    assert not (np.abs(got[:, 1] - 6.0) < 1.0).any()  # the car is not


def test_standing_still_matches_a_loop_reference():
    rng = np.random.default_rng(0)
    obs = OwnSweeps(GRID, LIDAR, frames=3, radius=0.7)
    for k, pose in enumerate(drive(4)):  # 4 sweeps, 3 kept
        obs.add(*sweep(rng.uniform(0, 1, (40, 2)) * [8, 4] + [10, 0], pose), pose, 0.5 * k)
    ref = [p for p in obs.sweeps[-1][0]
           if all(min(np.hypot(*(p - q)) for q in older) <= 0.7 for older, _ in obs.sweeps[:-1])]
    got = obs.still_points()
    assert 0 < len(got) < len(obs.sweeps[-1][0])  # the draw is a real test: some kept, some not
    np.testing.assert_allclose(got, np.array(ref))


def test_one_sweep_and_the_height_band():
    obs = OwnSweeps(GRID, LIDAR, frames=2)
    pose = np.eye(4)
    obs.add(*sweep([[8.0, 0.0]], pose), pose, 0.0)
    assert len(obs.still_points()) == 0  # nothing seen standing still yet
    obs.add(*sweep([[8.0, 0.0]], pose, z_ego=0.1), pose, 0.5)  # the same spot on the ground: not an obstacle
    assert len(obs.sweeps[-1][0]) == 0 and len(obs.still_points()) == 0


def test_maps_bin_each_point_in_each_steps_lidar_frame():
    rng = np.random.default_rng(1)
    obs = OwnSweeps(GRID, LIDAR, frames=2)
    pose = se2_matrix(3.0, -2.0, 0.4)
    pts = rng.uniform(-24, 24, (40, 2))
    for k in range(2):
        obs.add(*sweep(pts, pose), pose, 0.5 * k)
    actions = torch.tensor(rng.uniform([0, -1, -0.3], [6, 1, 0.3], (3, 2, 3)), dtype=torch.float32)
    got = obs.maps(actions)
    ref = torch.zeros_like(got)
    for k in range(3):
        p = pose.copy()
        for t in range(2):
            p = apply_action(p, actions[k, t].double().numpy())
            for w in pts:  # world point -> this step's LiDAR frame, the cell it falls in
                x, y = (np.linalg.inv(p @ LIDAR) @ [w[0], w[1], 1.0, 1.0])[:2]
                i, j = int(np.floor((x + 25.6) / 0.8)), int(np.floor((y + 25.6) / 0.8))
                if 0 <= i < 64 and 0 <= j < 64:
                    ref[k, t, i, j] = 1.0
    assert ref.sum() > 50
    assert torch.equal(got, ref)


def test_hits_match_the_box_worlds_collision_check():
    rng = np.random.default_rng(2)
    pose = se2_matrix(1.0, 2.0, -0.3)
    pts = rng.uniform([-2, -6], [22, 6], (25, 2))
    pts = (pts @ pose[:2, :2].T) + pose[:2, 3]  # world points around the ego's path
    obs = OwnSweeps(GRID, LIDAR, frames=2)
    for k in range(2):
        obs.add(*sweep(pts, pose), pose, 0.5 * k)
    actions = torch.tensor(rng.uniform([0, -1, -0.4], [7, 1, 0.4], (6, 3, 3)), dtype=torch.float32)
    got = obs.hits(actions, substeps=4)
    world = BoxWorld([Box(x=x, y=y, length=0.01, width=0.01) for x, y in pts], GRID)  # a point: a 1 cm box
    ref = np.zeros((6, 3), bool)
    for k in range(6):
        p = pose
        for t in range(3):
            ref[k, t] = world.collides_on_step(p, actions[k, t].double().numpy(), 0.0, substeps=4)
            p = apply_action(p, actions[k, t].double().numpy())
    assert 0 < ref.sum() < ref.size  # the draw tests both outcomes
    assert np.array_equal(got.numpy(), ref)


def test_planner_stops_for_a_pole_the_model_does_not_show():
    # a "model" whose map is empty, and sweeps that saw a pole 12 m ahead: the union stops the ego short of it
    obs = OwnSweeps(GRID, np.eye(4), frames=2)
    for k in range(2):
        obs.add(np.array([[12.0, 0.0, 1.0]], np.float32), np.ones(1, bool), np.eye(4), 0.5 * k)
    blind = lambda a: {"occupancy": torch.zeros(a.shape[0], a.shape[1], 64, 64)}
    cost = OccupancyCost(GRID, np.eye(4), CostConfig())
    pc = PlannerConfig(num_samples=32, horizon=4, iterations=2, num_elites=6, seed=0)
    straight = torch.tensor([[[6.0, 0.0, 0.0]] * 4])
    assert make_objective(blind, cost)(straight)[1]["collision"].item() == 0.0
    assert make_objective(_with_observed(blind, obs), cost)(straight)[1]["collision"].item() >= 1.0
    blind_plan = CEMPlanner(pc).plan(make_objective(blind, cost)).actions
    seen_plan = CEMPlanner(pc).plan(make_objective(_with_observed(blind, obs), cost)).actions
    truth = BoxWorld([Box(x=12.0, y=0.0, length=0.3, width=0.3)], GRID).rollout(np.eye(4))  # the pole itself
    hits = lambda plan: truth(torch.tensor(plan[None], dtype=torch.float32))["collision"][0].any().item()
    assert hits(blind_plan)  # blind: drives into the pole
    assert not hits(seen_plan) and seen_plan[:, 0].sum() > 3.0  # seen: gets by or stops short, and still moves


def test_moving_returns_are_carried_on_at_their_velocity():
    rng = np.random.default_rng(3)
    car = lambda x0: np.c_[x0 + np.linspace(0, 4, 9), np.full(9, 5.0)]  # a car's side, 4 m long, y = 5 m
    wall = np.c_[np.linspace(-10, 20, 60), np.full(60, -6.0)]
    obs = OwnSweeps(GRID, LIDAR, frames=2, moving=True)
    poses = drive(2)
    for k, pose in enumerate(poses):  # the car drives at 6 m/s: 3 m between the sweeps
        seen = np.r_[wall, car(10.0 + 3.0 * k)] + rng.normal(0, 0.03, (69, 2))
        if k == 1:
            seen = np.r_[seen, [[30.0, 0.0], [30.2, 0.1], [30.1, -0.2]]]  # a surface only now in view
        obs.add(*sweep(seen, pose), pose, 0.5 * k)
    moving, vel = obs.moving_tracks()
    assert len(moving) == 9 and np.all(np.abs(moving[:, 1] - 5.0) < 0.2)  # the whole car, not the wall or the new surface
    np.testing.assert_allclose(vel, np.tile([6.0, 0.0], (9, 1)), atol=0.3)
    # 1 s ahead the car's 9 returns lie 6 m further on; the wall and the newly seen surface stay where they are
    pts = obs.points_at(1.0)
    car_then = pts[np.abs(pts[:, 1] - 5.0) < 0.5]
    assert len(car_then) == 9 and abs(car_then[:, 0].mean() - (moving[:, 0].mean() + 6.0)) < 0.3
    assert (np.abs(pts[:, 0] - 30.0) < 0.5).sum() == 3 and (np.abs(pts[:, 1] + 6.0) < 0.5).sum() >= 55
    standing = torch.zeros(1, 2, 3)
    m = obs.maps(standing)[0]
    for t in range(2):  # the car's cells at each step: where the car truly is then (6 m/s), seen from the ego
        x0 = 13.0 + 6.0 * 0.5 * (t + 1)
        truth = np.c_[x0 + np.linspace(0, 4, 9), np.full(9, 5.0)]
        local = (np.linalg.inv(obs.pose @ LIDAR) @ np.c_[truth, np.ones(9), np.ones(9)].T)[:2].T
        cells = {tuple(c) for c in np.floor((local + 25.6) / 0.8).astype(int)}
        on_row = {(i, j) for i, j in map(tuple, torch.nonzero(m[t]).tolist())
                  if abs(j - next(iter(cells))[1]) <= 1}  # the car's band of columns
        assert len(cells & on_row) >= len(cells) - 2  # jitter may move a return into the next cell
        assert not any(i < min(c[0] for c in cells) - 1 for i, _ in on_row)  # nothing left behind where it was
    still_only = OwnSweeps(GRID, LIDAR, frames=2)
    still_only.sweeps, still_only.pose = obs.sweeps, obs.pose
    car_left = np.abs(still_only.points_at(1.0)[:, 1] - 5.0) < 0.5
    assert car_left.sum() <= 3  # without `moving` only the part of the car's side seen twice stays, where it was


def test_moving_keeps_what_it_cannot_match_and_the_still_things_beside_a_car():
    """With `moving`, a surface first seen one sweep ago stays on the map (it is neither fresh nor still over 3
    sweeps), and a pole 0.8 m beside a passing car is not carried along with it."""
    obs = OwnSweeps(GRID, LIDAR, frames=3, moving=True)
    pole = np.array([[14.0, 4.2], [14.1, 4.2], [14.0, 4.3]])
    for k, pose in enumerate(drive(3, dx=0.0)):  # the ego stands; a car's side passes the pole at 6 m/s
        car = np.c_[8.0 + 3.0 * k + np.linspace(0, 4, 9), np.full(9, 5.0)]
        seen = np.r_[pole, car] + np.random.default_rng(k).normal(0, 0.02, (12, 2))
        if k >= 1:
            seen = np.r_[seen, [[-12.0, 0.0], [-12.2, 0.1], [-12.1, -0.2]]]  # a wall seen from sweep 1 on
        obs.add(*sweep(seen, pose), pose, 0.5 * k)
    pts = obs.points_at(1.0)
    assert (np.linalg.norm(pts - [14.0, 4.2], axis=1) < 0.3).sum() == 3  # the pole stays
    assert (np.abs(pts[:, 0] + 12.0) < 0.5).sum() == 3  # the wall seen twice (not still over 3 sweeps) stays
    moving, vel = obs.moving_tracks()
    assert len(moving) == 9 and np.allclose(vel, [6.0, 0.0], atol=0.3)


def test_seen_free_cells_lie_before_the_returns_and_follow_the_plan():
    obs = OwnSweeps(GRID, LIDAR, frames=2)
    wall = np.c_[np.full(41, 10.0), np.linspace(-4, 4, 41)]  # a wall 10 m ahead of the ego, seen at 1 m height
    ground = np.array([[20.0, -8.0, -1.8]])  # a ray down to the ground, beside the wall
    pts, val = sweep(wall, np.eye(4))
    obs.add(np.r_[pts, ground], np.r_[val, True], np.eye(4), 0.0)
    free = obs.free
    row = lambda x: int(np.floor((x - 0.5 + 25.6) / 0.8))  # the grid row of ego-frame x (LiDAR 0.5 m ahead)
    col = int(np.floor(25.6 / 0.8))  # y = 0
    assert free[row(3.0), col] and free[row(8.0), col]  # between the ego and the wall
    assert not free[row(10.0), col] and not free[row(12.0), col]  # the wall, and behind it
    assert not free[row(3.0), col + 10]  # no ray went there (y = 8 m)
    # the ground ray is in the band only while it is above 0.4 m: its first 1.4 / 1.8 of the way
    on_ray = lambda f: (row(0.5 + 20 * f), int(np.floor((-8.0 * f + 25.6) / 0.8)))
    assert free[on_ray(0.55)] and not free[on_ray(0.9)]
    zero = obs.free_maps(torch.zeros(1, 1, 3))[0, 0].bool().numpy()
    assert np.array_equal(zero, free)
    ahead = obs.free_maps(torch.tensor([[[1.6, 0.0, 0.0]]]))[0, 0].bool().numpy()  # two cells forward
    assert np.array_equal(ahead[:-2], free[2:]) and not ahead[-2:].any()


def test_the_imagined_map_counts_only_where_the_sweep_saw_no_empty_cell():
    obs = OwnSweeps(GRID, LIDAR, frames=2)
    wall = np.c_[np.full(41, 10.0), np.linspace(-4, 4, 41)]
    for k in range(2):
        obs.add(*sweep(wall, np.eye(4)), np.eye(4), 0.5 * k)
    sure = lambda a: {"occupancy": torch.ones(a.shape[0], a.shape[1], 64, 64)}  # a model that sees walls everywhere
    a = torch.zeros(1, 2, 3)
    occ = _with_observed(sure, obs, free=True)(a)["occupancy"]
    free, seen = obs.free_maps(a).bool(), obs.maps(a).bool()
    assert free.sum() > 20 and not (free & seen).any()
    assert torch.equal(occ.bool(), ~free)  # cleared where seen empty; the wall (seen) and the unseen keep 1
    assert torch.equal(_with_observed(sure, obs)(a)["occupancy"], torch.ones(1, 2, 64, 64))  # without `free`: as is


def test_clusters_join_chains_and_split_gaps():
    xy = np.array([[0, 0], [0.8, 0], [1.6, 0], [5, 5], [5.5, 5], [20, 0]], float)
    got = sorted(tuple(c.tolist()) for c in clusters(xy))
    assert got == [(0, 1, 2), (3, 4), (5,)]


def test_bad_input():
    for frames in (1, 2.5, True):
        with pytest.raises(ValueError, match="frames must be an integer >= 2"):
            OwnSweeps(GRID, LIDAR, frames=frames)
    with pytest.raises(ValueError, match="radius"):
        OwnSweeps(GRID, LIDAR, radius=0.0)
    with pytest.raises(ValueError, match="lidar_to_ego"):
        OwnSweeps(GRID, np.eye(3))
    with pytest.raises(ValueError, match="LiDAR axes"):
        OwnSweeps(GRID, se2_matrix(0.5, 0.0, 0.1))
    obs = OwnSweeps(GRID, LIDAR)
    for call in (obs.maps, obs.hits, obs.free_maps):
        with pytest.raises(RuntimeError, match="no sweep"):
            call(torch.zeros(1, 2, 3))
    with pytest.raises(ValueError, match=r"points \[N, 3\]"):
        obs.add(np.zeros((5, 2)), np.ones(5, bool), np.eye(4), 0.0)
    obs.add(np.zeros((1, 3)), np.ones(1, bool), np.eye(4), 0.0)
    for call in (obs.maps, obs.hits, obs.free_maps):
        with pytest.raises(ValueError, match=r"\[K, T, 3\]"):
            call(torch.zeros(2, 3))

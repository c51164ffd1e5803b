"""Occupancy calibration (policies/calibration.py) and the risk-aware cost, against slow references."""
import json

import numpy as np
import pytest
import torch

from vidar_world.geometry import ForecastGrid
from vidar_world.policies.calibration import (OccupancyCalibration, auroc, expected_calibration_error, fit_calibration,
                                              fit_logistic, ray_matrix, reliability, visibility)
from vidar_world.policies.costs import CostConfig, OccupancyCost

GRID = ForecastGrid(bev_size=8, z_bins=4, xy_range=8.0)  # 2 m cells, LiDAR at the grid's centre


def _cells_crossed_by_sampling(grid, target: int, samples: int = 20000) -> set:
    """Reference: cells that points spaced finely along LiDAR -> centre of `target` fall in (the target excluded)."""
    C, cell = grid.bev_size, grid.cell_xy
    i, j = divmod(target, C)
    end = np.array([-grid.xy_range + (i + 0.5) * cell, -grid.xy_range + (j + 0.5) * cell])
    f = (np.arange(samples) + 0.5) / samples
    pts = f[:, None] * end[None, :]
    a = np.floor((pts + grid.xy_range) / cell).astype(int)
    return {int(x) * C + int(y) for x, y in a} - {target}


def test_ray_matrix_matches_fine_sampling():
    A = ray_matrix(GRID).to_dense().numpy()
    C = GRID.bev_size
    for target in range(C * C):
        got = set(np.nonzero(A[target])[0].tolist())
        ref = _cells_crossed_by_sampling(GRID, target)
        # sampling can miss a cell the segment only grazes at a corner; the exact clip must contain all sampled cells
        assert ref <= got, (target, ref - got)
        assert len(got - ref) <= 2, (target, got - ref)


def test_visibility_is_the_product_of_free_space_before_each_cell():
    g = torch.Generator().manual_seed(0)
    p = torch.rand(3, GRID.bev_size, GRID.bev_size, generator=g)
    v = visibility(p, GRID)
    A = ray_matrix(GRID).to_dense().numpy()
    flat = p.reshape(3, -1).numpy().astype(np.float64)
    for b in range(3):
        for c in range(GRID.bev_size**2):
            ref = np.prod(1 - flat[b][A[c] > 0])
            assert v.reshape(3, -1)[b, c].item() == pytest.approx(ref, rel=1e-4, abs=1e-6)


def test_visibility_wall_hides_cells_behind_it_only():
    C = GRID.bev_size
    p = torch.zeros(C, C)
    p[6, :] = 1.0  # a wall across the grid at x = +5 m (row 6)
    v = visibility(p, GRID)
    assert torch.all(v[7] < 1e-3)  # behind the wall: hidden
    assert torch.all(v[:6] > 0.999)  # in front and behind the LiDAR: seen
    assert torch.all(v[6, 1:7] > 0.999)  # the wall cells themselves are seen, except where the ray
    assert torch.all(v[6, [0, 7]] < 1e-3)  # to a corner cell crosses its neighbour in the wall first


def test_fit_logistic_recovers_known_coefficients():
    rng = np.random.default_rng(0)
    s, o = rng.normal(size=40000), rng.uniform(size=40000)
    y = rng.uniform(size=s.shape) < 1 / (1 + np.exp(-(1.5 * s - 2.0 + 3.0 * o)))
    X = np.stack([s, np.ones_like(s), o], 1)
    w = fit_logistic(X, y)
    assert w == pytest.approx([1.5, -2.0, 3.0], abs=0.2)  # the generating coefficients, up to sampling noise
    from scipy.optimize import minimize  # the same maximum likelihood by a general-purpose optimiser

    nll = lambda v: np.sum(np.logaddexp(0, X @ v) - y * (X @ v)) + 0.5e-4 * v @ v
    ref = minimize(nll, np.zeros(3), method="BFGS", options={"gtol": 1e-8}).x
    assert w == pytest.approx(ref, abs=2e-3)


def test_reliability_and_ece_by_hand():
    p = np.array([0.05, 0.05, 0.95, 0.95, 0.55])
    y = np.array([0, 1, 1, 1, 0])
    conf, freq, count = reliability(p, y, bins=10)
    assert count[0] == 2 and count[9] == 2 and count[5] == 1 and count.sum() == 5
    assert freq[0] == 0.5 and freq[9] == 1.0 and freq[5] == 0.0
    # ECE = (2 * |0.5 - 0.05| + 2 * |1 - 0.95| + 1 * |0 - 0.55|) / 5
    assert expected_calibration_error(p, y, 10) == pytest.approx((2 * 0.45 + 2 * 0.05 + 0.55) / 5)
    rng = np.random.default_rng(1)
    q = rng.uniform(size=200000)
    assert expected_calibration_error(q, rng.uniform(size=q.shape) < q) < 0.01  # calibrated by construction
    assert expected_calibration_error(q, rng.uniform(size=q.shape) < q**2) > 0.1


def test_auroc_matches_pairwise_count_with_ties():
    rng = np.random.default_rng(2)
    s = rng.integers(0, 5, size=300).astype(float)  # many ties
    y = rng.uniform(size=300) < 0.3 + 0.1 * s
    pos, neg = s[y], s[~y]
    ref = ((pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()) / (len(pos) * len(neg))
    assert auroc(s, y) == pytest.approx(ref)
    assert auroc(s, y) > 0.5
    assert np.isnan(auroc(s, np.zeros(300, bool)))


def _synthetic_maps(n=200, T=2, seed=0):
    """Scores and true maps where cells behind a wall are occupied half the time whatever their score."""
    g = torch.Generator().manual_seed(seed)
    C = GRID.bev_size
    truth = torch.zeros(n, T, C, C, dtype=torch.bool)
    truth[:, :, 6, :] = True  # the wall
    truth[:, :, 7, :] = torch.rand(n, T, C, generator=g) < 0.5  # hidden: a coin
    scores = torch.where(truth, 4.0, -4.0) + 0.5 * torch.randn(n, T, C, C, generator=g)
    scores[:, :, 7, :] = -4.0  # the model never sees behind the wall: low score
    return scores, truth


def test_fitted_calibration_does_not_read_occluded_cells_as_free():
    scores, truth = _synthetic_maps()
    cal = fit_calibration(scores, truth, GRID, near=100.0)
    p, occ = cal.probability(scores, GRID, with_occlusion=True)
    assert occ[:, :, 7].mean() > 0.9 and occ[:, :, 3:5].mean() < 0.2  # behind the wall vs next to the LiDAR
    assert p[:, :, 7].mean().item() == pytest.approx(0.5, abs=0.08)  # the coin, not "free"
    assert p[:, :, 6].mean() > 0.95 and p[:, :, :5].mean() < 0.05
    score_only = torch.sigmoid(cal.score_only[0][0] * scores[:, 0, 7] + cal.score_only[0][1])
    assert score_only.mean() < 0.2  # without the occlusion feature the hidden row reads nearly free


def test_calibration_file_round_trip_and_bad_files(tmp_path):
    scores, truth = _synthetic_maps(n=20)
    cal = fit_calibration(scores, truth, GRID, near=100.0, fitted_on="synthetic")
    path = tmp_path / "cal.json"
    cal.save(path)
    back = OccupancyCalibration.load(path)
    assert np.allclose(back.full, cal.full) and back.fitted_on == "synthetic"
    assert torch.equal(back.probability(scores, GRID), cal.probability(scores, GRID))
    with pytest.raises(FileNotFoundError, match="not found"):
        OccupancyCalibration.load(tmp_path / "missing.json")
    path.write_text('{"score_only": [[1.0, 0.0]], "full": [[1.0]]}')
    with pytest.raises(ValueError, match=r"cal\.json.*\[T, 3\]"):
        OccupancyCalibration.load(path)
    path.write_text(json.dumps(cal.to_dict())[:-10])
    with pytest.raises(ValueError, match="not a valid calibration"):
        OccupancyCalibration.load(path)


def _cost(cfg):
    grid = ForecastGrid(bev_size=32, z_bins=4, xy_range=16.0)
    return OccupancyCost(grid, np.eye(4), cfg), grid


def test_footprint_union_is_max_on_binary_maps_and_the_union_on_probabilities():
    cost_max, grid = _cost(CostConfig(swept=False))
    cost_uni, _ = _cost(CostConfig(swept=False, footprint_union=True))
    occ = (torch.rand(3, 2, 32, 32, generator=torch.Generator().manual_seed(0)) > 0.7).float()
    assert torch.allclose(cost_max.step_terms(occ)[0], cost_uni.step_terms(occ)[0], atol=1e-5)
    mask = cost_uni.collision_mask
    p = torch.zeros(1, 1, 32, 32)
    cells = torch.nonzero(mask)[:2]
    p[0, 0, cells[0, 0], cells[0, 1]] = 0.3
    p[0, 0, cells[1, 0], cells[1, 1]] = 0.5
    assert cost_uni.step_terms(p)[0].item() == pytest.approx(1 - 0.7 * 0.5, abs=1e-5)
    assert cost_max.step_terms(p)[0].item() == pytest.approx(0.5)


def test_cvar_and_chance_constraint_charge_the_crash_probability():
    base = dict(swept=False, footprint_union=True, clearance=0.0, lateral=0.0, yaw=0.0, progress=0.0)
    cost, _ = _cost(CostConfig(**base, risk="cvar", cvar_alpha=0.1))
    mask = cost.collision_mask
    i, j = torch.nonzero(mask)[0]
    occ = torch.zeros(3, 2, 32, 32)
    occ[1, 0, i, j] = 0.02  # 2% crash risk at step 1
    occ[2, :, i, j] = 0.5  # 75% over two steps
    actions = torch.zeros(3, 2, 3)
    costs, terms = cost(actions, occ)
    assert terms["crash_prob"].tolist() == pytest.approx([0.0, 0.02, 0.75], abs=1e-5)
    assert costs.tolist() == pytest.approx([0.0, 100 * 0.02 / 0.1, 100.0], abs=1e-3)  # CVaR_0.1 of a 100-point crash
    chance, _ = _cost(CostConfig(**base, risk="cvar", cvar_alpha=1.0, chance_delta=0.05, chance_penalty=1000.0))
    c2, _ = chance(actions, occ)
    assert c2.tolist() == pytest.approx([0.0, 2.0, 75.0 + 1000.0], abs=1e-3)
    with pytest.raises(ValueError, match="risk"):
        CostConfig(risk="worst")
    with pytest.raises(ValueError, match="cvar_alpha"):
        CostConfig(cvar_alpha=0.0)


class _Cars:
    """Moving cars at constant velocity: `[M, 3]` start poses (x, y, yaw) and `[M, 2]` velocities."""

    def __init__(self, start, vel):
        self.start, self.vel = np.asarray(start, float), np.asarray(vel, float)

    def poses(self, t):
        p = self.start.copy()
        p[:, :2] += self.vel * t
        return p

    def footprints(self, t):
        p = self.poses(t)
        return p[:, :2], np.tile([2.2, 0.9], (len(p), 1)), p[:, 2]


class _World:
    def __init__(self, cars, obstacles=((50.0, 50.0, 1.0, 1.0, 0.0),)):
        from types import SimpleNamespace

        ob = np.asarray(obstacles, float)
        self.town = SimpleNamespace(obstacles=SimpleNamespace(center=ob[:, :2], half=ob[:, 2:4], yaw=ob[:, 4]))
        self.cars = cars


def test_collision_cause_tells_traffic_faults_from_the_ego_s():
    from vidar_world.policies.scoring import collision_cause

    ego = np.eye(4)  # the ego box: centre x = 1.3, half extents (2.25, 0.95)
    behind = _Cars([[1.3 - 2.25 - 2.2 + 0.5, 0.0, 0.0]], [[5.0, 0.0]])  # overlaps the ego's tail, closing at 5 m/s
    assert collision_cause(_World(behind), ego, 1.0 - 1.0, (0.0, 0.0, 0.0)) == "car_rear"
    assert collision_cause(_World(behind), ego, 0.0, (3.0, 0.0, 0.0)) == "car"  # the ego was moving: not standing
    side = _Cars([[1.3, 0.95 + 0.9 - 0.3, np.pi / 2]], [[0.0, -6.0]])  # beside the ego, driving into its flank
    assert collision_cause(_World(side), ego, 0.0, (2.0, 0.0, 0.0)) == "car_side"
    ahead = _Cars([[1.3 + 2.25 + 2.2 - 0.5, 0.0, 0.0]], [[0.0, 0.0]])  # a standing car the ego ran into
    assert collision_cause(_World(ahead), ego, 0.0, (4.0, 0.0, 0.0)) == "car"
    far = _Cars([[30.0, 0.0, 0.0]], [[0.0, 0.0]])
    assert collision_cause(_World(far), ego, 0.0, (4.0, 0.0, 0.0)) is None
    assert collision_cause(_World(far, obstacles=((3.0, 0.0, 0.5, 0.5, 0.0),)), ego, 0.0, (4.0, 0.0, 0.0)) == "static"


def test_static_obstacle_hit_names_what_the_ego_box_overlaps():
    from vidar_world.policies.scoring import static_obstacle_hit

    ego = np.eye(4)  # the ego box: centre x = 1.3, half extents (2.25, 0.95): x in [-0.95, 3.55]
    far = _Cars([[30.0, 0.0, 0.0]], [[0.0, 0.0]])
    pole, trunk, building = (3.4, 0.8, 0.15, 0.15, 0.0), (-0.7, -0.8, 0.25, 0.25, 0.0), (1.3, 3.0, 6.0, 2.5, 0.0)
    assert static_obstacle_hit(_World(far, obstacles=(pole, building)), ego) == ["building", "pole"]
    assert static_obstacle_hit(_World(far, obstacles=(trunk, (1.3, 9.0, 6.0, 2.5, 0.0))), ego) == ["trunk"]
    assert static_obstacle_hit(_World(far, obstacles=((3.9, 0.0, 0.15, 0.15, 0.0),)), ego) == []  # 0.2 m ahead of the nose


def test_wilson_interval_by_hand():
    from vidar_world.policies.scoring import mean_interval, wilson_interval

    lo, hi = wilson_interval(8, 16)
    assert (lo, hi) == pytest.approx((0.2800, 0.7200), abs=1e-4)  # textbook value for 8/16
    lo, hi = wilson_interval(16, 16)
    assert hi == 1.0 and lo == pytest.approx(0.8063, abs=1e-4)
    assert wilson_interval(0, 16)[0] == 0.0
    with pytest.raises(ValueError):
        wilson_interval(3, 2)
    m, lo, hi = mean_interval([1.0, 2.0, 3.0])
    assert m == 2.0 and hi - m == pytest.approx(1.96 / np.sqrt(3))


def test_cvar_planner_takes_less_risk_than_the_expected_cost_planner():
    from vidar_world.policies import CEMPlanner, PlannerConfig
    from vidar_world.policies.rollouts import Box, BoxWorld, make_objective

    grid = ForecastGrid(bev_size=64, z_bins=4, xy_range=25.6)
    world = BoxWorld([Box(x=12.0, y=0.0, length=2.0, width=400.0)], grid)  # a wall across the road, 12 m ahead
    truth = world.rollout(np.eye(4))
    uncertain = lambda actions: {"occupancy": 0.15 * truth(actions)["occupancy"]}  # the model is 15% sure of it
    crash = {}
    for risk in ("expected", "cvar"):
        cost = OccupancyCost(grid, world.lidar_to_ego, CostConfig(collision=30.0, risk=risk, cvar_alpha=0.1), world.footprint)
        objective = make_objective(uncertain, cost)
        plan = CEMPlanner(PlannerConfig(num_samples=64, horizon=4, iterations=3, num_elites=8, seed=0)).plan(objective)
        crash[risk] = float(objective(torch.as_tensor(plan.actions)[None])[1]["crash_prob"][0])
    assert crash["expected"] > 0.1  # 15% of 30 points is worth the progress past the wall
    assert crash["cvar"] < 0.02  # at alpha 0.1 a 15% risk costs the whole crash: it stops short


def test_calibration_refuses_another_checkpoint(tmp_path):
    """A calibration is tied to the weights: another model is refused, a read-out-only re-export of the same
    weights is not (its logits are the same), and an older file-sha256 record is still checked."""
    import hashlib

    from vidar_world import checkpoints as ck
    from vidar_world.model import ViDAR, preset
    from vidar_world.policies.calibration import checkpoint_id

    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    for seed, path in ((0, a), (1, b)):
        torch.manual_seed(seed)
        m = ViDAR(preset("tiny", null_logit=True))
        ck.save_checkpoint(path, model=m, model_config=m.config, step=0)
    ck.export_weights(a, tmp_path / "a_offset.pt", half=False, readout={"readout_null_offset": -0.5})
    scores, truth = _synthetic_maps(n=10)
    cal = fit_calibration(scores, truth, GRID, near=100.0, checkpoint=checkpoint_id(a))
    cal.check_checkpoint(a)
    cal.check_checkpoint(tmp_path / "a_offset.pt")
    with pytest.raises(ValueError, match="refit"):
        cal.check_checkpoint(b)
    ck.export_weights(a, tmp_path / "a_half.pt")  # fp16 weights are other weights
    with pytest.raises(ValueError, match="refit"):
        cal.check_checkpoint(tmp_path / "a_half.pt")
    cal.checkpoint = hashlib.sha256(a.read_bytes()).hexdigest()[:16]  # a calibration of before the weights key
    cal.check_checkpoint(a)
    with pytest.raises(ValueError, match="refit"):
        cal.check_checkpoint(tmp_path / "a_offset.pt")


def test_checkpoint_id_counts_a_later_config_key_only_where_it_is_set(tmp_path):
    """A config written before `occupancy_weight` (or a later key) existed hashes as one that holds its default (the shipped
    calibrations of older checkpoints stay valid), and setting it gives another id."""
    import dataclasses

    from vidar_world import checkpoints as ck
    from vidar_world.config_utils import to_dict
    from vidar_world.model import ViDAR, preset
    from vidar_world.policies.calibration import checkpoint_id

    torch.manual_seed(0)
    m = ViDAR(preset("tiny", null_logit=True))
    from vidar_world.policies.calibration import _LATER_KEYS

    assert {"occupancy_weight", "occupancy_range", "moving_weight", "motion_features"} <= set(_LATER_KEYS)
    old = {k: v for k, v in to_dict(m.config).items() if k not in _LATER_KEYS}
    ids = []
    for name, cfg in (("old", old), ("default", m.config), ("set", dataclasses.replace(m.config, occupancy_weight=1.0)),
                      ("moving", dataclasses.replace(m.config, occupancy_weight=1.0, moving_weight=2.0))):
        ck.save_checkpoint(tmp_path / f"{name}.pt", model=m, model_config=cfg, step=0)
        ids.append(checkpoint_id(tmp_path / f"{name}.pt"))
    assert ids[0] == ids[1] != ids[2] != ids[3]


@pytest.mark.parametrize("name", ["DEFAULT_CHECKPOINT", "V8_CHECKPOINT", "V7_CHECKPOINT", "V6_CHECKPOINT", "V4_CHECKPOINT",
                                  "FAST_CHECKPOINT"])
def test_shipped_calibration_belongs_to_the_shipped_checkpoint(name):
    from vidar_world import checkpoints

    path = getattr(checkpoints, name)
    cal = OccupancyCalibration.load(path.with_suffix(".calibration.json"))
    cal.check_checkpoint(path)
    assert cal.horizons == 6


def test_risk_steps_keep_the_cvar_charge_on_the_committed_steps():
    base = dict(swept=False, clearance=0.0, lateral=0.0, yaw=0.0, progress=0.0, risk="cvar", cvar_alpha=0.1)
    cost, _ = _cost(CostConfig(**base, risk_steps=1))
    i, j = torch.nonzero(cost.collision_mask)[0]
    occ = torch.zeros(2, 2, 32, 32)
    occ[0, 0, i, j] = 0.05  # risk in the committed step: CVaR, 100 * 0.05 / 0.1
    occ[1, 1, i, j] = 0.05  # risk one step later: the expected cost, 0.95 * 100 * 0.05
    costs, terms = cost(torch.zeros(2, 2, 3), occ)
    assert costs.tolist() == pytest.approx([50.0, 0.95 * 5.0], abs=1e-3)
    assert terms["crash_prob"].tolist() == pytest.approx([0.05, 0.0], abs=1e-6)
    with pytest.raises(ValueError, match="risk_steps"):
        CostConfig(risk_steps=0)

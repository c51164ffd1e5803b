import numpy as np
import pytest
import torch

from vidar_world import baselines, metrics
from vidar_world.geometry import ForecastGrid, apply_action, se2_matrix, transform_points


def brute_force_cd(p, g):
    d = ((p[:, None, :] - g[None, :, :]) ** 2).sum(-1)
    return 0.5 * (d.min(1).mean() + d.min(0).mean())


def test_chamfer_equals_brute_force():
    rng = np.random.default_rng(0)
    for n, m in [(1, 1), (7, 300), (400, 50), (513, 512)]:
        p = rng.uniform(-40, 40, size=(n, 3)) * [1, 1, 0.05]
        g = rng.uniform(-40, 40, size=(m, 3)) * [1, 1, 0.05]
        assert metrics.chamfer_distance(p, g) == pytest.approx(brute_force_cd(p, g), rel=1e-10)
    # symmetric, zero on identical clouds, torch input accepted
    assert metrics.chamfer_distance(g, p) == pytest.approx(metrics.chamfer_distance(p, g))
    assert metrics.chamfer_distance(torch.tensor(g), torch.tensor(g)) == 0.0


def test_chamfer_crops_to_forecast_volume():
    grid = ForecastGrid()
    g = np.array([[1.0, 2.0, 0.0], [10.0, -5.0, -1.0]])
    far = np.array([[60.0, 0.0, 0.0], [0.0, 0.0, 4.0], [0.0, -51.2 - 1e-3, 0.0]])  # all outside the volume
    p = np.concatenate([g + 0.1, far])
    expected = brute_force_cd(g + 0.1, g)
    assert metrics.chamfer_distance(p, g, grid) == pytest.approx(expected)
    assert metrics.chamfer_distance(p, g, crop=False) > expected
    assert len(metrics.crop_to_grid(p, grid)) == 2
    assert len(metrics.crop_to_grid(p, grid, valid=np.array([1, 0, 1, 1, 1], bool))) == 1


def test_chamfer_empty_and_bad_input():
    g = np.ones((3, 3))
    assert metrics.chamfer_distance(np.zeros((0, 3)), np.zeros((0, 3))) == 0.0
    assert np.isnan(metrics.chamfer_distance(np.zeros((0, 3)), g))
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        metrics.chamfer_distance(np.ones((3, 2)), g)
    with pytest.raises(ValueError, match="NaN"):
        metrics.chamfer_distance(np.full((2, 3), np.nan), g)


def test_depth_errors():
    gt = np.array([10.0, 20.0, 0.0, 5.0])
    pred = np.array([11.0, 18.0, 3.0, 5.0])
    e = metrics.depth_errors(pred, gt)  # gt 0 = no return, skipped
    assert e["num_rays"] == 3
    assert e["l1"] == pytest.approx((1 + 2 + 0) / 3)
    assert e["absrel"] == pytest.approx((0.1 + 0.1 + 0) / 3)
    e = metrics.depth_errors(pred, gt, valid=np.array([True, False, True, False]))
    assert e["num_rays"] == 1 and e["l1"] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        metrics.depth_errors(pred[:2], gt)


def test_ray_depths_from_points():
    dirs = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    pts = np.array([[12.0, 0.05, 0], [0, 0, 7.0]])
    depth, hit = metrics.ray_depths_from_points(pts, dirs, max_angle=0.01)
    assert hit.tolist() == [True, False, True]
    assert depth[0] == pytest.approx(np.hypot(12, 0.05)) and depth[2] == 7.0


def test_lidar_copy_static_scene_is_exact():
    # A static world seen from a LiDAR mounted off the rear axle: copying the
    # current sweep into future frames by the known motion reproduces what the
    # future LiDAR would see of the same points (lever arm included).
    rng = np.random.default_rng(1)
    L = se2_matrix(1.2, 0.3, 0.0)
    L[2, 3] = 1.8
    world = rng.uniform(-30, 30, size=(200, 3))
    pose0 = se2_matrix(5.0, -3.0, 0.4)
    actions = np.array([[4.0, 0.2, 0.3], [5.0, -0.1, -0.5], [3.0, 0.0, 0.1]])
    to_lidar = lambda pose: np.linalg.inv(pose @ L)
    cur = transform_points(to_lidar(pose0), world)
    futures = baselines.lidar_copy(cur, np.ones(200, bool), actions, L)
    pose = pose0
    for a, pred in zip(actions, futures):
        pose = apply_action(pose, a)
        assert np.allclose(pred, transform_points(to_lidar(pose), world), atol=1e-9)


def test_ground_plane_prior():
    L = np.eye(4)
    L[2, 3] = 2.0
    dirs = np.array([[1.0, 0, -1.0], [1.0, 0, 0.0], [0, 1.0, 0.5], [1.0, 0.0, -0.01]])
    pts = baselines.ground_plane_prior(dirs, L, max_range=70.0)
    assert pts.shape == (1, 3)  # horizon/upward rays and the far ray (200 m) return nothing
    assert np.allclose(pts[0], [2.0, 0.0, -2.0])
    with pytest.raises(ValueError):
        baselines.ground_plane_depth(dirs, -1.0)


def test_chamfer_terms_by_range_split_the_distance_as_a_brute_force_does():
    rng = np.random.default_rng(3)
    grid = ForecastGrid()
    p = rng.uniform(-60, 60, size=(300, 3)) * [1, 1, 0.05]  # some outside the volume: cropped, as the CD does
    g = rng.uniform(-60, 60, size=(200, 3)) * [1, 1, 0.05]
    edges = [0, 10, 25, 40, 80]
    t = metrics.chamfer_terms_by_range(p, g, edges, grid)
    assert t["pred_to_gt"].sum() + t["gt_to_pred"].sum() == pytest.approx(metrics.chamfer_distance(p, g, grid), rel=1e-10)
    # each bin against the obvious loop: cropped points, dense distances, bin by horizontal range
    P, G = metrics.crop_to_grid(p, grid), metrics.crop_to_grid(g, grid)
    d = ((P[:, None] - G[None]) ** 2).sum(-1)
    for k in range(len(edges) - 1):
        rp, rg = np.hypot(P[:, 0], P[:, 1]), np.hypot(G[:, 0], G[:, 1])
        ip, ig = (rp >= edges[k]) & (rp < edges[k + 1]), (rg >= edges[k]) & (rg < edges[k + 1])
        assert t["pred_to_gt"][k] == pytest.approx(0.5 * d.min(1)[ip].sum() / len(P), rel=1e-10, abs=1e-12)
        assert t["gt_to_pred"][k] == pytest.approx(0.5 * d.min(0)[ig].sum() / len(G), rel=1e-10, abs=1e-12)
        assert (t["pred_count"][k], t["gt_count"][k]) == (ip.sum(), ig.sum())
    # bins that leave points out leave their distance out; bad edges and one empty cloud are named
    near = metrics.chamfer_terms_by_range(p, g, [0, 10], grid)
    assert near["gt_to_pred"][0] == pytest.approx(t["gt_to_pred"][0])
    with pytest.raises(ValueError, match="increasing"):
        metrics.chamfer_terms_by_range(p, g, [10, 0], grid)
    empty = metrics.chamfer_terms_by_range(p[:0], g, edges, grid)
    assert np.isnan(empty["gt_to_pred"]).all() and empty["gt_count"].sum() == len(G)
    none = metrics.chamfer_terms_by_range(p[:0], g[:0], edges, grid)
    assert (none["pred_to_gt"] == 0).all() and (none["gt_to_pred"] == 0).all()  # as chamfer_distance: 0.0

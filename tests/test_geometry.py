import numpy as np
import pytest
import torch

from vidar_world import geometry as g
from vidar_world.config_utils import from_dict


def test_wrap_angle_interval_numpy_torch_float():
    a = np.array([-np.pi, np.pi, 3 * np.pi, -3 * np.pi + 1e-9, 0.1, 7.0])
    w = g.wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a))
    assert g.wrap_angle(-np.pi) == pytest.approx(np.pi)
    assert torch.allclose(g.wrap_angle(torch.tensor(a)), torch.tensor(w))


def test_actions_roundtrip_through_poses():
    rng = np.random.default_rng(0)
    pose = g.se2_matrix(3.0, -2.0, 2.9)
    poses, acts = [pose], rng.uniform([-1, -0.5, -0.6], [8, 0.5, 0.6], size=(6, 3))
    for a in acts:
        poses.append(g.apply_action(poses[-1], a))
    assert np.allclose(g.actions_from_poses(np.stack(poses)), acts, atol=1e-12)


def test_lidar_motion_lever_arm():
    # A pure yaw of the ego about its origin moves a LiDAR mounted 1 m ahead sideways.
    L = np.eye(4)
    L[0, 3] = 1.0
    T = g.lidar_motion((0.0, 0.0, np.pi / 2), L)
    # The current LiDAR origin, seen from the previous LiDAR frame: ego origin is at (-1, 0),
    # the new LiDAR sits 1 m along the rotated x axis = (0, 1) in the ego frame -> (-1, 1) in the old LiDAR frame.
    assert np.allclose(g.transform_points(T, np.zeros(3)), [-1.0, 1.0, 0.0])


def test_forecast_grid():
    grid = g.ForecastGrid(bev_size=64, z_bins=16)
    assert grid.cell_xy == pytest.approx(1.6) and grid.cell_z == pytest.approx(0.5)
    assert grid.contains(np.array([[0, 0, 0], [51.2, 0, 0], [0, 0, -5.0]])).tolist() == [True, False, True]
    with pytest.raises(ValueError, match="bev_size"):
        g.ForecastGrid(bev_size=0)


def test_from_dict_rejects_unknown_key():
    with pytest.raises(ValueError, match="bev_sise"):
        from_dict(g.ForecastGrid, {"bev_sise": 3})
    assert from_dict(g.ForecastGrid, {"bev_size": 32}).bev_size == 32

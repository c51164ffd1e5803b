"""Ray waypoints, trilinear reads and the argmax read-out of the forecast volume."""
import math

import numpy as np
import pytest
import torch

from vidar_world.geometry import ForecastGrid
from vidar_world.raycast import num_waypoints, ray_waypoints, read_out, trilinear

GRID = ForecastGrid(bev_size=8, z_bins=4, xy_range=6.4, z_min=-2.0, z_max=2.0)  # 1.6 m x 1.6 m x 1 m voxels


def slow_trilinear(vol, p, grid):
    """Loop reference: values at voxel centres, clamped to the outermost centres."""
    Z, H, W = vol.shape
    u = (p[0] + grid.xy_range) / grid.cell_xy - 0.5  # row (x)
    v = (p[1] + grid.xy_range) / grid.cell_xy - 0.5  # col (y)
    w = (p[2] - grid.z_min) / grid.cell_z - 0.5  # bin (z)
    u, v, w = min(max(u, 0), H - 1), min(max(v, 0), W - 1), min(max(w, 0), Z - 1)
    i0, j0, k0 = int(math.floor(u)), int(math.floor(v)), int(math.floor(w))
    out = 0.0
    for di in (0, 1):
        for dj in (0, 1):
            for dk in (0, 1):
                i, j, k = min(i0 + di, H - 1), min(j0 + dj, W - 1), min(k0 + dk, Z - 1)
                wt = (u - i0 if di else 1 - (u - i0)) * (v - j0 if dj else 1 - (v - j0)) * (w - k0 if dk else 1 - (w - k0))
                out += wt * float(vol[k, i, j])
    return out


def test_trilinear_matches_loop_reference():
    g = torch.Generator().manual_seed(0)
    vol = torch.randn(2, 4, 8, 8, generator=g, dtype=torch.float64)
    lo, hi = torch.tensor(GRID.lower), torch.tensor(GRID.upper)
    pts = lo + (hi - lo) * torch.rand(2, 50, 3, generator=g, dtype=torch.float64)
    pts[0, 0] = torch.tensor([-6.39, 6.39, 1.99], dtype=torch.float64)  # corner: border clamp
    pts[0, 1] = torch.tensor([0.8, -0.8, -1.5], dtype=torch.float64)  # exactly a voxel centre
    got = trilinear(vol, pts, GRID)
    for b in range(2):
        for n in range(50):
            assert got[b, n].item() == pytest.approx(slow_trilinear(vol[b], pts[b, n].tolist(), GRID), abs=1e-9)
    assert got[0, 1].item() == pytest.approx(vol[0, 0, 4, 3].item())


def test_waypoints_are_one_voxel_apart():
    d = torch.tensor([[1.0, 0, 0], [0, 0, -1.0], [1.0, 1.0, 0]])
    pts, depth, inside = ray_waypoints(d, GRID)
    M = num_waypoints(GRID)
    assert pts.shape == (3, M, 3) and M == math.ceil(math.sqrt(4 ** 2 + 4 ** 2 + 2 ** 2))
    assert torch.allclose(depth[0, :3], torch.tensor([1.6, 3.2, 4.8]))  # along x: 1.6 m voxels
    assert torch.allclose(depth[1, :2], torch.tensor([1.0, 2.0]))  # along z: 1 m bins
    assert torch.allclose(depth[2, 1] - depth[2, 0], torch.tensor(1.6))  # unit length in voxel space
    assert inside[0].sum() == 3  # 1.6, 3.2, 4.8 inside 6.4; 6.4 is outside (half-open)
    assert inside[1].sum() == 2  # -1 m and -2 m: the lower face is inside [-2, 2)
    assert np.array_equal(GRID.contains(pts.numpy()), inside.numpy())
    with pytest.raises(ValueError, match="non-zero"):
        ray_waypoints(torch.zeros(1, 3), GRID)


def test_read_out_puts_the_point_where_logits_peak():
    logits = torch.zeros(1, 4, 8, 8)
    logits[0, 2, 6, 4] = 10.0  # voxel centre (x=4.0, y=0.8, z=0.5)
    target = torch.tensor([4.0, 0.8, 0.5])
    d = torch.stack([target, torch.tensor([-1.0, 0.0, 0.0])])
    pts, depth, valid = read_out(logits, d, GRID)
    assert pts.shape == (1, 2, 3)
    _, wd, _ = ray_waypoints(target[None], GRID)
    best = (wd[0] - target.norm()).abs().argmin()
    assert depth[0, 0] == pytest.approx(wd[0, best].item())
    assert (pts[0, 0] - target).norm() < 0.5 * 1.6 * math.sqrt(3)  # within the peak voxel's waypoint
    assert valid[0, 0]
    # The -x ray sees flat logits: argmax is the first waypoint (ties -> first), still valid.
    assert depth[0, 1] == pytest.approx(1.6) and valid[0, 1]


def test_read_out_validity_rule_and_chunking():
    logits = torch.zeros(1, 4, 8, 8)
    logits[0, :, 7, :] = 5.0  # the far +x row: rays along +x peak at their last in-volume waypoint
    d = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, -0.05]])
    _, _, valid = read_out(logits, d, GRID)
    assert not valid[0, 0]
    logits2 = torch.zeros(1, 4, 8, 8)
    logits2[0, :, 5, :] = 0.5
    _, _, v1 = read_out(logits2, d, GRID)
    _, _, v2 = read_out(logits2, d, GRID, min_logit=1.0)
    assert v1.all() and not v2.any()
    g = torch.Generator().manual_seed(1)
    vol = torch.randn(3, 4, 8, 8, generator=g)
    dirs = torch.randn(3, 37, 3, generator=g)
    a = read_out(vol, dirs, GRID, chunk=14)  # 14 // 3 = 4 rays per chunk
    b = read_out(vol, dirs, GRID, chunk=4096)
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    # [N, 3] directions are shared by the batch.
    shared = read_out(vol, dirs[0], GRID)
    assert torch.equal(shared[1][0], b[1][0])


def test_read_out_bad_input():
    with pytest.raises(ValueError, match="logits"):
        read_out(torch.zeros(1, 3, 8, 8), torch.ones(2, 3), GRID)
    with pytest.raises(ValueError, match="directions"):
        read_out(torch.zeros(2, 4, 8, 8), torch.ones(3, 2, 3), GRID)


def test_shared_directions_fast_path_equals_per_batch_path():
    g = torch.Generator().manual_seed(2)
    vol = torch.randn(3, 4, 8, 8, generator=g)
    vol[1, 2, 5, 3] = 20.0
    dirs = torch.randn(50, 3, generator=g)
    fast = read_out(vol, dirs, GRID)  # [N, 3]: cached sparse plan
    slow = read_out(vol, dirs[None].expand(3, -1, -1), GRID)  # [B, N, 3]: grid_sample path
    assert torch.allclose(fast[0], slow[0], atol=1e-5) and torch.allclose(fast[1], slow[1], atol=1e-5)
    assert torch.equal(fast[2], slow[2])
    again = read_out(vol, dirs, GRID)  # from the cache
    assert torch.equal(again[1], fast[1])

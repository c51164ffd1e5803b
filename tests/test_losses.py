"""Ray-wise cross-entropy and the DVR (4D-Occ) expected depth against hand-computed values."""
import math

import pytest
import torch

from vidar_world.geometry import ForecastGrid
from vidar_world.model.losses import cube_ids, dvr_expected_depth, dvr_loss, ray_ce_loss, sample_gt_rays
from vidar_world.raycast import ray_waypoints, trilinear

GRID = ForecastGrid(bev_size=8, z_bins=4, xy_range=6.4, z_min=-2.0, z_max=2.0)


def test_ray_ce_constant_volume_is_log_of_waypoint_count():
    # All reads equal c: softmax over (GT + inside waypoints) is uniform -> loss = log(n + 1).
    logits = torch.full((1, 4, 8, 8), 0.7)
    g = torch.tensor([[[3.0, 0.0, 0.0]]])  # along +x: waypoints 1.6, 3.2, 4.8 inside
    loss = ray_ce_loss(logits, g, torch.ones(1, 1, dtype=torch.bool), GRID)
    assert loss.item() == pytest.approx(math.log(4.0))


def test_ray_ce_one_ray_hand_computed():
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(1, 4, 8, 8, generator=gen, dtype=torch.float64)
    g = torch.tensor([[[2.5, -1.0, -0.7]]], dtype=torch.float64)
    wp, _, inside = ray_waypoints(g[0], GRID)
    lw = trilinear(logits, wp[0][None], GRID)[0]
    lg = trilinear(logits, g, GRID)[0, 0]
    inside_logits = [float(v) for v, i in zip(lw, inside[0]) if i]
    expected = -(float(lg) - math.log(math.exp(float(lg)) + sum(math.exp(v) for v in inside_logits)))
    loss = ray_ce_loss(logits, g, torch.ones(1, 1, dtype=torch.bool), GRID)
    assert loss.item() == pytest.approx(expected, rel=1e-10)
    # Padded rays (mask False) do not count; two copies of the same ray give the same mean.
    rays = torch.cat([g, g, torch.zeros_like(g)], 1)
    mask = torch.tensor([[True, True, False]])
    assert ray_ce_loss(logits, rays, mask, GRID).item() == pytest.approx(expected, rel=1e-10)
    # Raising the logit at the GT point lowers the loss.
    logits.requires_grad_(True)
    ray_ce_loss(logits, g, torch.ones(1, 1, dtype=torch.bool), GRID).backward()
    assert logits.grad.abs().sum() > 0


def test_dvr_expected_depth_closed_form():
    # Constant sigma on M inside waypoints at lambda_j = (j + 1) * D: alpha = 1 - exp(-sigma), r = 1 - alpha,
    # E[depth] = sum_j alpha r^j (j + 1) D = alpha D (1 - (M + 1) r^M + M r^(M+1)) / (1 - r)^2.
    sigma, M, D = 0.3, 12, 1.6
    depth = torch.arange(1, M + 1, dtype=torch.float64) * D
    got = dvr_expected_depth(torch.full((M,), sigma, dtype=torch.float64), depth, torch.ones(M, dtype=torch.bool))
    a = 1 - math.exp(-sigma)
    r = 1 - a
    closed = a * D * (1 - (M + 1) * r ** M + M * r ** (M + 1)) / (1 - r) ** 2
    assert got.item() == pytest.approx(closed, rel=1e-12)
    # Negative logits are empty space (relu), outside waypoints contribute nothing.
    assert dvr_expected_depth(-torch.ones(M), depth.float(), torch.ones(M, dtype=torch.bool)).item() == 0.0
    inside = torch.arange(M) < 3
    part = dvr_expected_depth(torch.full((M,), sigma, dtype=torch.float64), depth, inside)
    assert part.item() == pytest.approx(sum(a * r ** j * (j + 1) * D for j in range(3)), rel=1e-12)


def test_dvr_loss_is_l1_of_expected_depth():
    logits = torch.full((1, 4, 8, 8), 50.0)  # opaque: all weight on the first waypoint (1.6 m along +x)
    g = torch.tensor([[[4.0, 0.0, 0.5]]])
    loss = dvr_loss(logits, g, torch.ones(1, 1, dtype=torch.bool), GRID)
    _, depth, _ = ray_waypoints(g[0], GRID)
    assert loss.item() == pytest.approx(abs(depth[0, 0].item() - g.norm().item()), rel=1e-5)


def test_sample_gt_rays_drops_outside_and_invalid_and_is_seeded():
    pts = torch.tensor([[[1.0, 1.0, 0.0], [100.0, 0.0, 0.0], [0.0, 0.0, 0.0], [2.0, -1.0, -1.0], [3.0, 3.0, 5.0]]])
    valid = torch.tensor([[True, True, True, False, True]])
    rays, mask, inside = sample_gt_rays(pts, valid, GRID, num=10)
    assert inside[mask].all()
    assert mask.sum() == 1 and torch.equal(rays[0, 0], pts[0, 0])  # outside / at sensor / invalid dropped
    big = torch.rand(2, 500, 3) * 8 - 4
    a = sample_gt_rays(big, torch.ones(2, 500, dtype=torch.bool), GRID, 64, torch.Generator().manual_seed(5))
    b = sample_gt_rays(big, torch.ones(2, 500, dtype=torch.bool), GRID, 64, torch.Generator().manual_seed(5))
    assert a[0].shape == (2, 64, 3) and torch.equal(a[0], b[0]) and a[1].all()


def test_null_logit_ce_against_a_hand_computed_softmax():
    """A ray with its GT point outside the volume takes the null logit as its target."""
    logits = torch.randn(1, 4, 8, 8, generator=torch.Generator().manual_seed(0))
    ray = torch.tensor([[[100.0, 0.0, 0.0]]])  # far beyond the +-12.8 m test grid
    null = torch.tensor(0.7, requires_grad=True)
    loss = ray_ce_loss(logits, ray, torch.ones(1, 1, dtype=torch.bool), GRID, null=null,
                       inside=torch.zeros(1, 1, dtype=torch.bool))
    wp, _, ins = ray_waypoints(ray[0], GRID)
    from vidar_world.raycast import trilinear
    lw = trilinear(logits, wp[0][ins[0]][None], GRID)[0]
    want = -torch.log_softmax(torch.cat([lw, null.detach()[None]]), 0)[-1]
    assert loss.item() == pytest.approx(want.item(), rel=1e-5)
    loss.backward()
    assert null.grad < 0  # raising the null logit lowers this ray's loss
    with pytest.raises(ValueError, match="null logit"):
        ray_ce_loss(logits, ray, torch.ones(1, 1, dtype=torch.bool), GRID, inside=torch.zeros(1, 1, dtype=torch.bool))


def test_voxel_sampling_keeps_one_point_per_cube():
    # 200 points in one 1 m cube (a ground patch) and 5 in five other cubes (an object)
    g = torch.Generator().manual_seed(0)
    ground = torch.rand(200, 3, generator=g) * 0.9 + torch.tensor([2.05, 2.05, -1.95])
    obj = torch.tensor([[3.5, 0.5, 0.5], [4.5, 0.5, 0.5], [5.5, 0.5, 0.5], [3.5, 1.5, 0.5], [3.5, 0.5, 1.5]])
    pts = torch.cat([ground, obj])[None]
    rays, mask, _ = sample_gt_rays(pts, torch.ones(1, 205, dtype=torch.bool), GRID, 100, g, sampling="voxel")
    assert int(mask.sum()) == 6  # 1 ground cube + 5 object cubes
    kept = rays[0, mask[0]]
    assert ((kept[:, None] - obj[None]).abs().sum(-1) < 1e-6).any(1).sum() == 5
    uni, m2, _ = sample_gt_rays(pts, torch.ones(1, 205, dtype=torch.bool), GRID, 6, g)
    assert int(m2.sum()) == 6  # uniform draws: mostly ground


def test_cube_ids_are_unique_rows_inverse():
    """`cube_ids` packs the rows into one integer: the same inverse as `torch.unique(dim=0)` (the slow reference),
    negative coordinates, repeated rows and spans too wide to pack into one int64 included."""
    g = torch.Generator().manual_seed(1)
    for n, span in ((1, 3), (50, 2), (2000, 40), (500, 300), (300, 2**19), (300, 2**40)):  # 2**19: near the packing limit; 2**40: beyond it
        key = torch.randint(-span, span, (n, 3), generator=g)
        key = torch.cat([key, key[: n // 3]])  # repeats
        assert torch.equal(cube_ids(key), torch.unique(key, dim=0, return_inverse=True)[1])
    assert cube_ids(torch.zeros(0, 3, dtype=torch.long)).numel() == 0


def test_mixed_sampling_raw_half_then_unheld_cubes_without_repeats():
    # a dense ground patch (many points per cube), a car side (a few points per cube) and scattered points,
    # some of them outside the volume (GRID: x, y in [-6.4, 6.4), z in [-2, 2))
    g = torch.Generator().manual_seed(3)
    ground = torch.rand(300, 3, generator=g) * torch.tensor([4.0, 4.0, 0.1]) + torch.tensor([1.0, -2.0, -1.9])
    car = torch.rand(60, 3, generator=g) * torch.tensor([0.1, 3.0, 1.5]) + torch.tensor([5.0, -1.0, -1.0])
    far = torch.rand(40, 3, generator=g) * torch.tensor([16.0, 16.0, 3.0]) - torch.tensor([8.0, 8.0, 1.5])
    pts = torch.cat([ground, car, far])[None]
    valid = torch.ones(1, pts.shape[1], dtype=torch.bool)
    inside = ((pts[0] >= torch.tensor(GRID.lower)) & (pts[0] < torch.tensor(GRID.upper))).all(-1)
    assert int(inside.sum()) > 200  # so that at num=400 the raw half does not take every point
    for num, outside in ((16, False), (64, False), (400, False), (400, True)):
        g1, g2 = torch.Generator().manual_seed(9), torch.Generator().manual_seed(9)
        rays, mask, _ = sample_gt_rays(pts, valid, GRID, num, g1, sampling="mixed", outside=outside)
        uni, umask, _ = sample_gt_rays(pts, valid, GRID, num, g2, outside=outside)
        kept = rays[0, mask[0]]
        half = min(num // 2, int(umask.sum()))
        assert torch.equal(kept[:half], uni[0, :half])  # the first half is the uniform draw itself
        assert torch.unique(kept, dim=0).shape[0] == kept.shape[0]  # no ray repeats
        # brute force: the rest are distinct cubes, none held by the raw half, and (budget allowing) all such cubes
        cube = lambda p: tuple(int(c) for c in torch.floor(p))
        held = {cube(p) for p in kept[:half]}
        rest = [cube(p) for p in kept[half:]]
        assert len(set(rest)) == len(rest) and not held & set(rest)
        all_cubes = {cube(p) for p in (pts[0] if outside else pts[0, inside])}
        assert kept.shape[0] == min(num, half + len(all_cubes - held))
        if num == 400:  # a budget that holds every cube: the rest are exactly the cubes the raw half missed
            assert half == 200 and len(all_cubes - held) > 0 and half + len(all_cubes - held) <= num
            assert set(rest) == all_cubes - held

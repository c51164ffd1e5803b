"""The column BCE (`ModelConfig.occupancy_weight`): its targets from a true sweep and its loss against
slow loop references, and its place in `ViDAR.loss`."""
import math

import pytest
import torch

from vidar_world.geometry import ForecastGrid
from vidar_world.model.losses import band_bins, column_bce_loss, seen_obstacle_map

GRID = ForecastGrid(bev_size=8, z_bins=4, xy_range=6.4, z_min=-2.0, z_max=2.0)  # 1.6 m cells, 1 m bins
MOUNT = torch.eye(4)
MOUNT[2, 3] = 1.5  # the LiDAR 1.5 m above the ground: ego z = LiDAR z + 1.5


def reference_map(points, valid, mount_z, grid, band, max_range, bins):
    """Loops: per column, its azimuth bin's nearest band return and farthest return, as the docstring says."""
    C, cell = grid.bev_size, grid.cell_xy
    az = lambda x, y: min(int((math.atan2(y, x) + math.pi) / (2 * math.pi) * bins), bins - 1)
    pts = [tuple(map(float, p)) for p, v in zip(points, valid) if v]
    target, labeled = torch.zeros(C, C), torch.zeros(C, C, dtype=torch.bool)
    for i in range(C):
        for j in range(C):
            x, y = -grid.xy_range + (i + 0.5) * cell, -grid.xy_range + (j + 0.5) * cell
            occupied = any(band[0] <= p[2] + mount_z <= band[1] and math.hypot(p[0], p[1]) > 1e-3
                           and math.floor((p[0] + grid.xy_range) / cell) == i
                           and math.floor((p[1] + grid.xy_range) / cell) == j for p in pts)
            same = [p for p in pts if az(p[0], p[1]) == az(x, y)]
            first = min([math.hypot(p[0], p[1]) for p in same if band[0] <= p[2] + mount_z <= band[1]
                         and math.hypot(p[0], p[1]) > 1e-3], default=math.inf)
            far = max([math.hypot(p[0], p[1]) for p in same], default=0.0)
            free = math.hypot(x, y) < min(first, far) - cell and not occupied
            target[i, j] = float(occupied)
            labeled[i, j] = math.hypot(x, y) <= max_range and (occupied or free)
    return target, labeled


def test_seen_obstacle_map_matches_the_loop_reference():
    gen = torch.Generator().manual_seed(0)
    B, N = 2, 120
    pts = torch.rand(B, N, 3, generator=gen) * torch.tensor([16.0, 16.0, 3.0]) - torch.tensor([8.0, 8.0, 1.6])
    valid = torch.rand(B, N, generator=gen) > 0.2
    L = MOUNT[None].repeat(B, 1, 1)
    L[1, 2, 3] = 1.0  # another mount height in the same batch
    target, labeled = seen_obstacle_map(pts, valid, L, GRID, band=(0.4, 2.5), max_range=6.0, azimuth_bins=24)
    for b in range(B):
        t_ref, l_ref = reference_map(pts[b], valid[b], float(L[b, 2, 3]), GRID, (0.4, 2.5), 6.0, 24)
        assert torch.equal(labeled[b], l_ref)
        assert torch.equal(target[b][labeled[b]], t_ref[l_ref])
    assert 0 < int((target * labeled).sum()) < int(labeled.sum())  # both classes occur


def test_a_wall_ahead_frees_the_columns_before_it_and_hides_those_behind():
    # A wall 4.0-4.8 m ahead (band height), ground returns everywhere up to 6 m in the other directions.
    ys = torch.linspace(-1.0, 1.0, 21)
    wall = torch.stack([torch.full_like(ys, 4.4), ys, torch.zeros_like(ys)], -1)  # LiDAR z 0 -> 1.5 m up
    ang = torch.linspace(-math.pi, math.pi, 721)
    ground = torch.stack([6.0 * torch.cos(ang), 6.0 * torch.sin(ang), torch.full_like(ang, -1.5)], -1)
    ground = ground[(ground[:, 0] < 0) | (ground[:, 1].abs() > 1.5)]  # the wall hides the ground behind it
    pts = torch.cat([wall, ground])[None]
    target, labeled = seen_obstacle_map(pts, torch.ones(pts.shape[:2], dtype=torch.bool), MOUNT[None], GRID,
                                        max_range=20.0)
    ahead = lambda x: 4 + int(math.floor(x / GRID.cell_xy))  # the row of x metres ahead
    centre = 4  # the column of y in [0, 1.6)
    assert labeled[0, ahead(4.4), centre] and target[0, ahead(4.4), centre] == 1  # the wall
    assert labeled[0, ahead(0.8), centre] and target[0, ahead(0.8), centre] == 0  # seen free before it
    assert not labeled[0, ahead(5.6), centre]  # behind it: unknown
    assert labeled[0, ahead(-3.2), centre] and target[0, ahead(-3.2), centre] == 0  # behind the ego: ground seen
    assert not labeled[0, ahead(-6.2), centre]  # at the last return: not crossed by a cell's worth


def test_seen_obstacle_map_respects_range_and_validity():
    pts = torch.tensor([[[4.4, 0.5, 0.0], [-6.0, 0.5, -1.5]]])
    valid = torch.tensor([[True, True]])
    t, lab = seen_obstacle_map(pts, valid, MOUNT[None], GRID, max_range=3.0)
    assert not lab[0, 6, 4]  # the wall's column lies beyond 3 m
    t, lab = seen_obstacle_map(pts, ~valid, MOUNT[None], GRID)
    assert not lab.any()  # no valid return: nothing is known


def test_band_without_a_height_bin_is_refused_and_unlabelled_columns_never_poison_the_mean():
    low = ForecastGrid(bev_size=8, z_bins=2, xy_range=6.4, z_min=-5.0, z_max=-3.0)  # every bin below the ground
    with pytest.raises(ValueError, match="no height bin"):
        band_bins(low, MOUNT[None])
    score_nan = torch.full((1, 4, 8, 8), float("nan"))
    score_nan[:, :, 0, 0] = 1.0  # one finite, labelled column; every other one NaN and unlabelled
    labeled = torch.zeros(1, 8, 8, dtype=torch.bool)
    labeled[0, 0, 0] = True
    loss = column_bce_loss(score_nan, torch.ones(1, 8, 8), labeled, torch.ones(1, 4, dtype=torch.bool))
    assert loss.item() == pytest.approx(math.log1p(math.exp(-1.0)))


def test_band_bins_use_each_samples_mount():
    L = MOUNT[None].repeat(2, 1, 1)
    L[1, 2, 3] = 0.5
    bins = band_bins(GRID, L, band=(0.4, 2.5))
    # bin centres in LiDAR z: -1.5, -0.5, 0.5, 1.5 -> ego z +1.5: 0, 1, 2, 3; +0.5: -1, 0, 1, 2
    assert bins.tolist() == [[False, True, True, False], [False, False, True, True]]


def test_column_bce_against_a_loop_reference_and_its_gradient():
    gen = torch.Generator().manual_seed(1)
    logits = torch.randn(2, 4, 8, 8, generator=gen, dtype=torch.float64, requires_grad=True)
    target = (torch.rand(2, 8, 8, generator=gen) > 0.7).double()
    labeled = torch.rand(2, 8, 8, generator=gen) > 0.4
    bins = torch.tensor([[False, True, True, False], [False, False, True, True]])
    loss = column_bce_loss(logits, target, labeled, bins, offset=0.3)
    terms = []
    for b in range(2):
        for i in range(8):
            for j in range(8):
                if labeled[b, i, j]:
                    s = max(float(logits[b, k, i, j].detach()) for k in range(4) if bins[b, k]) - 0.3
                    p = 1 / (1 + math.exp(-s))
                    y = float(target[b, i, j])
                    terms.append(-(y * math.log(p) + (1 - y) * math.log(1 - p)))
    assert loss.item() == pytest.approx(sum(terms) / len(terms), rel=1e-10)
    loss.backward()
    g = logits.grad
    assert g[:, 0].abs().sum() == 0 and g[0, 3].abs().sum() == 0  # bins outside the band get nothing
    assert g[~labeled[:, None].expand_as(g)].abs().sum() == 0  # unlabeled columns get nothing
    assert column_bce_loss(logits, target, torch.zeros_like(labeled), bins).item() == 0.0


def test_vidar_loss_adds_the_weighted_column_bce():
    from vidar_world.model import ViDAR, preset
    from vidar_world.model.synthetic import synthetic_batch

    torch.manual_seed(0)
    base = preset("tiny", null_logit=True)
    batch = synthetic_batch(base, 2, num_future=2, num_points=300)
    out = {}
    for w in (0.0, 0.5):
        torch.manual_seed(0)
        model = ViDAR(preset("tiny", null_logit=True, occupancy_weight=w))
        loss, stats = model.loss(batch, 2, torch.Generator().manual_seed(3))
        loss.backward()
        out[w] = (loss, stats, model.null.grad.clone(), model.head.proj.weight.grad.clone())
    (l0, s0, n0, h0), (l1, s1, n1, h1) = out[0.0], out[0.5]
    t = int(s0["supervised_future"])
    assert s1[f"loss_t{t}"] == pytest.approx(s0[f"loss_t{t}"], rel=1e-6)  # same rays, same ray CE
    assert f"occ_t{t}" not in s0 and s1[f"occ_t{t}"] > 0
    assert l1.item() == pytest.approx(l0.item() + 0.5 * s1[f"occ_t{t}"], rel=1e-5)
    assert torch.allclose(n1, n0)  # the BCE moves the logits, not the learned return decision (null)
    assert not torch.allclose(h1, h0)  # ... and it does reach the head
    with pytest.raises(ValueError, match="ray_ce"):
        preset("tiny", loss="dvr", occupancy_weight=1.0)


def test_the_bce_scores_the_supervised_futures_logits_against_its_own_sweep_minus_null():
    """Rebuilt by hand: the supervised future's state, its logits, the targets of that future's sweep, the
    band of the batch's mount and the (non-zero) null logit as the offset; and the current frame's term."""
    from vidar_world.model import ViDAR, preset
    from vidar_world.model.synthetic import synthetic_batch

    torch.manual_seed(0)
    cfg = preset("tiny", null_logit=True, occupancy_weight=1.0, current_frame_weight=1.0)
    model = ViDAR(cfg).eval()
    with torch.no_grad():
        model.null.fill_(1.5)
    batch = synthetic_batch(cfg, 2, num_future=3, num_points=400)
    with torch.no_grad():
        _, stats = model.loss(batch, 3, torch.Generator().manual_seed(5))
        s = int(stats["supervised_future"])
        state = model.encode_batch(batch)
        bins = band_bins(cfg.grid, batch.lidar_to_ego)
        expect = lambda st, pts, val: column_bce_loss(model.occupancy(st), *seen_obstacle_map(
            pts, val, batch.lidar_to_ego, cfg.grid, max_range=cfg.occupancy_range), bins, 1.5).item()
        t0 = expect(state, batch.history_points[:, -1], batch.history_valid[:, -1])
        for t in range(s):
            state = model.step(state, batch.future_actions[:, t])
        ts = expect(state, batch.future_points[:, s - 1], batch.future_valid[:, s - 1])
        wrong = expect(state, batch.future_points[:, s % 3], batch.future_valid[:, s % 3])
    assert stats["occ_t0"] == pytest.approx(t0, rel=1e-5)
    assert stats[f"occ_t{s}"] == pytest.approx(ts, rel=1e-5) and ts != pytest.approx(wrong, rel=1e-3)
    with pytest.raises(ValueError, match="occupancy_weight"):
        preset("tiny", occupancy_weight=-1.0)
    with pytest.raises(ValueError, match="occupancy_range"):
        preset("tiny", occupancy_range=0.0)


def reference_changed(target0, labeled0, target, labeled, actions, mount, grid):
    """Loops: carry each column centre of frame t into frame 0 (numpy `geometry.lidar_motion`), look up the
    column it falls in, and compare occupancy with one column of slack, as the docstring says."""
    import numpy as np

    from vidar_world.geometry import lidar_motion

    C, cell = grid.bev_size, grid.cell_xy
    T = np.eye(4)
    for a in actions:
        T = T @ lidar_motion(a.tolist(), mount.numpy())
    col = lambda v: int(math.floor((v + grid.xy_range) / cell))
    old_occ, old_lab = torch.zeros(C, C, dtype=torch.bool), torch.zeros(C, C, dtype=torch.bool)
    for i in range(C):
        for j in range(C):
            x, y = -grid.xy_range + (i + 0.5) * cell, -grid.xy_range + (j + 0.5) * cell
            p = T[:2, :2] @ [x, y] + T[:2, 3]
            a, b = col(p[0]), col(p[1])
            if 0 <= a < C and 0 <= b < C:
                old_occ[i, j], old_lab[i, j] = bool(target0[a, b] > 0.5), bool(labeled0[a, b])
    now_occ = target > 0.5
    near = lambda occ, i, j: bool(occ[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2].any())
    out = torch.zeros(C, C, dtype=torch.bool)
    for i in range(C):
        for j in range(C):
            if labeled[i, j] and old_lab[i, j]:
                out[i, j] = (now_occ[i, j] and not near(old_occ, i, j)) or (old_occ[i, j] and not near(now_occ, i, j))
    return out


def test_changed_columns_match_the_loop_reference():
    from vidar_world.model.losses import changed_columns

    gen = torch.Generator().manual_seed(2)
    B = 3
    target0, target = [(torch.rand(B, 8, 8, generator=gen) > 0.85).float() for _ in range(2)]
    labeled0, labeled = [torch.rand(B, 8, 8, generator=gen) > 0.2 for _ in range(2)]
    actions = torch.rand(B, 2, 3, generator=gen, dtype=torch.float64) * torch.tensor([2.0, 0.6, 0.3]) - torch.tensor([0.2, 0.3, 0.15])
    L = MOUNT[None].repeat(B, 1, 1)
    L[:, 0, 3] = 1.2  # a lever arm: the LiDAR ahead of the rear axle
    got = changed_columns(target0, labeled0, target, labeled, actions.float(), L, GRID)
    for b in range(B):
        assert torch.equal(got[b], reference_changed(target0[b], labeled0[b], target[b], labeled[b], actions[b], L[b], GRID))
    assert got.any()


def test_a_standing_box_does_not_change_and_a_moving_one_changes_where_it_arrived_and_where_it_left():
    from vidar_world.model.losses import changed_columns

    everywhere = torch.ones(1, 8, 8, dtype=torch.bool)
    step = torch.tensor([[[GRID.cell_xy, 0.0, 0.0]]])  # the ego drives one column forward
    before = torch.zeros(1, 8, 8)
    before[0, 5, 4] = 1.0
    standing = torch.zeros(1, 8, 8)
    standing[0, 4, 4] = 1.0  # the same place in the world, one column nearer
    assert not changed_columns(before, everywhere, standing, everywhere, step, MOUNT[None], GRID).any()
    moved = torch.zeros(1, 8, 8)
    moved[0, 6, 4] = 1.0  # it drove away from the ego, 3.2 m
    got = changed_columns(before, everywhere, moved, everywhere, step, MOUNT[None], GRID)
    assert got[0].nonzero().tolist() == [[4, 4], [6, 4]]  # where it left, where it arrived
    unseen = everywhere.clone()
    unseen[0, 6, 4] = False  # the future sweep did not see its new place: no label, no change
    assert changed_columns(before, everywhere, moved, unseen, step, MOUNT[None], GRID)[0].nonzero().tolist() == [[4, 4]]


def test_weighted_column_bce_is_the_weighted_mean_of_the_loop_terms():
    gen = torch.Generator().manual_seed(4)
    logits = torch.randn(2, 4, 8, 8, generator=gen, dtype=torch.float64)
    target = (torch.rand(2, 8, 8, generator=gen) > 0.7).double()
    labeled = torch.rand(2, 8, 8, generator=gen) > 0.4
    weight = 1.0 + 5.0 * (torch.rand(2, 8, 8, generator=gen) > 0.8).double()
    bins = torch.tensor([[False, True, True, False], [False, False, True, True]])
    num = den = 0.0
    for b in range(2):
        for i in range(8):
            for j in range(8):
                if labeled[b, i, j]:
                    s = max(float(logits[b, k, i, j]) for k in range(4) if bins[b, k])
                    y, p = float(target[b, i, j]), 1 / (1 + math.exp(-s))
                    num += float(weight[b, i, j]) * -(y * math.log(p) + (1 - y) * math.log(1 - p))
                    den += float(weight[b, i, j])
    assert column_bce_loss(logits, target, labeled, bins, 0.0, weight).item() == pytest.approx(num / den, rel=1e-10)
    ones = torch.ones_like(weight)
    assert column_bce_loss(logits, target, labeled, bins, 0.0, ones).item() == pytest.approx(
        column_bce_loss(logits, target, labeled, bins).item(), rel=1e-12)  # weight 1 is the plain mean


def test_moving_weight_reweighs_the_supervised_futures_bce_only():
    from vidar_world.model import ViDAR, preset
    from vidar_world.model.synthetic import synthetic_batch

    fine = ForecastGrid(bev_size=24, z_bins=4, xy_range=19.2, z_min=-5.0, z_max=3.0)  # 1.6 m columns, as shipped
    kw = dict(null_logit=True, occupancy_weight=1.0, grid=fine)
    batch = synthetic_batch(preset("tiny", **kw), 2, num_future=3, num_points=400)
    # The current sweep: the first future's, turned half round, so that the futures differ from it.
    batch.history_points[:, -1] = batch.future_points[:, 0] * torch.tensor([-1.0, -1.0, 1.0])
    batch.history_valid[:, -1] = batch.future_valid[:, 0]
    out = {}
    for w in (0.0, 20.0):
        torch.manual_seed(0)
        model = ViDAR(preset("tiny", moving_weight=w, **kw)).eval()
        with torch.no_grad():
            out[w] = model.loss(batch, 3, torch.Generator().manual_seed(6))[1]
    s0, s1 = out[0.0], out[20.0]
    t = int(s0["supervised_future"])
    assert t == int(s1["supervised_future"]) and s1[f"loss_t{t}"] == pytest.approx(s0[f"loss_t{t}"], rel=1e-6)
    assert f"changed_t{t}" not in s0 and s1[f"changed_t{t}"] > 0
    assert s1[f"occ_t{t}"] != pytest.approx(s0[f"occ_t{t}"], rel=1e-4)
    with pytest.raises(ValueError, match="moving_weight"):
        preset("tiny", moving_weight=-1.0)
    with pytest.raises(ValueError, match="occupancy_weight > 0"):
        preset("tiny", moving_weight=2.0)

"""The benchmark scripts' own logic (their timings are not asserted: speed is measured, not tested)."""
import argparse

import pytest
from script_loader import load_script


def test_bench_model_bev_size_refines_the_grid_over_the_same_volume():
    from vidar_world.model import preset

    mc = load_script("benchmarks/bench_model.py").model_config
    base = preset("cpu")
    assert mc(argparse.Namespace(config="cpu", bev_size=None)) == base
    fine = mc(argparse.Namespace(config="cpu", bev_size=2 * base.grid.bev_size))
    assert fine.grid.bev_size == 2 * base.grid.bev_size
    assert fine.grid.cell_xy == pytest.approx(base.grid.cell_xy / 2) and fine.grid.xy_range == base.grid.xy_range
    assert fine.grid.z_bins == base.grid.z_bins and fine.embed_dim == base.embed_dim  # only the grid changes


def test_bench_model_table_has_no_bf16_share_without_native_bf16():
    md = load_script("benchmarks/bench_model.py").markdown
    phases = {"matmul": {"flops_per_s": 72e9}, "step": {"cpu_s": 0.05, "flops": 0.9e9}}
    emulated = md({**phases, "matmul_bf16": {"flops_per_s": 0.9e9, "native": False}}, [("step", "decoder step")])
    assert "none: emulated, 0.9" in emulated[0] and emulated[2] == "| decoder step | 0.050 | 0.90 | 18.0 | 25.0% | - |"
    native = md({**phases, "matmul_bf16": {"flops_per_s": 360e9, "native": True}}, [("step", "decoder step")])
    assert "of bf16 peak (360)" in native[0] and native[2].endswith("| 25.0% | 5.0% |")
    slow_native = md({**phases, "matmul_bf16": {"flops_per_s": 50e9, "native": True}}, [("step", "decoder step")])
    assert "of bf16 peak (50)" in slow_native[0]  # the CPU's flag decides, not the speed
    assert "none: emulated" in md({**phases, "matmul_bf16": {"flops_per_s": 0.9e9}}, [("step", "s")])[0]  # older files


def test_bench_env_times_several_checkpoints_in_one_run(tmp_path, monkeypatch, capsys):
    """`--model A LABEL=B` gives one imagined row per model and N, each timed with its own model (the row
    named after B steps B's 3-layer decoder), and the truth rows once; models with different camera sizes
    are refused with a message that says so."""
    import json

    import torch

    from vidar_world.checkpoints import save_checkpoint
    from vidar_world.model import ViDAR, preset

    paths = []
    for layers in (1, 3):
        torch.manual_seed(0)
        m = ViDAR(preset("tiny", decoder_layers=layers))
        paths.append(str(save_checkpoint(tmp_path / f"d{layers}.pt", model=m, model_config=m.config)))
    out = tmp_path / "bench.json"
    bench = load_script("benchmarks/bench_env.py")
    timed, run = [], bench.bench_vector

    def bench_vector(env_id, n, steps, **kw):
        timed.append(len(kw["model"].decoder.layers) if "model" in kw else None)
        return run(env_id, n, steps, **kw)

    monkeypatch.setattr(bench, "bench_vector", bench_vector)
    assert bench.main(["--model", paths[0], f"deep={paths[1]}", "--sizes", "1", "--steps", "2", "--truth-steps", "4",
                       "--beams", "4", "--azimuths", "32", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(name, n) for name, n, _ in rows] == [(f"ViDAR-Imagine-v0 ({paths[0]})", 1),
                                                   ("ViDAR-Imagine-v0 (deep)", 1), ("SynthTown-v0 (ray casts)", 1)]
    assert timed == [1, 3, None]
    torch.manual_seed(0)
    other = ViDAR(preset("tiny", image_size=(32, 64)))
    odd = save_checkpoint(tmp_path / "odd.pt", model=other, model_config=other.config)
    with pytest.raises(SystemExit):
        bench.main(["--model", paths[0], str(odd), "--sizes", "1"])
    assert "different camera sizes" in capsys.readouterr().err


def test_bench_env_repeats_report_the_fastest_block(tmp_path):
    """`--repeats 3` times three blocks per row and reports the fastest: the row's ms per step is the
    minimum of its `block_ms`, for the imagined and the true rows alike."""
    import json

    import torch

    from vidar_world.checkpoints import save_checkpoint
    from vidar_world.model import ViDAR, preset

    torch.manual_seed(0)
    m = ViDAR(preset("tiny"))
    path = str(save_checkpoint(tmp_path / "tiny.pt", model=m, model_config=m.config))
    out = tmp_path / "bench.json"
    bench = load_script("benchmarks/bench_env.py")
    assert bench.main(["--model", path, "--sizes", "1", "--steps", "2", "--truth-steps", "4", "--repeats", "3",
                       "--beams", "4", "--azimuths", "32", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert "the fastest of 3 timed blocks per row" in data["setup"]
    for name, n, r in data["rows"]:
        assert len(r["block_ms"]) == 3, name
        assert r["ms_per_vec_step"] == pytest.approx(min(r["block_ms"]), abs=0.01), name


def test_cd_by_range_counts_recall_and_read_through_objects_per_bin():
    import numpy as np

    from vidar_world.geometry import ForecastGrid
    from vidar_world.metrics import chamfer_distance

    mod = load_script("benchmarks/cd_by_range.py")
    grid, ground_z = ForecastGrid(), -1.8
    rng = np.random.default_rng(0)
    # 60 true hits along azimuths: 20 on the ground 5 m out, 20 on a car side at 7 m (1 m up), 20 on a facade at 45 m
    az = rng.uniform(0, 2 * np.pi, 60)
    r = np.r_[np.full(20, 5.0), np.full(20, 7.0), np.full(20, 45.0)]
    z = np.r_[np.full(20, ground_z), np.full(20, ground_z + 1.0), np.full(20, 0.0)]
    true = np.c_[r * np.cos(az), r * np.sin(az), z]
    tv = np.ones(60, bool)
    pred, pv = true.copy(), tv.copy()
    pred[20:30] *= 1.5  # half the car's rays read through it (7 m -> 10.5 m along the ray)
    pv[50:] = False  # half the facade's rays return nothing
    s = mod.frame_stats(pred, pv, true, tv, grid, ground_z)
    assert s["true"].tolist() == [40, 0, 0, 0, 20] and s["recalled"].tolist() == [40, 0, 0, 0, 10]
    assert s["obj"].tolist() == [20, 0, 0, 0, 10]  # the ground's hits are not above-ground ones
    assert s["obj_through"].tolist() == [10, 0, 0, 0, 0]
    assert s["obj_err"][0] == pytest.approx(10 * 0.5 * np.hypot(7.0, 0.8))  # depth along the ray
    cd = chamfer_distance(pred[pv], true, grid)
    assert s["pred_to_gt"].sum() + s["gt_to_pred"].sum() == pytest.approx(cd)
    assert s["gt_to_pred"][4] > 0 and s["pred_to_gt"][4] == pytest.approx(0)  # the missing facade costs true -> pred
    row = {"label": "m", "history": "1 s", "source": "ViDAR", "horizon": 0.5, "clips": 1,
           **{k: v.tolist() for k, v in s.items()}}
    md = mod.markdown([row]).splitlines()
    far = s["pred_to_gt"][4] + s["gt_to_pred"][4]
    assert md[4] == f"| m | 1 s | ViDAR | 0.5 s | {cd:.3f} | {cd - far:.3f} | {far:.3f} ({far / cd:.0%}) | 0.333 | 0.50 | 50% |"
    assert md[10].endswith(f"| {cd:.3f} |")
    assert "| 0.667 / 1.00 / +1.8 (50%) |" in md[-1] and md[-1].endswith("| 0.333 / 0.50 / +0.0 (0%) |")


def test_readout_variants_first_crossing_is_the_first_waypoint_whose_cumulative_mass_reaches_tau():
    import torch

    first = load_script("benchmarks/readout_variants.py").first_crossing
    g = torch.Generator().manual_seed(0)
    lw = torch.randn(5, 7, 9, generator=g) * 3
    lw[0, 0, 6:] = float("-inf")  # waypoints outside the volume
    for tau in (0.1, 0.3, 0.6):
        idx, ok = first(lw, tau)
        for b in range(5):
            for n in range(7):
                p = torch.softmax(torch.cat([lw[b, n], torch.zeros(1)]), 0)[:-1].tolist()  # the null competes at 0
                cum, want = 0.0, None
                for j, pj in enumerate(p):
                    cum += pj
                    if cum >= tau:
                        want = j
                        break
                assert bool(ok[b, n]) == (want is not None)
                if want is not None:
                    assert int(idx[b, n]) == want


def test_grid_oracle_fits_a_volume_whose_read_out_finds_the_true_returns():
    import numpy as np
    import torch

    from vidar_world.envs.readout import RigReadout
    from vidar_world.geometry import ForecastGrid

    fit = load_script("benchmarks/grid_oracle.py").fit_volume
    grid = ForecastGrid(bev_size=32, z_bins=4)  # 3.2 m cells, 2 m bins
    # 8 returns 45 degrees apart (no ray crosses another's cells), one beyond the volume (the null's)
    az = np.radians(10 + 45 * np.arange(8))
    r = np.linspace(12, 40, 8)
    true = np.c_[r * np.cos(az), r * np.sin(az), np.full(8, 0.5)]
    points, valid = np.concatenate([true, [[80.0, 5.0, 0.0]]]), np.ones(9, bool)
    logits, loss = fit(points, valid, grid, iters=300)
    assert logits.shape == (1, 4, 32, 32) and loss < 0.5
    _, depth, ok = RigReadout(points, grid, 1.0, 0.0)(logits)
    assert ok[0, :8].all() and not ok[0, 8]  # every in-volume ray returns, the outside one does not
    assert np.abs(depth[0, :8].numpy() - np.linalg.norm(true, axis=1)).max() < 3.2  # within a waypoint


def test_footprint_oracle_fires_on_returns_in_the_footprints_voxels_only():
    """`fires` is the env's cell rule on a cloud: a valid return in a voxel of the footprint fires it; one beside
    the footprint, an invalid one, or one outside the volume does not. The 0.8 m grid's footprint is tighter."""
    import dataclasses

    import numpy as np

    from vidar_world.envs.rewards import footprint_indices
    from vidar_world.geometry import ForecastGrid

    fires = load_script("benchmarks/footprint_oracle.py").fires
    grid = ForecastGrid()
    L = np.eye(4)
    L[:3, 3] = (0.9, 0.0, 1.8)
    fp64 = set(footprint_indices(grid, L).tolist())
    fine = dataclasses.replace(grid, bev_size=128)
    fp128 = set(footprint_indices(fine, L).tolist())
    z = 1.0 - 1.8  # 1 m above the ground, LiDAR frame
    # 1.85 m behind the rear axle (0.9 m behind the box): in a touched 1.6 m cell (back to -3.2 m in the LiDAR
    # frame), not in a touched 0.8 m one (back to -2.4 m)
    inside_cell_not_box = np.array([[-2.75, 0.0, z]])
    assert fires(inside_cell_not_box, np.array([True]), fp64, grid)
    assert not fires(inside_cell_not_box, np.array([True]), fp128, fine)
    assert fires(np.array([[0.0, 1.3, z]]), np.array([True]), fp128, fine)  # beside the box, in a touched 0.8 m cell
    assert not fires(inside_cell_not_box, np.array([False]), fp64, grid)  # invalid rays do not count
    assert not fires(np.array([[0.5, 5.0, z]]), np.array([True]), fp64, grid)  # the next lane
    assert not fires(np.array([[0.5, 0.0, -1.7]]), np.array([True]), fp64, grid)  # the ground under the ego
    assert not fires(np.array([[80.0, 0.0, z]]), np.array([True]), fp64, grid)  # outside the volume
    rows = load_script("benchmarks/footprint_oracle.py").table(
        {"logged": {"drives": 16, "true": 0, "cells": {64: (1, 1), 128: (0, 0)}, "box": (0, 0)}}, [64, 128], grid)
    assert rows[0].count("m cells") == 2 and "1.6 m cells" in rows[0] and "0.8 m cells" in rows[0]
    assert rows[2] == "| logged | 16 | 0 | 1 / 1 | 0 / 0 | 0 / 0 |"


def test_map_errors_by_kind_splits_the_true_map_by_what_occupies_it():
    """The kind maps of `map_errors_by_kind.py` add up to the planners' true map (policies/truth.py), and a cell
    only a pole's box touches is the pole kind's, one it shares with a parked car the car's."""
    from types import SimpleNamespace

    import numpy as np
    import torch

    from vidar_world.geometry import ForecastGrid
    from vidar_world.policies.truth import synthtown_rollout
    from vidar_world.world.town import Obstacles

    kinds = load_script("benchmarks/map_errors_by_kind.py")
    grid = ForecastGrid()
    # a building ahead, a pole to the left, a parked car to the right with a second pole at its front end, one
    # moving car behind (world frame = ego frame)
    ob = Obstacles.from_lists([(20.0, 0.0, 3.0, 5.0, 0.0), (6.0, 6.0, 0.15, 0.15, 0.0), (5.0, -6.0, 2.2, 0.9, 0.0),
                               (7.6, -6.0, 0.15, 0.15, 0.0)])

    class Cars:
        def footprints(self, time):
            return np.array([[-10.0 + time, 0.0]]), np.array([[2.2, 0.9]]), np.array([0.0])

    world = SimpleNamespace(town=SimpleNamespace(obstacles=ob), cars=Cars(), lidar_to_ego=np.eye(4))
    acts = torch.tensor([[[2.0, 0.0, 0.0]] * 3, [[1.0, 0.0, 0.1]] * 3])
    K = kinds.kind_maps(world, np.eye(4), 0.0, grid, acts)  # [B, T, 4, H, W]
    true = synthtown_rollout(world, np.eye(4), 0.0, grid, np.eye(4), exact_collision=False)(acts)["occupancy"].bool()
    assert K.shape == (2, 3, len(kinds.KINDS), grid.bev_size, grid.bev_size)
    assert torch.equal(K.any(2), true)
    assert all(K[:, :, k].any() for k in range(len(kinds.KINDS)))  # each kind has cells here
    # the pole's cell at step 1 of the straight branch: the ego moved 2 m, so the pole is at (4, 6) in that frame
    i = lambda v: int((v + grid.xy_range) // grid.cell_xy)
    thin, parked = kinds.KINDS.index("trunk or pole"), kinds.KINDS.index("parked car")
    first = kinds.cell_kind(K)
    assert K[0, 0, thin, i(4.0), i(6.0)] and first[0, 0, i(4.0), i(6.0)] == thin
    # the cell the second pole shares with the car's front (both boxes reach into it) counts as the car's
    assert K[0, 0, thin, i(5.6), i(-6.0)] and K[0, 0, parked, i(5.6), i(-6.0)]
    assert first[0, 0, i(5.6), i(-6.0)] == parked
    assert (first[K.any(2)] >= 0).all() and (first[~K.any(2)] == -1).all()
    # where the moving car stood at time 0, seen from each future pose: the moving kind of a world whose car stands there
    class Standing:
        def footprints(self, time):
            return Cars().footprints(0.0)

    standing = SimpleNamespace(town=world.town, cars=Standing(), lidar_to_ego=np.eye(4))
    stood = kinds.stale_car_map(world, np.eye(4), 0.0, grid, acts)
    moving = kinds.KINDS.index("moving car")
    assert torch.equal(stood, kinds.kind_maps(standing, np.eye(4), 0.0, grid, acts)[:, :, moving])
    assert stood.any() and not torch.equal(stood[:, 2], K[:, 2, moving])  # 1.5 s on, the car has moved on


def test_map_errors_by_kind_returns_map_keeps_valid_returns_in_the_band():
    import numpy as np

    from vidar_world.geometry import ForecastGrid

    returns_map = load_script("benchmarks/map_errors_by_kind.py").returns_map
    grid = ForecastGrid()
    L = np.eye(4)
    L[2, 3] = 1.8  # the LiDAR 1.8 m above the ground: z = -0.8 is 1 m up
    pts = np.array([[4.0, 6.0, -0.8], [-10.0, 2.0, -0.8], [8.0, 0.0, -1.7], [8.0, 8.0, 1.0], [20.0, 20.0, -0.8],
                    [200.0, 0.0, -0.8]], np.float32)
    valid = np.array([True, True, True, True, False, True])
    out = returns_map(pts, valid, grid, L)
    i = lambda v: int((v + grid.xy_range) // grid.cell_xy)
    assert out[i(4.0), i(6.0)] and out[i(-10.0), i(2.0)]  # 1 m up: in the band
    assert not out[i(8.0), i(0.0)] and not out[i(8.0), i(8.0)]  # the ground, and 2.8 m up
    assert not out[i(20.0), i(20.0)]  # an invalid ray
    assert out.sum() == 2  # and the return outside the grid is dropped, not wrapped


def test_map_calibration_features_pool_the_scores_around_each_cell():
    """`features` of `map_calibration_features.py`: the pooled columns are the max and mean of the score over the
    cell's 3x3 (5x5) neighbourhood inside the grid (edges average only the cells that exist), by a loop."""
    import numpy as np
    import torch

    from vidar_world.geometry import ForecastGrid

    features = load_script("benchmarks/map_calibration_features.py").features
    grid = ForecastGrid()
    S = torch.randn(1, 2, grid.bev_size, grid.bev_size, generator=torch.Generator().manual_seed(0))

    class Cal:
        def probability(self, scores, grid, with_occlusion=False):
            return torch.sigmoid(scores), torch.full_like(scores, 0.25)

    X = features(S, Cal(), grid, "+pool3+pool5")
    assert X.shape == (*S.shape, 7)
    assert torch.equal(X[..., 0], S) and (X[..., 1] == 1).all() and (X[..., 2] == 0.25).all()
    s = S.numpy()
    for t, i, j in [(0, 0, 0), (1, 10, 63), (0, 31, 32)]:
        for col, r in ((3, 1), (5, 2)):
            win = s[0, t, max(i - r, 0):i + r + 1, max(j - r, 0):j + r + 1]
            assert float(X[0, t, i, j, col]) == np.float32(win.max())
            np.testing.assert_allclose(float(X[0, t, i, j, col + 1]), win.mean(), rtol=1e-5)
    assert features(S, Cal(), grid, "base").shape[-1] == 3


def test_map_calibration_features_persistent_scores_carry_the_earlier_horizons_forward():
    """`persistent_scores`: standing still it is the running max over the horizons; driving exactly one cell forward
    a cell keeps the max of its own score and the previous horizon's one cell further ahead, and the last row, which
    the previous frame did not cover, keeps its own."""
    import numpy as np
    import torch

    from vidar_world.geometry import ForecastGrid

    persistent_scores = load_script("benchmarks/map_calibration_features.py").persistent_scores
    grid = ForecastGrid(bev_size=8, z_bins=4, xy_range=6.4, z_min=-2.0, z_max=2.0)
    S = torch.randn(2, 3, 8, 8, generator=torch.Generator().manual_seed(0)) * 3
    still = persistent_scores(S, torch.zeros(2, 3, 3), np.eye(4), grid)
    assert torch.allclose(still, S.cummax(1).values, atol=1e-5)
    ahead = torch.tensor([grid.cell_xy, 0.0, 0.0]).expand(2, 3, 3)
    P = persistent_scores(S, ahead, np.eye(4), grid)
    assert torch.equal(P[:, 0], S[:, 0])
    assert torch.allclose(P[:, 1, :-1], torch.maximum(S[:, 1, :-1], S[:, 0, 1:]), atol=1e-5)
    assert torch.allclose(P[:, 1, -1], S[:, 1, -1])
    assert torch.allclose(P[:, 2, :-1], torch.maximum(S[:, 2, :-1], P[:, 1, 1:]), atol=1e-5)
    # one cell forward, then standing: step t carries horizon t-1 by action t (not action t-1)
    mixed = torch.stack([ahead[:, 0], ahead[:, 0], torch.zeros(2, 3)], 1)
    Q = persistent_scores(S, mixed, np.eye(4), grid)
    assert torch.allclose(Q[:, 1, :-1], torch.maximum(S[:, 1, :-1], S[:, 0, 1:]), atol=1e-5)
    assert torch.allclose(Q[:, 2], torch.maximum(S[:, 2], Q[:, 1]), atol=1e-5)


def test_tsa_memory_share_reads_the_softmax_mass_on_the_memory_map():
    """`memory_shares` of `tsa_memory_share.py`: a fresh TSA (zero weight layer) splits evenly, 0.5; a bias of
    b on every memory point gives each head e^b P / (e^b P + P) on the memory, in every layer."""
    import math

    import torch

    from vidar_world.model import ViDAR, preset
    from vidar_world.model.synthetic import synthetic_batch

    memory_shares = load_script("benchmarks/tsa_memory_share.py").memory_shares
    torch.manual_seed(0)
    cfg = preset("tiny")
    model = ViDAR(cfg).eval()
    batch = synthetic_batch(cfg, 2, num_history=3)
    tsa = [layer.tsa for layer in model.encoder.layers]
    for t in tsa:
        torch.nn.init.zeros_(t.weights.weight)
        torch.nn.init.zeros_(t.weights.bias)
    even = memory_shares(model, batch)
    assert even.shape == (cfg.encoder_layers, 2, cfg.grid.bev_size, cfg.grid.bev_size)
    assert torch.allclose(even, torch.full_like(even, 0.5))
    for t in tsa:  # bias layout [heads, maps, points]: raise map 0, the memory
        b = torch.zeros(t.heads, t.maps, t.points)
        b[:, 0] = 1.0
        t.weights.bias.data.copy_(b.reshape(-1))
    share = memory_shares(model, batch)
    assert torch.allclose(share, torch.full_like(share, math.e / (math.e + 1)), atol=1e-5)


def test_planning_merge_names_rows_and_refuses_other_episodes(tmp_path):
    import json

    merge = load_script("benchmarks/planning_merge.py").merge
    row = lambda seed, m: {"seed": seed, "town": 7, "progress_m": m, "collision": False}
    run = lambda rows, towns="7": {"args": {"town_seeds": towns}, "results": rows}
    a, b, c = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "c.json"
    a.write_text(json.dumps(run({"cem_truth": [row(0, 60.0), row(1, 61.0)], "cem_risk_obs": [row(0, 40.0), row(1, 41.0)]})))
    b.write_text(json.dumps(run({"cem_risk_obs": [row(0, 50.0), row(1, 51.0)]})))
    c.write_text(json.dumps(run({"cem_risk_obs": [row(0, 50.0), row(1, 51.0)]}, towns="8")))
    out = merge([f"cem_truth={a}:cem_truth", f"static={a}:cem_risk_obs", f"moving={b}:cem_risk_obs"])
    assert list(out["results"]) == ["cem_truth", "static", "moving"]
    assert [r["progress_m"] for r in out["results"]["moving"]] == [50.0, 51.0]
    assert out["sources"]["static"] == {"file": str(a), "policy": "cem_risk_obs", "args": {"town_seeds": "7"}}
    with pytest.raises(ValueError, match="other episodes"):
        merge([f"cem_truth={a}:cem_truth", f"moving={c}:cem_risk_obs"])
    with pytest.raises(ValueError, match="has no policy"):
        merge([f"x={b}:cem_truth"])
    d = tmp_path / "d.json"  # the same seeds and towns list, but episode 1 drove in another town
    d.write_text(json.dumps(run({"cem_risk_obs": [row(0, 50.0), {**row(1, 51.0), "town": 9}]})))
    with pytest.raises(ValueError, match="other episodes"):
        merge([f"cem_truth={a}:cem_truth", f"moving={d}:cem_risk_obs"])
    old = tmp_path / "old.json"  # a file from before the per-episode town: merged on its seeds
    old.write_text(json.dumps(run({"cem_truth": [{k: v for k, v in row(s, 60.0).items() if k != "town"} for s in (0, 1)]})))
    assert list(merge([f"cem_truth={old}:cem_truth", f"moving={b}:cem_risk_obs"])["results"]) == ["cem_truth", "moving"]
    with pytest.raises(ValueError, match="NAME=RESULTS.json:POLICY"):
        merge([f"{b}"])
    merged = tmp_path / "merged.json"  # a row of a merged file keeps the run it came from, and is checked against it
    merged.write_text(json.dumps(out))
    again = merge([f"truth={merged}:cem_truth", f"moving={merged}:moving", f"more={b}:cem_risk_obs"])
    assert again["sources"]["moving"] == {"file": str(b), "policy": "cem_risk_obs", "args": {"town_seeds": "7"}}
    assert again["results"]["truth"] == out["results"]["cem_truth"]
    with pytest.raises(ValueError, match="other episodes"):
        merge([f"truth={merged}:cem_truth", f"moving={c}:cem_risk_obs"])
    broken = tmp_path / "broken.json"
    broken.write_text(json.dumps({**out, "sources": {}}))
    with pytest.raises(ValueError, match="no source recorded for 'moving'"):
        merge([f"x={broken}:moving"])


def test_crash_thresholds_reads_each_rollouts_peak_against_its_truth():
    # two histories x two actions; a rollout ends on a crash at a threshold below its peak
    table = load_script("benchmarks/crash_thresholds.py").crash_table
    row = lambda peaks, truth: {"collision_peaks": peaks, "true_collisions": truth}
    results = {"collision_threshold": 0.3, "simulator": {
        "1 s": {"ViDAR, logged": row([0.1, 0.35, 0.6], [False, False, False]), "LiDAR copy, logged": {"cd": [1.0]},
                "ViDAR, left": row([0.2, 0.9], [True, True])},
        "3 s": {"ViDAR, logged": row([0.05, 0.05, 0.05], [False, False, False])}}}
    lines = table(results, [0.05, 0.3, 0.5]).splitlines()
    assert lines[0] == ("| threshold | 1 s, logged (truth 0 of 3) | 1 s, left (truth 2 of 2) | 3 s, logged (truth 0 of 3) |")
    assert lines[2] == "| 0.05 | 3 (3 / 0) | 2 (0 / 0) | 0 (0 / 0) |"  # 0.05 is not above 0.05
    assert lines[3] == "| 0.3 (run's) | 2 (2 / 0) | 1 (0 / 1) | 0 (0 / 0) |"
    assert lines[4] == "| 0.5 | 1 (1 / 0) | 1 (0 / 1) | 0 (0 / 0) |"
    assert [l.split(" |")[0] for l in table(results, [0.5, 0.05]).splitlines()[2:]] == ["| 0.05", "| 0.3 (run's)", "| 0.5"]
    with pytest.raises(ValueError, match="no simulator rows"):
        table({"simulator": {"1 s": {"LiDAR copy, logged": {"cd": [1.0]}}}}, [0.5])


def test_crash_causes_counts_the_crashes_each_flag_found_by_what_they_hit():
    table = load_script("benchmarks/crash_causes.py").found_table
    row = lambda peaks, truth: {"collision_peaks": peaks, "true_collisions": truth}
    truth = [True, True, False, True]
    model = {"collision_threshold": 0.15, "simulator": {"1 s": {
        "ViDAR, logged": row([0.0] * 4, [False] * 4), "ViDAR, left": row([0.1, 0.2, 0.9, 0.3], truth),
        "ViDAR, right": row([0.0] * 4, [False] * 4)}}}
    observed = {"collision_threshold": 0.75, "simulator": {"1 s": {
        "ViDAR, logged": row([0.0] * 4, [False] * 4), "ViDAR, left": row([1.0, 0.2, 1.0, 1.0], truth),
        "ViDAR, right": row([0.0] * 4, [False] * 4)}}}
    crashes = {"logged": [], "left": [(0, "car_side"), (1, "static"), (3, "static")], "right": []}
    lines = table(crashes, {"model": model, "observed": observed}).splitlines()
    assert lines[0] == "| actions | hit | true crashes | found: model, 1 s history | found: observed, 1 s history |"
    assert lines[2:] == ["| left | car_side | 1 | 0 | 1 |", "| left | static | 2 | 2 | 1 |"]
    for wrong in ([(2, "car")], [(0, "car_side"), (1, "static")]):  # a crash the run lacks; one the re-drive lacks
        with pytest.raises(ValueError, match="are not the re-driven"):
            table({"logged": [], "left": wrong, "right": []}, {"model": model})


def test_false_crash_cause_tells_a_cars_old_place_from_a_near_static_box():
    # the ego box at step 2 of the drive lies 10 m along x; a car stood there at a history frame, or a static box
    # lies beside it with a gap; poses of other steps elsewhere, so the step is the one looked at
    import types

    import numpy as np

    cause = load_script("benchmarks/crash_causes.py").false_crash_cause
    pose = lambda x: np.array([[1, 0, 0, x], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    far = (np.array([[90.0, 90.0]]), np.array([[2.25, 0.95]]), np.array([0.0]))

    def town(car_time: float | None, static_gap: float | None):
        at = lambda t: (np.array([[10.0 + 1.3, 0.0]]), np.array([[2.25, 0.95]]), np.array([0.0])) if (
            car_time is not None and abs(t - car_time) < 1e-9) else far
        centre = [[10.0 + 1.3, (0.95 + 0.5 + static_gap) if static_gap is not None else 80.0]]  # static half 0.5
        ob = types.SimpleNamespace(center=np.array(centre), half=np.array([[0.5, 0.5]]), yaw=np.array([0.0]))
        return types.SimpleNamespace(drive=lambda clip, a: [(pose(-30.0), 5.5), (pose(10.0), 6.0), (pose(50.0), 6.5)],
                                     cars=types.SimpleNamespace(footprints=at), town=types.SimpleNamespace(obstacles=ob))

    clip = types.SimpleNamespace(num_history=2, now=5.0)  # history frames at 5.0 and 4.5 s
    assert cause(town(None, None), clip, None, 2) == "nothing near"
    assert cause(town(None, 0.1), clip, None, 2) == "static in the box grown by 0.25 m"
    assert cause(town(None, 0.4), clip, None, 2) == "static in the box grown by 0.5 m"
    assert cause(town(None, 0.75), clip, None, 2) == "static in the box grown by 1 m"
    assert cause(town(None, 2.0), clip, None, 2) == "nothing near"
    assert cause(town(None, 0.1), clip, None, 1) == cause(town(None, 0.1), clip, None, 3) == "nothing near"
    assert cause(town(5.0, 0.1), clip, None, 2) == "a car's box at now - 0 s"
    assert cause(town(4.5, None), clip, None, 2) == "a car's box at now - 0.5 s"
    assert cause(town(4.0, None), clip, None, 2) == "nothing near"  # before the history
    assert cause(town(6.0, None), clip, None, 2) == "nothing near"  # the step's own time is not looked at

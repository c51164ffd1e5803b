import argparse
import json

import numpy as np
import pytest
import torch

from vidar_world import evaluate as E
from vidar_world import train as T
from vidar_world.checkpoints import save_checkpoint
from vidar_world.clip import collate


@pytest.fixture(scope="module")
def tiny_setup():
    cfg = T.get_preset("tiny")
    mcfg = T.model_config(cfg)
    torch.manual_seed(0)
    model = T.build_model(mcfg).eval()
    ds = T.RandomClips(3, T.world_config(cfg, mcfg), seed=5, num_points=200)
    return cfg, mcfg, model, [ds[i] for i in range(len(ds))]


def test_forecast_reads_out_along_the_gt_rays(tiny_setup):
    _, mcfg, model, clips = tiny_setup
    b = collate(clips[:2])
    pred = E.forecast_batch(model, b, b.future_actions, b.future_points, b.future_valid)
    F = b.future_actions.shape[1]
    assert len(pred["points"]) == 2 and len(pred["points"][0]) == F
    assert pred["depth"].shape == b.future_valid.shape
    for i in range(2):
        for t in range(F):
            p = pred["points"][i][t]
            keep = pred["valid"][i, t].numpy()
            gt = b.future_points[i, t].numpy()[keep]
            assert len(p) == len(gt)
            if len(p):  # each predicted point lies on its GT ray: same direction
                cos = (p * gt).sum(1) / (np.linalg.norm(p, axis=1) * np.linalg.norm(gt, axis=1))
                assert np.all(cos > 1 - 1e-4)


def test_table_rows_baselines_and_limits(tiny_setup):
    _, mcfg, model, clips = tiny_setup
    rows = E.evaluate_models({"ViDAR (ours)": model, "DVR ablation": None}, clips, mcfg.grid, batch_size=2)
    F = clips[0].num_future
    assert rows["DVR ablation"] is None
    assert rows["Zero error"]["cd"] == [0.0] * F and rows["Zero error"]["l1_mean"] == 0.0
    for name in ("ViDAR (ours)", "LiDAR copy", "Ground-plane prior"):
        r = rows[name]
        assert len(r["cd"]) == F and r["frames"] == len(clips)
        assert all(np.isnan(v) or v > 0 for v in r["cd"])
    res = {"num_future": F, "num_clips": len(clips), "tables": {"1 s": rows}}
    md = E.markdown_table(res)
    assert "| 1 s | ViDAR (ours) |" in md and "| 1 s | DVR ablation | not trained" in md and "3.0s" in md


def test_counterfactual_actions():
    class C:
        num_history, num_future = 2, 6
        history_actions = np.array([[4.0, 0.0, 0.0]])
        future_actions = np.zeros((6, 3))

    left, right = E.counterfactual_actions(C, "left"), E.counterfactual_actions(C, "right")
    assert left.shape == (6, 3) and np.all(left[:, 0] == 4.0)
    assert np.all(left[:, 2] > 0) and np.allclose(right[:, 2], -left[:, 2])


def test_evaluate_command_writes_markdown_json_png(tiny_setup, tmp_path):
    cfg, mcfg, model, _ = tiny_setup
    ck = save_checkpoint(tmp_path / "m.pt", model=model, model_config=mcfg)
    parser = argparse.ArgumentParser()
    E.add_arguments(parser)
    args = parser.parse_args(["--checkpoint", str(ck), "--data", "random", "--num-clips", "2", "--histories", "2", "3",
                              "--out", str(tmp_path / "eval")])
    assert E.run(args) == 0
    res = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert set(res["tables"]) == {"1 s", "1.5 s"}
    assert (tmp_path / "eval" / "cd_vs_horizon.png").stat().st_size > 1000
    assert "LiDAR copy" in (tmp_path / "eval" / "table.md").read_text()


def test_counterfactual_against_synthtown_truth(tiny_setup):
    from vidar_world.data.dataset import SynthTownDataset

    cfg, mcfg, model, _ = tiny_setup
    wcfg = T.world_config(cfg, mcfg)
    clip = SynthTownDataset("test", 1, wcfg)[0]
    rows = E.evaluate_counterfactual(model, [clip], wcfg, mcfg.grid)
    assert set(rows) == {"ViDAR, left turn", "LiDAR copy, left turn", "ViDAR, right turn", "LiDAR copy, right turn"}
    for r in rows.values():
        assert len(r["cd"]) == clip.num_future and r["frames"] == 1
    # The counterfactual truth follows the actions: the current sweep moved by the left-turn motion
    # matches the left-turn truth far better than the same sweep moved by the right-turn motion.
    from vidar_world import baselines
    from vidar_world.metrics import chamfer_distance
    from vidar_world.world.synthtown import SynthTown

    pts, val = SynthTown(clip.meta["town_seed"], wcfg).true_future(clip, E.counterfactual_actions(clip, "left"))
    right = baselines.lidar_copy(clip.history_points[-1], clip.history_valid[-1], E.counterfactual_actions(clip, "right"), clip.lidar_to_ego)
    wrong = np.mean([chamfer_distance(right[t], pts[t][val[t]], mcfg.grid) for t in range(4)])
    assert np.mean(rows["LiDAR copy, left turn"]["cd"][:4]) < 0.5 * wrong  # first 2 s


def test_dvr_read_out_finds_a_wall():
    from vidar_world.geometry import ForecastGrid

    grid = ForecastGrid(bev_size=64, z_bins=16)
    logits = torch.full((1, 16, 64, 64), -10.0)
    i = int((20.0 + grid.xy_range) / grid.cell_xy)  # the row of cells at x in [19.2, 20.8), centre 20.0
    logits[:, :, i, :] = 50.0
    dirs = torch.tensor([[[1.0, 0.0, 0.0], [1.0, 0.3, -0.05], [-1.0, 0.0, 0.0]]])
    pts, depth, valid = E.dvr_read_out(logits, dirs, grid)
    x_hit = pts[0, :2, 0]
    assert valid[0].tolist() == [True, True, False]  # the backward ray sees no wall
    # trilinear reads ramp up from half a cell before the centre: the hit lies in [19.2, 20.8]
    assert torch.all((x_hit >= 19.2 - 1e-3) & (x_hit <= 20.8 + 1e-3)), x_hit


def test_clips_of_different_sizes_score_as_alone(tiny_setup):
    # nuScenes sweeps differ in size, so collate pads them: batched scores must equal per-clip scores.
    import dataclasses

    _, mcfg, model, clips = tiny_setup
    small = dataclasses.replace(clips[1], future_points=clips[1].future_points[:, :120],
                                future_valid=clips[1].future_valid[:, :120])
    mixed = [clips[0], small]
    together = E.evaluate_models({"m": model}, mixed, mcfg.grid, batch_size=2)["m"]
    alone = [E.evaluate_models({"m": model}, [c], mcfg.grid, batch_size=1)["m"] for c in mixed]
    for t in range(clips[0].num_future):
        want = np.nanmean([a["cd"][t] for a in alone])
        assert together["cd"][t] == pytest.approx(want, rel=1e-5, nan_ok=True)

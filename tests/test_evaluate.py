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

        @staticmethod
        def current_speed():
            return 4.0

    left, right = E.counterfactual_actions(C, "left"), E.counterfactual_actions(C, "right")
    assert left.shape == (6, 3) and np.all(left[:, 0] == 4.0)
    assert np.all(left[:, 2] > 0) and np.allclose(right[:, 2], -left[:, 2])


def test_evaluate_command_writes_markdown_json_png(tiny_setup, tmp_path):
    cfg, mcfg, model, _ = tiny_setup
    ck = save_checkpoint(tmp_path / "m.pt", model=model, model_config=mcfg)
    parser = argparse.ArgumentParser()
    E.add_arguments(parser)
    args = parser.parse_args(["--checkpoint", str(ck), "--data", "random", "--num-clips", "2", "--histories", "2", "3",
                              "--simulator-clips", "1", "--out", str(tmp_path / "eval")])
    assert E.run(args) == 0
    res = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert set(res["tables"]) == {"1 s", "1.5 s"} and res["collision_threshold"] == mcfg.collision_threshold
    # paired histories: the 1 s clips are the 1.5 s clips' last frames, so the baselines (which read only "now"
    # and the future) score the same on both
    for name in ("LiDAR copy", "Ground-plane prior"):
        assert res["tables"]["1 s"][name]["cd"] == res["tables"]["1.5 s"][name]["cd"], name
    assert res["simulator"]["1 s"]["LiDAR copy, logged"]["cd"] == res["simulator"]["1.5 s"]["LiDAR copy, logged"]["cd"]
    assert (tmp_path / "eval" / "cd_vs_horizon.png").stat().st_size > 1000
    md = (tmp_path / "eval" / "table.md").read_text()
    assert "LiDAR copy" in md
    # the simulator table: every history, the baselines beside the model (random clips: logged actions only)
    assert set(res["simulator"]) == {"1 s", "1.5 s"} and res["simulator_clips"] == 1
    for rows in res["simulator"].values():
        assert set(rows) == {"ViDAR, logged", "LiDAR copy, logged", "Ground-plane prior, logged"}
        for r in rows.values():
            assert r["frames"] == 1 and len(r["cd"]) == res["num_future"]
            assert r["truth_resampled_frames"] == res["num_future"]  # random clips' points are not the rig's rays
    # and it leads the markdown, with return precision / recall
    assert md.index("## Simulator") < md.index("## Paper protocol") < md.index("| 1 s | ViDAR (ours) |")
    assert "| Precision | Recall |" in md and "| 1.5 s | Ground-plane prior | logged |" in md
    args.simulator_clips, args.histories, args.out = 0, [2], str(tmp_path / "eval0")
    assert E.run(args) == 0
    res = json.loads((tmp_path / "eval0" / "results.json").read_text())
    assert "simulator" not in res and "## Simulator" not in (tmp_path / "eval0" / "table.md").read_text()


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


# ---------------------------------------------------------------------------- simulator table


@pytest.fixture(scope="module")
def synthtown_clips(tiny_setup):
    from vidar_world.data.dataset import SynthTownDataset

    cfg, mcfg, _, _ = tiny_setup
    wcfg = T.world_config(cfg, mcfg)
    ds = SynthTownDataset("test", 2, wcfg)
    return wcfg, ds, [ds[i] for i in range(len(ds))]


def test_synthtown_sweeps_are_the_rigs_rays(synthtown_clips):
    wcfg, ds, clips = synthtown_clips
    rig = E.lidar_rig(wcfg)
    c = clips[0]
    assert c.future_points.shape[1] == rig.num_rays
    assert all(E.on_rig(c.future_points[t], c.future_valid[t], rig) for t in range(c.num_future))
    # a sweep with its rays out of rig order is not the rig's: it gets resampled onto it
    shuffled = np.roll(c.future_points[0], 1, axis=0), np.roll(c.future_valid[0], 1)
    assert not E.on_rig(*shuffled, rig)
    p, v, resampled = E.truth_on_rig(*shuffled, rig)
    assert resampled and np.array_equal(v, c.future_valid[0]) and np.allclose(p, c.future_points[0])


def test_ray_return_precision_recall_by_hand():
    from vidar_world.geometry import ForecastGrid

    grid = ForecastGrid()
    # 6 rays; a return outside the forecast volume counts as no return on either side
    pred = np.array([[5, 0, 0], [0, 5, 0], [-5, 0, 0], [0, -5, 0], [60, 0, 0], [1, 1, 0]], float)
    pred_valid = np.array([1, 1, 1, 0, 1, 0], bool)  # returns: rays 0, 1, 2 (ray 4 lies outside)
    true = np.array([[6, 0, 0], [0, 6, 0], [-6, 0, 0], [0, -6, 0], [7, 0, 0], [1, 1, 10]], float)
    true_valid = np.array([1, 0, 1, 1, 1, 1], bool)  # returns: rays 0, 2, 3, 4 (ray 5 lies above the volume)
    assert E.ray_return_counts(pred, pred_valid, true, true_valid, grid) == (2, 3, 4)
    s = E._SimScores(2)
    s.add(0, pred, pred_valid, true, true_valid, grid)
    s.add(0, true, true_valid & (np.arange(6) == 0), true, true_valid & (np.arange(6) == 0), grid)  # 1 of 1: exact
    s.add(1, true, true_valid, true, true_valid, grid)
    r = s.summary()
    # pooled over clips: ratios of summed counts (3/4, 3/5), not means of per-clip ratios (5/6, 3/4)
    assert r["precision"][0] == pytest.approx(3 / 4) and r["recall"][0] == pytest.approx(3 / 5)
    assert r["precision"][1] == 1.0 and r["recall"][1] == 1.0
    assert r["precision_all"] == pytest.approx(7 / 8) and r["recall_all"] == pytest.approx(7 / 9)
    assert r["hits"] == [3, 4] and r["predicted_returns"] == [4, 4] and r["true_returns"] == [5, 4]
    # CD on the returns only: first frame = mean of two clips, the second of which is exact
    want = E.chamfer_distance(pred[:3], true[[0, 2, 3, 4]], grid)
    assert r["cd"][0] == pytest.approx(want / 2) and r["cd"][1] == 0.0 and want > 1


def test_simulator_perfect_stand_in_scores_zero(tiny_setup, synthtown_clips, monkeypatch):
    # A stand-in that imagines the true future of each (clip, actions) it is handed: CD 0 and
    # precision = recall = 1 for every action mode, if the evaluation pairs truth and rollout correctly.
    from vidar_world.world.synthtown import SynthTown

    _, mcfg, model, _ = tiny_setup
    wcfg, ds, clips = synthtown_clips
    towns = {}

    def oracle(model, rig, cl, actions, return_collisions=False, observed_collisions=False):
        out = [towns.setdefault(c.meta["town_seed"], SynthTown(c.meta["town_seed"], wcfg)).true_future(c, a)
               for c, a in zip(cl, actions)]
        pts, val = np.stack([p for p, _ in out]), np.stack([v for _, v in out])
        col = np.zeros(pts.shape[:2], bool)
        col[0, -1] = True  # the first rollout "collides" at its last step
        return (pts, val, col, col * 0.9) if return_collisions else (pts, val)

    monkeypatch.setattr(E, "imagine_on_rig", oracle)
    rows = E.evaluate_simulator(model, clips, wcfg, mcfg.grid, town_fn=ds.town, batch_size=2)
    F = clips[0].num_future
    for mode in ("logged", "left", "right"):
        r = rows[f"ViDAR, {mode}"]
        assert r["frames"] == len(clips) and r["cd"] == [0.0] * F, (mode, r["cd"])
        assert r["precision_all"] == 1.0 and r["recall_all"] == 1.0 and min(r["true_returns"]) > 0
        assert r["episodes"] == len(clips) and r["predicted_collision_episodes"] == (1 if mode == "logged" else 0)
        for who in ("LiDAR copy", "Ground-plane prior"):
            assert min(rows[f"{who}, {mode}"]["cd"]) > 0.1
    # batching pairs every clip with its own actions, truth and baselines: the same rows clip by clip
    alone = E.evaluate_simulator(model, clips, wcfg, mcfg.grid, town_fn=ds.town, batch_size=1)
    for name, r in rows.items():
        assert r["cd"] == pytest.approx(alone[name]["cd"]) and r["hits"] == alone[name]["hits"], name


def test_simulator_counts_false_and_missed_collisions(tiny_setup, synthtown_clips, monkeypatch):
    # The stand-in predicts a crash for the first logged rollout only. The world "collides" wherever a drive
    # leaves the logged path: the logged drives (driven from each clip's now with its own actions) never do, the
    # turns do, so the counts show that each rollout's truth is its own mode's drive.
    import dataclasses

    from vidar_world.world.synthtown import SynthTown

    _, mcfg, model, _ = tiny_setup
    wcfg, ds, clips = synthtown_clips
    logged = [q for c in clips for q in np.asarray(c.ego_poses[c.num_history:])]

    def stand_in(model, rig, cl, actions, return_collisions=False, observed_collisions=False):
        pts = np.zeros((len(cl), actions.shape[1], rig.num_rays, 3), np.float32)
        col = np.zeros(pts.shape[:2], bool)
        col[0, -1] = True
        prob = np.where(col, 0.9, 0.05)
        prob[-1, 1] = 0.3  # the last rollout (the last clip's right turn) peaks below the flag at 0.3
        return pts, np.zeros(pts.shape[:3], bool), col, prob

    monkeypatch.setattr(E, "imagine_on_rig", stand_in)
    monkeypatch.setattr(SynthTown, "collides", lambda self, pose, time: not any(np.allclose(pose, q, atol=1e-6) for q in logged))
    rows = E.evaluate_simulator(model, clips, wcfg, mcfg.grid, town_fn=ds.town, batch_size=len(clips))
    n = len(clips)
    want = {"logged": (1, 0, 1, 0), "left": (0, n, 0, n), "right": (0, n, 0, n)}  # predicted, true, false, missed
    for mode, (pred, true, false, missed) in want.items():
        r = rows[f"ViDAR, {mode}"]
        got = (r["predicted_collision_episodes"], r["true_collision_episodes"], r["false_collision_episodes"],
               r["missed_collision_episodes"])
        assert got == (pred, true, false, missed) and r["episodes"] == n, (mode, got)
    assert "true_collision_episodes" not in rows["LiDAR copy, logged"]  # only the model's rows predict collisions
    assert "collision_peaks" not in rows["LiDAR copy, logged"]
    # each rollout's peak and truth give the counts at any other threshold, by a loop over the rollouts
    for mode in want:
        r = rows[f"ViDAR, {mode}"]
        peaks = {"logged": [0.9] + [0.05] * (n - 1), "left": [0.05] * n, "right": [0.05] * (n - 1) + [0.3]}[mode]
        assert r["collision_peaks"] == peaks and len(r["true_collisions"]) == n
        assert E.crash_counts(r["collision_peaks"], r["true_collisions"], 0.5) == dict(
            zip(("predicted", "true", "false", "missed"), want[mode]))
        for th in (0.01, 0.2, 0.5, 0.95):
            pairs = list(zip(r["collision_peaks"], r["true_collisions"]))
            slow = {"predicted": sum(p > th for p, _ in pairs), "true": sum(t for _, t in pairs),
                    "false": sum(p > th and not t for p, t in pairs), "missed": sum(t and not p > th for p, t in pairs)}
            assert E.crash_counts(r["collision_peaks"], r["true_collisions"], th) == slow, (mode, th)
    with pytest.raises(ValueError, match="peaks against"):
        E.crash_counts([0.1, 0.2], [True], 0.5)
    table = E.markdown_table({"num_future": clips[0].num_future, "num_clips": n, "tables": {},
                              "simulator": {"1 s": rows}})
    assert f"| 1 / {n} (1 false; truth 0, 0 missed) |" in table and f"| 0 / {n} (0 false; truth {n}, {n} missed) |" in table
    # clips without a town (a nuScenes log): the logged actions are scored, no truth is counted
    foreign = [dataclasses.replace(c, meta={}) for c in clips]
    rows = E.evaluate_simulator(model, foreign, wcfg, mcfg.grid, actions=("logged",), batch_size=len(clips))
    assert rows["ViDAR, logged"]["predicted_collision_episodes"] == 1
    assert "true_collision_episodes" not in rows["ViDAR, logged"]


def test_simulator_table_with_the_model(tiny_setup, synthtown_clips):
    _, mcfg, model, _ = tiny_setup
    wcfg, ds, clips = synthtown_clips
    rows = E.evaluate_simulator(model, clips[:1], wcfg, mcfg.grid, town_fn=ds.town)
    assert set(rows) == {f"{who}, {m}" for m in ("logged", "left", "right") for who in ("ViDAR", "LiDAR copy", "Ground-plane prior")}
    for r in rows.values():
        assert r["frames"] == 1 and len(r["cd"]) == clips[0].num_future and r["truth_resampled_frames"] == 0
        assert all(0 <= h <= min(p, g) for h, p, g in zip(r["hits"], r["predicted_returns"], r["true_returns"]))
    from vidar_world.envs.imagine import resolve_collision_threshold

    th = resolve_collision_threshold(model, None)
    for m in ("logged", "left", "right"):  # the recorded peak is what the env's flag thresholds
        r = rows[f"ViDAR, {m}"]
        assert len(r["collision_peaks"]) == 1 and 0.0 <= r["collision_peaks"][0] <= 1.0
        assert r["predicted_collision_episodes"] == int(r["collision_peaks"][0] > th)
    # the static town moved by the known ego-motion beats a flat ground at 0.5 s, on the rig's rays too
    assert rows["LiDAR copy, logged"]["cd"][0] < 0.5 * rows["Ground-plane prior, logged"]["cd"][0]
    assert rows["Ground-plane prior, logged"]["precision_all"] > 0.5  # SynthTown's ground is flat at the mount height


def test_simulator_rollout_is_the_envs(tiny_setup, synthtown_clips):
    # evaluate's imagined sweep equals branch_rollout's (the planners' call) on the same rig and actions
    from vidar_world.envs.imagine import branch_rollout, history_only

    _, mcfg, model, _ = tiny_setup
    wcfg, _, clips = synthtown_clips
    rig = E.lidar_rig(wcfg)
    c = clips[0]
    acts = E.counterfactual_actions(c, "left")[None]
    pts, val = E.imagine_on_rig(model, rig, [c], acts)
    b = collate([history_only(c)])
    b.images = b.images.contiguous()
    with torch.no_grad():
        ref = branch_rollout(model, model.encode_batch(b), acts, directions=rig.directions(), return_logits=False)
    assert pts.shape == (1, c.num_future, rig.num_rays, 3)
    assert np.array_equal(val, ref["valid"].numpy()) and val.any()
    assert np.allclose(pts, ref["points"].numpy(), atol=1e-5)


@pytest.mark.parametrize("argv, match", [(["--batch-size", "0"], "--batch-size must be >= 1"),
                                         (["--num-clips", "-1"], "--num-clips must be >= 0"),
                                         (["--histories", "0"], "--histories")])
def test_bad_evaluate_arguments_fail_before_any_work(argv, match, tmp_path, monkeypatch):
    import argparse

    parser = argparse.ArgumentParser()
    E.add_arguments(parser)
    args = parser.parse_args(argv + ["--out", str(tmp_path / "o")])
    monkeypatch.setattr("vidar_world.checkpoints.load_model", lambda *a, **k: pytest.fail("evaluation started"))
    with pytest.raises(ValueError, match=match):
        E.run(args)


def test_unwritable_out_fails_before_any_work(tmp_path, monkeypatch):
    import argparse

    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    parser = argparse.ArgumentParser()
    E.add_arguments(parser)
    args = parser.parse_args(["--out", str(blocker / "sub")])
    monkeypatch.setattr("vidar_world.checkpoints.load_model", lambda *a, **k: pytest.fail("evaluation started"))
    with pytest.raises(ValueError, match="cannot write there"):
        E.run(args)


def test_simulator_observed_flag_is_the_envs(tiny_setup, synthtown_clips):
    # With observed_collisions, evaluate's imagined rollout flags what the env flags: a return of the newest history
    # sweep placed in the ego's path fires both at probability 1 from the step that reaches it, and the two agree
    # step for step over the whole horizon (the env told never to end); evaluate_simulator records it.
    import dataclasses

    import gymnasium as gym

    from vidar_world.envs.rewards import never_terminate

    _, mcfg, model, _ = tiny_setup
    wcfg, ds, clips = synthtown_clips
    rig = E.lidar_rig(wcfg)
    c = clips[0]
    ahead = c.ego_poses[-1] @ np.array([8.0, 0.0, 1.0, 1.0])  # 8 m ahead of the ego at now, 1 m up, in the world
    local = np.linalg.inv(c.ego_poses[-1] @ c.lidar_to_ego) @ ahead
    pts, val = c.history_points.copy(), c.history_valid.copy()
    pts[-1, :3], val[-1, :3] = local[:3] + np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0]]), True
    acts = np.tile(np.array([[3.0, 0.0, 0.0]], np.float32), (c.num_future, 1))[None]
    c = dataclasses.replace(c, history_points=pts, history_valid=val).with_future(acts[0], c.future_points, c.future_valid)
    _, _, col, prob = E.imagine_on_rig(model, rig, [c], acts, return_collisions=True, observed_collisions=True)
    _, _, _, prob_model = E.imagine_on_rig(model, rig, [c], acts, return_collisions=True)
    env = gym.make("ViDAR-Imagine-v0", model=model, world_config=wcfg, action_mode="ego_motion",
                   observed_collisions=True, horizon=c.num_future, termination_fn=never_terminate)
    env.reset(options={"history": c})
    infos = [env.step(acts[0, t])[4] for t in range(c.num_future)]
    # the box front, 3.55 m ahead of the ego, reaches 6.55 m after one 3 m step and passes 8 m in the second
    assert prob[0, 0] == prob_model[0, 0] < 1.0 and prob[0, 1] == 1.0 and c.num_future >= 3
    assert [i["collision_prob"] for i in infos] == pytest.approx(list(prob[0]), abs=1e-6)
    assert [i["predicted_collision"] for i in infos] == list(col[0])
    rows = E.evaluate_simulator(model, [c], wcfg, mcfg.grid, actions=("logged",), observed_collisions="moving")
    assert rows["ViDAR, logged"]["collision_peaks"] == [1.0]

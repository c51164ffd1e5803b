"""The planners on the real world and the real (tiny, untrained) model: the plumbing, not the driving quality."""
import numpy as np
import pytest
import torch

from script_loader import load_script
from vidar_world.envs.rewards import bev_from_points
from vidar_world.geometry import ForecastGrid
from vidar_world.policies import CEMPlanner, PlannerConfig, RecedingHorizon
from vidar_world.policies.imagination import ImaginationObjective, TruthObjective
from vidar_world.policies.truth import synthtown_rollout
from vidar_world.world.config import CameraConfig, LidarConfig, TownConfig, WorldConfig


@pytest.fixture(scope="module")
def small():
    from vidar_world.model.config import preset
    from vidar_world.model.vidar import ViDAR

    torch.manual_seed(0)
    model = ViDAR(preset("tiny")).eval()
    h, w = model.config.image_size
    wc = WorldConfig(camera=CameraConfig(height=h, width=w), lidar=LidarConfig(azimuths=128),
                     town=TownConfig(grid=2, moving_cars=4))
    return model, wc


def test_true_map_holds_the_true_lidar_obstacles(small):
    from vidar_world.world.synthtown import SynthTown

    _, wc = small
    world = SynthTown(3, wc)
    clip = world.clip(0, num_history=2, num_future=4)
    grid = ForecastGrid(bev_size=64, z_bins=16)
    now = clip.meta["start_time"] + 0.5
    out = synthtown_rollout(world, clip.ego_poses[1], now, grid, substeps=1)(torch.tensor(clip.future_actions[None]))
    lidar = bev_from_points(clip.future_points, clip.future_valid, grid, world.lidar_to_ego, min_height=0.4, max_height=2.5) > 0
    occ = out["occupancy"][0].numpy() > 0
    assert lidar.sum() > 20
    assert (occ & lidar).sum() >= 0.75 * lidar.sum()  # returns of buildings, cars, poles lie in the true boxes
    flags = [world.collides(clip.ego_poses[2 + t], now + 0.5 * (t + 1)) for t in range(4)]
    assert out["collision"][0].tolist() == flags


def test_imagination_and_truth_planners_drive_synthtown(small):
    from vidar_world.envs.synthtown_env import SynthTownEnv

    model, wc = small
    env = SynthTownEnv(world_config=wc, town_seeds=(3,), num_scenes=4, action_mode="ego_motion", horizon=4)
    pc = PlannerConfig(num_samples=8, horizon=3, iterations=2, num_elites=3, seed=5)
    imag = ImaginationObjective(model)  # read-out points
    for objective in (imag, ImaginationObjective(model, source="logits"), TruthObjective(model.config.grid)):
        plans = []
        for _ in range(2):  # same seed, same scene -> same plan
            mpc = RecedingHorizon(CEMPlanner(pc), objective)
            obs, info = env.reset(seed=0)
            mpc.reset(0)
            mpc.start_episode(env, info)
            a0 = mpc.act(obs, env)
            obs, _, term, _, info = env.step(a0)
            a1 = mpc.act(obs, env)
            plans.append((a0, a1))
            assert np.all(a0 >= np.array(pc.low) - 1e-6) and np.all(a0 <= np.array(pc.high) + 1e-6)
        assert np.array_equal(plans[0][0], plans[1][0]) and np.array_equal(plans[0][1], plans[1][1])
    # the camera history now holds the reset frame and the new one, 0.5 s apart, encoded at the model's size
    times = [f[2] for f in imag.history.frames]
    assert len(times) == 2 and times[1] - times[0] == pytest.approx(0.5)
    state = imag.history.encode(env)
    assert state.batch_size == 1


def test_observed_sweeps_are_the_clips_then_the_envs_own(small):
    from vidar_world.envs.synthtown_env import SynthTownEnv

    model, wc = small
    env = SynthTownEnv(world_config=wc, town_seeds=(3,), num_scenes=4, action_mode="ego_motion", horizon=4)
    imag = ImaginationObjective(model, observed_frames=3)
    obs, info = env.reset(seed=1)
    imag.start_episode(env, info)
    clip = env.unwrapped.world.clip(int(info["scene_index"]), num_history=2, num_future=0)
    sweeps = [s.copy() for s, _ in imag.observed.sweeps]
    assert [t for _, t in imag.observed.sweeps] == pytest.approx([clip.now - 0.5, clip.now])
    for k in range(2):  # a sweep held = its obstacle-band returns in the world plane
        fresh = type(imag.observed)(model.config.grid, env.unwrapped.lidar_to_ego, 2)
        fresh.add(clip.history_points[k], clip.history_valid[k], clip.ego_poses[k], float(k))
        assert np.allclose(fresh.sweeps[0][0], sweeps[k], atol=1e-5) and len(sweeps[k]) > 10
    assert np.allclose(imag.observed.pose, env.unwrapped.ego_pose)
    obs, *_ = env.step(np.array([3.0, 0.0, 0.0]))
    imag.observe(env)
    imag.observe(env)  # the same frame again adds nothing
    assert len(imag.observed.sweeps) == 3 and np.allclose(imag.observed.pose, env.unwrapped.ego_pose)
    fresh = type(imag.observed)(model.config.grid, env.unwrapped.lidar_to_ego, 2)
    fresh.add(obs["points"], obs["valid"].astype(bool), env.unwrapped.ego_pose, 0.0)  # the env's own observation
    assert np.allclose(fresh.sweeps[0][0], imag.observed.sweeps[-1][0])
    # the model-free objective keeps the same sweeps of the same drive
    from vidar_world.policies.imagination import ObservedObjective

    alone = ObservedObjective(model.config.grid)
    obs, info = env.reset(seed=1)
    alone.start_episode(env, info)
    env.step(np.array([3.0, 0.0, 0.0]))
    standing = torch.zeros(1, 2, 3)
    assert alone.observed.maps(standing).sum() > 5  # the town's buildings stood still in its sweeps
    _, terms = alone(None, env)(standing)  # the objective plans on those maps
    assert terms["collision"].item() == 0.0  # standing where it stands, the ego's box holds none of them
    with pytest.raises(RuntimeError, match="start_episode"):
        ObservedObjective(model.config.grid).observe(env)
    assert all(np.array_equal(a[0], b[0]) and a[1] == b[1] for a, b in zip(alone.observed.sweeps, imag.observed.sweeps))


def test_mbrl_table_counts_static_collisions_by_what_was_hit():
    mod = _example("mbrl_rollouts")
    row = lambda cause=None, obstacle=None: {"seed": 0, "steps": 10, "collision": cause is not None, "cause": cause,
                                             "obstacle": obstacle, "success": cause is None, "progress_m": 30.0, "plan_s": 1.0}
    rows = {"cem_truth": [row(), row()], "cem_risk": [row("static", ["pole"]), row("static", ["building", "pole"]), row("car_side")]}
    md = mod.table(rows, mod.parse_args(["--episodes", "3"]), {"total_seconds": 1.0})
    assert "Static collisions by what the ego box overlapped: cem_risk building+pole 1, pole 1." in md
    assert "Static collisions" not in mod.table({"cem_truth": [row()]}, mod.parse_args([]), {"total_seconds": 1.0})


def test_mbrl_script_smoke(tmp_path, monkeypatch):
    import importlib.util
    import json
    from pathlib import Path

    import vidar_world.envs.sb3 as sb3

    path = Path(__file__).resolve().parents[1] / "examples" / "mbrl_rollouts.py"
    spec = importlib.util.spec_from_file_location("mbrl_rollouts", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    trained_in, make = [], sb3.make_sb3_vec_env

    def recording_make(*a, **kw):
        venv = make(*a, **kw)
        trained_in.append(venv.venv.core.town_seeds)  # the towns its starts are drawn from
        return venv

    monkeypatch.setattr(sb3, "make_sb3_vec_env", recording_make)
    rc = mod.main(["--checkpoint", "random-tiny", "--episodes", "1", "--steps", "2", "--samples", "8", "--horizon", "2",
                   "--elites", "2", "--ppo-steps", "16", "--ppo-envs", "2", "--ppo-azimuths", "32", "--small-town",
                   "--town-seeds", "3", "--ppo-town-seeds", "4", "--threads", "1", "--out", str(tmp_path), "--calibrate", "1",
                   "--policies", "straight,lane_keeping,cem_imagined,cem_truth,ppo_imagined,ppo_residual"])
    assert rc == 0
    # each agent trained in its own town, not in the town it is scored on (--town-seeds 3), and the files say so
    assert trained_in == [(4,), (4,)]
    assert json.loads((tmp_path / "mbrl_results.json").read_text())["ppo_town_seeds"] == [4]
    # without --ppo-town-seeds PPO trains in the envs' default towns, never in the scored --town-seeds
    from vidar_world.envs.core import DEFAULT_TOWN_SEEDS

    assert mod.ppo_town_seeds(mod.parse_args(["--town-seeds", "3"])) == DEFAULT_TOWN_SEEDS
    md = (tmp_path / "mbrl_table.md").read_text()
    for name in ("straight", "lane_keeping", "cem_imagined", "cem_truth", "ppo_imagined", "ppo_residual"):
        assert f"| {name} |" in md
    assert "ppo_residual: 16 imagined PPO steps (2 envs, towns [4])" in md and "(towns 3)" in md
    assert "| read-out (points) |" in md and "| true LiDAR (reference) |" in md


def test_ray_cast_simulator_rollout_matches_the_world(small):
    from vidar_world.policies.rollouts import simulator_rollout
    from vidar_world.world.synthtown import SynthTown

    _, wc = small
    world = SynthTown(3, wc)
    clip = world.clip(1, num_history=2, num_future=2)
    now = clip.meta["start_time"] + 0.5
    out = simulator_rollout(world, clip.ego_poses[1], now, substeps=1)(torch.tensor(clip.future_actions[None]))
    assert out["points"].shape == (1, 2) + clip.future_points.shape[1:]
    # the logged actions reproduce the logged future clouds
    assert np.allclose(out["points"][0].numpy(), clip.future_points, atol=1e-4)
    assert np.array_equal(out["valid"][0].numpy(), clip.future_valid)


def _example(name):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_calibrate_then_plan_with_risk_scripts(tmp_path):
    import json

    from vidar_world.policies.calibration import OccupancyCalibration

    cal_path = tmp_path / "tiny.calibration.json"
    rc = _example("calibrate_occupancy").main(["--checkpoint", "random-tiny", "--fit-clips", "2", "--test-clips", "1", "--history", "3",
                                               "--test-towns", "3", "--threads", "1", "--save", str(cal_path),
                                               "--out", str(tmp_path / "cal")])
    assert rc == 0
    cal = OccupancyCalibration.load(cal_path)
    assert cal.horizons == 6 and "random-tiny" in cal.fitted_on
    report = json.loads((tmp_path / "cal" / "calibration.json").read_text())
    assert [r["horizon_s"] for r in report["horizons"]] == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    assert all(0 <= r["ece"] <= 1 and 0 <= r["ece_raw"] <= 1 for r in report["horizons"])
    assert all(0.1 <= r["map_threshold"] <= 0.9 for r in report["horizons"])
    assert (tmp_path / "cal" / "reliability.png").stat().st_size > 10_000
    assert "(3-frame histories)" in (tmp_path / "cal" / "calibration.md").read_text()
    assert "of the towns [3]," in (tmp_path / "cal" / "calibration.md").read_text()
    assert "--test-towns 3`" in (tmp_path / "cal" / "calibration.md").read_text()  # the printed command reruns it
    rc = _example("mbrl_rollouts").main(["--checkpoint", "random-tiny", "--episodes", "2", "--steps", "2", "--samples", "8",
                                         "--horizon", "2", "--elites", "2", "--anchor-speeds", "2", "4", "--small-town", "--town-seeds", "3", "--threads", "1",
                                         "--calibration", str(cal_path), "--out", str(tmp_path / "mbrl"),
                                         "--policies", "lane_keeping,cem_risk,mppi_risk,cem_risk_obs,cem_observed,cem_truth"])
    assert rc == 0
    md = (tmp_path / "mbrl" / "mbrl_table.md").read_text()
    assert "*_obs: or the returns that stood still over the last 3 true sweeps (within 0.5 m; cem_observed: those alone)" in md
    for name in ("lane_keeping", "cem_risk", "mppi_risk", "cem_risk_obs", "cem_observed", "cem_truth"):
        assert f"| {name} | " in md
    assert "| cem_truth | " in md and "| 100% |" in md  # cem_truth's progress is its own reference
    assert "speed anchors 2 / 4 m per step" in md
    rows = json.loads((tmp_path / "mbrl" / "mbrl_results.json").read_text())["results"]
    assert all((r["cause"] is None) == (not r["collision"]) for rs in rows.values() for r in rs)
    assert all((r["obstacle"] is not None) == (r["cause"] == "static") for rs in rows.values() for r in rs)
    assert all(r["town"] == 3 for rs in rows.values() for r in rs)  # the episode's town, from --town-seeds 3
    # benchmarks/plan_replay.py drives the same episode again (deterministic) and reads each plan in its own map
    replay_json = tmp_path / "replay.json"
    assert load_script("benchmarks/plan_replay.py").main(
        ["--policy", "cem_risk", "--seed", "1", "--checkpoint", "random-tiny", "--steps", "2", "--samples", "8", "--horizon", "2",
         "--elites", "2", "--anchor-speeds", "2", "4", "--small-town", "--town-seeds", "3", "--threads", "1",
         "--calibration", str(cal_path), "--json", str(replay_json)]) == 0
    replay, episode = json.loads(replay_json.read_text()), rows["cem_risk"][1]
    assert len(replay["plans"]) == episode["steps"] and (replay["collision"] is not None) == episode["collision"]
    for plan in replay["plans"]:  # the map at the truly occupied cells is a part of the footprint's maximum
        assert len(plan["map"]) == len(plan["true"]) == len(plan["at_true_cells"]) == 2
        assert all(0 <= a <= m + 1e-6 for a, m in zip(plan["at_true_cells"], plan["map"]))
        assert all(t in (0.0, 1.0) for t in plan["true"])
        assert all(a == 0 for a, t in zip(plan["at_true_cells"], plan["true"]) if t == 0)
    rc = _example("collision_agreement").main(["--checkpoint", "random-tiny", "--calibration", str(cal_path), "--episodes", "1",
                                               "--town-seeds", "3", "--threads", "1", "--out", str(tmp_path / "agree")])
    assert rc == 0
    assert "towns [3])" in (tmp_path / "agree" / "collision_agreement.md").read_text()  # the starts' towns are named
    res = json.loads((tmp_path / "agree" / "collision_agreement.json").read_text())["results"]
    assert set(res) == {"calibrated (max)", "calibrated (union)", "env flag", "box read", "env flag or returns",
                        "calibrated (max) or returns", "env flag or returns, moving", "returns alone, moving"}
    # the ego's own standing-still returns can only add predicted collisions
    assert res["env flag or returns"]["predicted"] >= res["env flag"]["predicted"]
    assert res["calibrated (max) or returns"]["predicted"] >= res["calibrated (max)"]["predicted"]
    # at one threshold (random-tiny's 0.5, below) the flag with the sweeps fires wherever the sweeps alone or the
    # model's flag do
    moving, alone = res["env flag or returns, moving"], res["returns alone, moving"]
    assert moving["predicted"] >= max(alone["predicted"], res["env flag"]["predicted"])
    assert all(r["true"] == res["env flag"]["true"] for r in res.values())  # one truth for every rule
    assert all(0 <= r["precision"] <= 1 and 0 <= r["recall"] <= 1 for r in res.values())
    # the threshold sweep restates the stored per-branch probabilities: recount it from them
    branches = json.loads((tmp_path / "agree" / "collision_agreement.json").read_text())["branches"]
    true = np.asarray(branches["true"], bool)
    assert len(true) == 9 and true.sum() == res["env flag"]["true"]
    for name, r in res.items():
        for th, cell in r["sweep"].items():
            pred = np.asarray(branches[name]) > float(th)
            assert cell["tp"] == int((pred & true).sum()) and cell["predicted"] == int(pred.sum())
        assert r["sweep"][f"{r['threshold']:g}"]["tp"] == r["tp"]  # the main table's threshold is one of the sweep's
    assert res["env flag"]["threshold"] == 0.5 and res["calibrated (max)"]["threshold"] == 0.5  # random-tiny's, the default
    # random-tiny has no observed_(moving_)collision_threshold: the flag's
    assert res["env flag or returns"]["threshold"] == res["env flag or returns, moving"]["threshold"] == 0.5
    best = json.loads((tmp_path / "agree" / "collision_agreement.json").read_text())["balanced_threshold"]
    score = lambda c: min(c["precision"], c["recall"])
    assert all(score(res["env flag"]["sweep"][f"{best:g}"]) >= score(c) for c in res["env flag"]["sweep"].values())
    assert all(score(res["box read"]["sweep"][f"{res['box read']['threshold']:g}"]) >= score(c)
               for c in res["box read"]["sweep"].values())  # the box read is shown at its best threshold
    # pooling a run with itself changes no precision or recall, so no balanced threshold
    agree_json = str(tmp_path / "agree" / "collision_agreement.json")
    assert _example("collision_agreement").main(["--pool", agree_json, agree_json, "--out", str(tmp_path / "pool")]) == 0
    pooled = json.loads((tmp_path / "pool" / "pooled.json").read_text())
    assert pooled["balanced_thresholds"]["env flag"] == best
    assert pooled["balanced_thresholds"]["box read"] == res["box read"]["threshold"]
    assert all(pooled["sweep"][n][th]["tp"] == 2 * res[n]["sweep"][th]["tp"] for n in res for th in res[n]["sweep"])


def test_pool_recounts_the_branches_of_several_runs(tmp_path):
    """`collision_agreement --pool` counts over the concatenated branches of runs of one checkpoint, keeps each
    run's truth with its own scores, drops a rule one run lacks, and refuses runs of different checkpoints."""
    import json

    ca = _example("collision_agreement")
    a = {"args": {"checkpoint": "c.pt"}, "branches": {"true": [True, False, True], "env flag": [0.9, 0.7, 0.2],
                                                       "box read": [0.9, 0.1, 0.95], "calibrated (max)": [0.1, 0.1, 0.1]}}
    b = {"args": {"checkpoint": "c.pt"}, "branches": {"true": [False, True], "env flag": [0.1, 0.6],
                                                       "box read": [0.8, 0.3]}}
    (tmp_path / "a.json").write_text(json.dumps(a))
    (tmp_path / "b.json").write_text(json.dumps(b))
    md, res = ca.pool([str(tmp_path / "a.json"), str(tmp_path / "b.json")])
    assert set(res["sweep"]) == {"env flag", "box read"}  # "calibrated (max)" is not in b
    # at 0.5: env flag predicts branches 0, 1, 4 of truth [1, 0, 1, 0, 1]: 2 hits of 3 predicted, 3 true
    c = res["sweep"]["env flag"]["0.5"]
    assert (c["tp"], c["predicted"], c["true"]) == (2, 3, 3)
    c = res["sweep"]["box read"]["0.5"]  # predicts 0, 2, 3: hits 0 and 2
    assert (c["tp"], c["predicted"], c["true"]) == (2, 3, 3)
    assert "5 branches of 2 runs of `c.pt` (3 truly collide)" in md
    b["args"]["checkpoint"] = "other.pt"
    (tmp_path / "b.json").write_text(json.dumps(b))
    with pytest.raises(ValueError, match="different checkpoints"):
        ca.pool([str(tmp_path / "a.json"), str(tmp_path / "b.json")])


def test_map_f1_counts_cells():
    import numpy as np

    f1 = _example("calibrate_occupancy").map_f1
    pred = np.array([True, True, True, False, False])
    true = np.array([1.0, 0.0, 0.0, 1.0, 0.0])
    prec, rec, f = f1(pred, true)  # tp 1, fp 2, fn 1
    assert (prec, rec) == (1 / 3, 1 / 2) and abs(f - 0.4) < 1e-12
    assert f1(np.zeros(3, bool), np.zeros(3)) == (0.0, 0.0, 0.0)

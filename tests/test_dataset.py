"""SynthTownDataset, the clip cache, and the world-demo / make-cache commands."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from script_loader import load_script
import torch

from vidar_world import cli
from vidar_world.clip import collate
from vidar_world.config_utils import from_dict
from vidar_world.data.cache import CACHE_VERSION, CacheError, ClipCache, config_hash, load_clip, save_clip
from vidar_world.data.dataset import SPLIT_SEED_BASE, SynthTownDataset
from vidar_world.world.config import WorldConfig
from vidar_world.world.synthtown import SynthTown

SMALL = {"camera": {"height": 16, "width": 28}, "lidar": {"azimuths": 64}, "clips_per_town": 3, "num_future": 3}


def small_cfg(**over):
    d = json.loads(json.dumps(SMALL))
    d.update(over)
    return from_dict(WorldConfig, d)


def same_clip(a, b):
    keys = ("images", "intrinsics", "cam_to_ego", "lidar_to_ego", "ego_poses", "history_points", "history_valid",
            "future_points", "future_valid", "actions")
    return all(getattr(a, k).dtype == getattr(b, k).dtype and np.array_equal(getattr(a, k), getattr(b, k)) for k in keys) and a.meta == b.meta


def test_dataset_items_splits_and_lru(monkeypatch):
    cfg = small_cfg()
    ds = SynthTownDataset("val", 7, cfg)
    assert len(ds) == 7
    assert [ds.locate(i) for i in (0, 2, 3, 6)] == [(1_000_000, 0), (1_000_000, 2), (1_000_001, 0), (1_000_002, 0)]
    built = []
    orig = SynthTown.__init__

    def counting(self, seed, config=None):
        built.append(seed)
        orig(self, seed, config)

    monkeypatch.setattr(SynthTown, "__init__", counting)
    clips = [ds[i] for i in range(7)]
    assert built == [1_000_000, 1_000_001, 1_000_002]  # each town built once
    assert same_clip(clips[4], SynthTown(1_000_001, cfg).clip(1))
    assert same_clip(ds[-1], clips[6])
    with pytest.raises(IndexError):
        ds[7]
    batch = collate(clips[:2])
    assert batch.images.shape == (2, 2, 6, 3, 16, 28) and batch.future_points.shape == (2, 3, 32 * 64, 3)
    loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=collate)
    assert next(iter(loader)).batch_size == 2


def test_splits_use_disjoint_seeds():
    cfg = small_cfg()
    seeds = {s: {SynthTownDataset(s, 10_000, cfg).locate(i)[0] for i in (0, 9_999)} for s in SPLIT_SEED_BASE}
    lo_hi = sorted((min(v), max(v)) for v in seeds.values())
    assert all(a[1] < b[0] for a, b in zip(lo_hi, lo_hi[1:]))
    with pytest.raises(ValueError, match="split"):
        SynthTownDataset("training", 3)
    with pytest.raises(ValueError, match="num_clips"):
        SynthTownDataset("train", -1)


def test_cache_roundtrip_stale_and_corrupt(tmp_path):
    cfg = small_cfg()
    ds = SynthTownDataset("test", 2, cfg, cache_dir=str(tmp_path))
    c0 = ds[0]
    path = ds.cache.path(*ds.locate(0))
    assert path.exists() and path.suffix == ".npz"
    assert f"synthtown-v{CACHE_VERSION}-{config_hash(cfg)}" in str(path)
    again = SynthTownDataset("test", 2, cfg, cache_dir=str(tmp_path))[0]
    assert same_clip(c0, again)
    # another config lives in another folder
    assert ClipCache(tmp_path, small_cfg(num_future=2)).dir != ds.cache.dir
    # corrupt file -> clear error from load_clip, regenerated (with a warning) by the dataset
    path.write_bytes(b"not a zip file")
    with pytest.raises(CacheError, match="corrupt"):
        load_clip(path)
    with pytest.warns(RuntimeWarning, match="corrupt"):
        regen = SynthTownDataset("test", 2, cfg, cache_dir=str(tmp_path))[0]
    assert same_clip(c0, regen)
    # stale stamp (e.g. an older CACHE_VERSION) -> regenerated, never returned
    wrong = SynthTown(ds.locate(0)[0], cfg).clip(1)  # a different clip, written under item 0's name
    save_clip(path, wrong, {**ds.cache.stamp(*ds.locate(0)), "cache_version": CACHE_VERSION - 1})
    with pytest.raises(CacheError, match="stale"):
        load_clip(path, ds.cache.stamp(*ds.locate(0)))
    with pytest.warns(RuntimeWarning, match="stale"):
        regen = SynthTownDataset("test", 2, cfg, cache_dir=str(tmp_path))[0]
    assert same_clip(c0, regen)
    with pytest.raises(FileNotFoundError):
        load_clip(tmp_path / "missing.npz")
    assert not list(ds.cache.dir.glob("*.tmp.npz"))  # atomic writes leave no temporaries


def test_make_cache_and_world_demo_commands(tmp_path, capsys):
    cfg_json = json.dumps(SMALL)
    assert cli.main(["make-cache", "--split", "val", "--num-clips", "2", "--cache-dir", str(tmp_path / "c"), "--config", cfg_json]) == 0
    out = capsys.readouterr().out
    assert "2 clips" in out
    files = list((tmp_path / "c").glob("synthtown-v*/*.npz"))
    assert len(files) == 2
    assert cli.main(["world-demo", "--seed", "1", "--out", str(tmp_path / "d"), "--config", cfg_json, "--map"]) == 0
    for name in ("synthtown_seed1_clip0.png", "synthtown_seed1_map.png"):
        png = tmp_path / "d" / name
        assert png.exists() and png.read_bytes()[:4] == b"\x89PNG"
    capsys.readouterr()
    # a bad config: one line on stderr and exit 2 (cli.py); the traceback with --debug
    assert cli.main(["make-cache", "--num-clips", "1", "--cache-dir", str(tmp_path), "--config", '{"camera": {"hight": 3}}']) == 2
    err = capsys.readouterr().err
    assert err.startswith("vidar-world: error:") and "unknown" in err and "hight" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(ValueError, match="unknown"):
        cli.main(["--debug", "make-cache", "--num-clips", "1", "--cache-dir", str(tmp_path), "--config", '{"camera": {"hight": 3}}'])


def test_world_benchmark_prints_the_table_of_its_json(tmp_path):
    """bench_world.py --json: its rows are timings of every stage, and what it prints is `table` over them."""
    import json

    root = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, str(root / "benchmarks" / "bench_world.py"), "--clips", "2", "--small",
                        "--json", str(tmp_path / "w.json")], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    data = json.loads((tmp_path / "w.json").read_text())
    mod = load_script("benchmarks/bench_world.py")
    assert r.stdout.strip().splitlines() == mod.table(data["rows"], data["setup"])
    wall = {row["what"].split(" (")[0]: row["wall_ms"] for row in data["rows"]}
    assert all(v > 0 for v in wall.values()) and data["setup"]["clip_mb"] > 0
    # a clip renders 2 camera frames and 8 LiDAR frames, so it cannot take less than one of each
    assert wall["full clip"] > wall["camera frame"] + wall["lidar frame"]


# ---------------------------------------------------------------------------- counterfactual training futures


def test_counterfactual_actions_stay_near_the_current_speed_with_one_yaw_rate():
    import dataclasses

    from vidar_world.data.counterfactual import MIN_TURN_RADIUS, SPEED_FACTOR, YAW_RATE, random_drive
    from vidar_world.geometry import check_action

    clip = SynthTown(3, small_cfg()).clip(0)
    dx0 = float(clip.history_actions[-1][0])
    for s in range(20):
        a = random_drive(clip, np.random.default_rng(s))
        assert a.shape == (clip.num_future, 3) and a.dtype == np.float32
        for k in range(len(a)):
            check_action(a[k], "counterfactual")
        assert np.all(a[:, 1] == 0) and np.all(a[:, 2] == a[0, 2]) and abs(a[0, 2]) <= YAW_RATE
        lo, hi = sorted((dx0, dx0 * SPEED_FACTOR[0]))[0], dx0 * SPEED_FACTOR[1]
        assert np.all(a[:, 0] >= lo - 1e-5) and np.all(a[:, 0] <= hi + 1e-5)
        assert np.all(np.diff(a[:, 0]) * np.sign(a[-1, 0] - dx0) >= -1e-6)  # a ramp from dx0 to the target
    standing = dataclasses.replace(clip, actions=np.where(np.arange(len(clip.actions))[:, None] == clip.num_history - 2,
                                                          np.float32([0.6, 0, 0]), clip.actions).astype(np.float32))
    turns = [abs(random_drive(standing, np.random.default_rng(s))[0, 2]) for s in range(20)]
    assert max(turns) <= 0.6 * SPEED_FACTOR[1] / MIN_TURN_RADIUS + 1e-6  # slow: no turn on the spot


def test_counterfactual_clips_are_true_futures_of_their_own_actions_and_fixed_per_item():
    from vidar_world.data.counterfactual import CounterfactualClips, drive_collides

    cfg = small_cfg()
    base = SynthTownDataset("train", 3, cfg)
    cf = CounterfactualClips(base, 1.0, seed=4)
    town = SynthTown(base.locate(1)[0], cfg)
    c, logged = cf[1], base[1]
    assert c.meta["counterfactual"] and not np.array_equal(c.future_actions, logged.future_actions)
    for k in ("images", "history_points", "history_valid", "ego_poses"):
        assert np.array_equal(getattr(c, k), getattr(logged, k)), k  # the history is the logged one
    assert np.array_equal(c.history_actions, logged.history_actions)
    pts, val = town.true_future(c, c.future_actions)  # the future is what the town renders for those actions
    assert np.array_equal(pts, c.future_points) and np.array_equal(val, c.future_valid)
    assert not np.array_equal(c.future_points, logged.future_points)
    assert same_clip(CounterfactualClips(SynthTownDataset("train", 3, cfg), 1.0, seed=4)[1], c)  # same seed, same clip
    assert not np.array_equal(CounterfactualClips(base, 1.0, seed=5)[1].future_actions, c.future_actions)
    assert same_clip(CounterfactualClips(base, 0.0, seed=4)[1], logged)
    assert not drive_collides(town, c, c.future_actions)  # a kept drive hits nothing at its keyframes
    half = CounterfactualClips(base, 0.5, seed=4)
    share = np.mean([half.is_counterfactual(i) for i in range(2000)])
    assert 0.45 < share < 0.55
    assert all(half[i].meta.get("counterfactual", False) == half.is_counterfactual(i) for i in range(3))


def test_counterfactual_futures_need_synthtown_and_a_share():
    from vidar_world.data.counterfactual import CounterfactualClips
    from vidar_world.train import TrainConfig, _loader, get_preset, recorded_train_config

    with pytest.raises(ValueError, match="need SynthTown clips"):
        CounterfactualClips([1, 2], 0.5)
    with pytest.raises(ValueError, match="share must lie"):
        CounterfactualClips(SynthTownDataset("train", 3, small_cfg()), 1.5)
    for bad in (-0.1, 1.5, True, "half"):
        with pytest.raises(ValueError, match="counterfactual_futures"):
            TrainConfig(counterfactual_futures=bad)
    with pytest.raises(ValueError, match="needs data='synthtown'"):
        TrainConfig(data="random", counterfactual_futures=0.5)
    cfg = TrainConfig(data="synthtown", cache_dir=None, train_clips=3, batch_size=1, steps=1, counterfactual_futures=0.5)
    loader = _loader(cfg, small_cfg(), 0, 0, 1, False)
    assert isinstance(loader.dataset, CounterfactualClips) and loader.dataset.share == 0.5
    assert not isinstance(_loader(get_preset("tiny"), small_cfg(), 0, 0, 1, False).dataset, CounterfactualClips)
    # a run written before the fields existed resumes as a run without counterfactual futures (or new modules)
    assert recorded_train_config({"train_config": {"steps": 3}}) == {"counterfactual_futures": 0.0,
                                                                      "new_module_lr_scale": 1.0, "steps": 3}


def test_counterfactual_drives_into_obstacles_are_redrawn_then_dropped(monkeypatch):
    """A drive that hits something is redrawn; when every draw hits, the clip keeps its logged future."""
    import vidar_world.data.counterfactual as C

    base = SynthTownDataset("train", 3, small_cfg())
    logged = base[0]
    town = base.town(base.locate(0)[0])
    pose = np.asarray(logged.ego_poses[logged.num_history - 1])
    ahead = pose @ np.array([[1, 0, 0, 3.0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])  # 3 m ahead of "now"
    assert C.drive_collides(_Wall(town, ahead), logged, np.float32([[3.0, 0, 0]] * 3))
    assert not C.drive_collides(_Wall(town, ahead), logged, np.float32([[0.0, 0, 0]] * 3))
    calls = []
    monkeypatch.setattr(C, "drive_collides", lambda *a: calls.append(1) or True)
    assert same_clip(C.CounterfactualClips(base, 1.0, seed=4)[0], logged) and len(calls) == C.TRIES


class _Wall:
    """The town with one obstacle: anything within 1 m of `where`."""

    def __init__(self, town, where):
        self.town, self.where = town, where

    def collides(self, pose, time):
        return bool(np.linalg.norm(pose[:2, 3] - self.where[:2, 3]) < 1.0)

    def drive(self, clip, actions):
        return self.town.drive(clip, actions)

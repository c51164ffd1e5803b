"""Left / straight / right counterfactuals: the script, the demo command, and the truth's geometry."""
from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np
import pytest
from script_loader import load_script

from vidar_world.demo import BRANCHES, branch_actions, poses_from_actions
from vidar_world.geometry import EGO_MOTION_HIGH, EGO_MOTION_LOW, se2_from_matrix

ROOT = Path(__file__).resolve().parents[1]


def _example():
    return load_script("examples/counterfactual.py")


def test_branch_actions_turn_the_named_way_within_bounds():
    acts = branch_actions(speed=5.0, steps=6, yaw_step=0.12)
    assert acts.shape == (3, 6, 3)
    assert np.all(acts >= EGO_MOTION_LOW) and np.all(acts <= EGO_MOTION_HIGH)
    end = {n: se2_from_matrix(poses_from_actions(a)[-1]) for n, a in zip(BRANCHES, acts)}
    assert end["left"][1] > 5.0 and end["left"][2] == pytest.approx(0.72)  # y left, yaw counter-clockwise
    assert end["straight"][1] == 0.0 and end["straight"][0] == pytest.approx(30.0)
    np.testing.assert_allclose(end["right"], end["left"] * [1, -1, -1], atol=1e-12)  # the mirror image
    # each step is an arc of length `speed`: the chord is a bit shorter
    chord = np.hypot(acts[0, 0, 0], acts[0, 0, 1])
    assert 4.99 < chord < 5.0
    with pytest.raises(ValueError):
        branch_actions(speed=30.0)  # 60 m/s is outside the kinematic bounds


@pytest.fixture(scope="module")
def small_world():
    from vidar_world.world.config import CameraConfig, LidarConfig, WorldConfig
    from vidar_world.world.synthtown import SynthTown

    cfg = WorldConfig(camera=CameraConfig(height=32, width=48), lidar=LidarConfig(beams=16, azimuths=256))
    return SynthTown(2_000_000, cfg)


def test_left_actions_really_turn_left_in_the_true_future(small_world):
    """The true 3 s cloud of each branch lines up with the "now" sweep only under that branch's own pose.

    For branch k we move its final true cloud into the now frame with each
    branch's end pose j and count, in the BEV plane, the above-ground points
    (walls, poles, cars) that land within 0.3 m of a now point. A world that
    rendered the left actions as a right turn (or a yaw sign flip anywhere in
    true_future) would make the off-diagonal win.
    """
    from scipy.spatial import cKDTree

    clip = small_world.clip(0)
    H = clip.num_history
    above = lambda p: p[p[:, 2] > -1.4]  # the LiDAR sits 1.8 m above the ground: drop the road
    now = above(clip.history_points[H - 1][clip.history_valid[H - 1]].astype(np.float64))
    tree = cKDTree(now[:, :2])
    acts = branch_actions(speed=5.0, steps=clip.num_future, yaw_step=0.12)
    L = clip.lidar_to_ego.astype(np.float64)
    ends = [np.linalg.inv(L) @ poses_from_actions(a)[-1] @ L for a in acts]  # now-LiDAR from end-LiDAR
    inliers = np.zeros((3, 3))
    for k, a in enumerate(acts):
        pts, val = small_world.true_future(clip, a)
        p = above(pts[-1][val[-1]].astype(np.float64))
        for j, T in enumerate(ends):
            d, _ = tree.query((p @ T[:3, :3].T + T[:3, 3])[:, :2])
            inliers[k, j] = np.mean(d < 0.3)
    assert list(np.argmax(inliers, axis=1)) == [0, 1, 2], inliers
    off = inliers[~np.eye(3, dtype=bool)].max()
    assert np.diag(inliers).min() > 0.1 and np.diag(inliers).min() > 4 * off, inliers  # not a close call
    # and the left branch's end pose really is to the left (+y) and rotated counter-clockwise
    x, y, yaw = se2_from_matrix(poses_from_actions(acts[0])[-1])
    assert y > 5.0 and yaw > 0.5


def test_script_on_a_tiny_model_writes_png_rrd_and_three_branches(tmp_path, capsys):
    from PIL import Image

    from vidar_world.viz.rerun_log import read_rrd_summary

    result = _example().main(["--tiny", "--lidar", "8", "64", "--out", str(tmp_path), "--clips", "1"])
    out = capsys.readouterr().out
    header = out.splitlines()[0]
    for name in BRANCHES:
        assert f"{name} CD" in header
    assert len(re.findall(r"^\| \d\.\d \|", out, flags=re.M)) == 6  # one row per step, 0.5 .. 3.0 s
    assert re.search(r"^\| all \| \| \| \d/3 \|$", out, flags=re.M)  # --clips 1: the action-following summary
    assert result.cd.shape == (3, 6) and np.isfinite(result.cd).all() and (result.cd > 0).all()
    assert result.cross_cd.shape == (3, 3, 6)
    np.testing.assert_array_equal(result.cross_cd[[0, 1, 2], [0, 1, 2]], result.cd)
    assert "| imagined \\ true | left | straight | right |" in out
    assert result.pred_points.shape[:3] == (3, 6, 8 * 64) and result.true_points.shape[:3] == (3, 6, 8 * 64)
    # the actions reach the model: the three imagined branches differ (one batched call, not one state copied)
    assert not np.allclose(result.pred_points[0], result.pred_points[2])
    png = Image.open(tmp_path / "counterfactual.png")
    assert png.size[0] > 1000 and png.size[1] > 600
    assert "| mean |" in (tmp_path / "cd.md").read_text()
    rec = json.loads((tmp_path / "cd.json").read_text())  # the same numbers for scripts (the README's row)
    assert rec["branches"] == list(BRANCHES)
    np.testing.assert_allclose(rec["cd"], result.cd, rtol=1e-6)
    np.testing.assert_allclose(rec["mean_cd"], result.cd.mean(axis=1), rtol=1e-6)
    np.testing.assert_allclose(rec["cross_mean_cd"], result.cross_cd.mean(axis=2), rtol=1e-6)
    for k in range(3):
        assert f"{rec['mean_cd'][k]:.3f}" in (tmp_path / "cd.md").read_text()
    summary = read_rrd_summary(tmp_path / "counterfactual.rrd")
    for k, name in enumerate(BRANCHES):
        pred = summary[f"/world/branch/{name}/ego/lidar/pred"]
        assert pred["steps"] == [1, 2, 3, 4, 5, 6]
        assert pred["points"] == [int(v) for v in result.pred_valid[k].sum(axis=1)]
        assert summary[f"/world/branch/{name}/path"]["steps"] == [0, 1, 2, 3, 4, 5, 6]
        assert summary[f"/plots/cd/{name}"]["rows"] == 6
    assert summary["/world/ego/cam/CAM_FRONT/image"]["timelines"] == {"step", "time"}


def test_demo_runs_a_checkpoint_and_explains_a_missing_one(tmp_path, capsys):
    from vidar_world import demo
    from vidar_world.checkpoints import save_checkpoint
    from vidar_world.train import get_preset

    model = _example().tiny_model()
    ckpt = save_checkpoint(tmp_path / "tiny.pt", model=model.state_dict(), model_config=model.config, step=0,
                           train_config=get_preset("tiny"))
    world_cfg = demo.world_config_of_checkpoint(ckpt)  # the demo's world is the one the model trained on
    assert (world_cfg.lidar.beams, world_cfg.lidar.azimuths) == (8, 64)
    assert (world_cfg.camera.height, world_cfg.camera.width) == tuple(model.config.image_size)
    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    args = parser.parse_args(["--checkpoint", str(ckpt), "--out", str(tmp_path / "demo"), "--rerun", "none"])
    assert demo.run(args) == 0
    assert (tmp_path / "demo" / "counterfactual.png").is_file() and (tmp_path / "demo" / "cd.md").is_file()
    args = parser.parse_args(["--checkpoint", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "x")])
    assert demo.run(args) == 1
    err = capsys.readouterr().err
    assert "nope.pt" in err and "--checkpoint" in err

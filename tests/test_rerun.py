"""Rerun logging: write an .rrd, read it back, and let the `rerun` CLI verify it."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vidar_world.clip import CAMERA_NAMES
from vidar_world.geometry import ForecastGrid, se2_matrix
from vidar_world.viz.rerun_log import RerunLogger, colorize, default_blueprint, open_recording, read_rrd_summary

GRID = ForecastGrid(bev_size=8, z_bins=4)
LIDAR_TO_EGO = se2_matrix(0.9, 0.0, 0.0)
LIDAR_TO_EGO[2, 3] = 1.8  # the SynthTown mount: 0.9 m ahead of the rear axle, 1.8 m up


def _rerun_cli() -> str | None:
    here = Path(sys.executable).parent / "rerun"
    return str(here) if here.exists() else shutil.which("rerun")


def _write(tmp_path, branches=("left", "right"), steps=3):
    """A small recording: rig, 2 history frames, `steps` future steps per branch. Returns (path, counts)."""
    rng = np.random.default_rng(0)
    path = tmp_path / "rec.rrd"
    log = RerunLogger.open("file", path=path, branches=branches, grid=GRID, recording_id="test")
    K = np.tile(np.array([[40.0, 0, 28], [0, 40, 16], [0, 0, 1]]), (6, 1, 1))
    log.log_rig(K, np.tile(np.eye(4), (6, 1, 1)), LIDAR_TO_EGO, (32, 56))
    for k, step in enumerate((-1, 0)):
        log.log_cameras(step, rng.integers(0, 255, (6, 32, 56, 3), dtype=np.uint8))
        log.log_step(step, true_points=rng.normal(size=(20, 3)), ego_pose=se2_matrix(5.0 * step, 0, 0))
    counts = {}
    for b in branches:
        for s in range(1, steps + 1):
            valid = rng.random(50) < 0.7
            counts[(b, s)] = int(valid.sum())
            log.log_step(s, branch=b, pred_points=rng.normal(size=(50, 3)), pred_valid=valid,
                         true_points=rng.normal(size=(30, 3)), ego_pose=se2_matrix(5.0 * s, 0, 0.1 * s),
                         reward=float(s), occupancy=rng.normal(size=(4, 8, 8)), scalars={"cd": 0.1 * s})
    log.close()
    return path, counts


def test_rrd_round_trip_entities_timelines_and_point_counts(tmp_path):
    path, counts = _write(tmp_path)
    summary = read_rrd_summary(path)
    for b in ("left", "right"):
        root = f"/world/branch/{b}"
        for sub in ("ego", "path", "ego/lidar/pred", "ego/lidar/true", "ego/lidar/occupancy"):
            assert f"{root}/{sub}" in summary, f"missing {root}/{sub}"
        pred = summary[f"{root}/ego/lidar/pred"]
        assert pred["timelines"] == {"step", "time"}  # log_time is switched off
        assert pred["steps"] == [1, 2, 3]
        # Invalid rays are dropped: the row lengths are the valid counts, step by step.
        assert pred["points"] == [counts[(b, s)] for s in (1, 2, 3)]
        assert summary[f"{root}/ego/lidar/true"]["points"] == [30, 30, 30]
        assert summary[f"/plots/reward/{b}"]["rows"] == 3
        assert summary[f"/plots/cd/{b}"]["steps"] == [1, 2, 3]
    for name in CAMERA_NAMES:
        cam = summary[f"/world/ego/cam/{name}/image"]
        assert sorted(s for s in cam["steps"] if s is not None) == [-1, 0]
        assert f"/world/ego/cam/{name}" in summary  # the static cam_to_ego transform
    assert summary["/world/ego/lidar/true"]["points"] == [20, 20]
    assert summary["/world/ego"]["steps"] == [-1, 0]


def _static_translations(path, component="Transform3D:translation"):
    from rerun.chunk import RrdReader

    out = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        if chunk.is_static and component in batch.schema.names:
            out[chunk.entity_path] = np.asarray(batch.column(component).to_pylist()[-1], dtype=np.float64).ravel()
    return out


def test_lidar_mount_is_logged_for_every_root(tmp_path):
    """Clouds live in their own LiDAR frame: each root's `ego/lidar` must carry lidar_to_ego,
    also for a branch logged before the rig was known (and for a logger built with `lidar_to_ego`)."""
    path = tmp_path / "m.rrd"
    log = RerunLogger(open_recording("file", path=path), grid=GRID)
    log.log_step(1, branch="left", pred_points=np.zeros((3, 3)))  # before the rig
    log.log_rig(np.tile(np.eye(3), (6, 1, 1)), np.tile(np.eye(4), (6, 1, 1)), LIDAR_TO_EGO, (8, 8))
    log.close()
    tr = _static_translations(path)
    for root in ("/world", "/world/branch/left"):
        np.testing.assert_allclose(tr[f"{root}/ego/lidar"], [0.9, 0.0, 1.8])
    path2 = tmp_path / "n.rrd"
    log = RerunLogger(open_recording("file", path=path2), lidar_to_ego=LIDAR_TO_EGO)
    log.log_step(0, pred_points=np.zeros((3, 3)))
    log.close()
    np.testing.assert_allclose(_static_translations(path2)["/world/ego/lidar"], [0.9, 0.0, 1.8])


def test_rrd_carries_the_default_blueprint(tmp_path):
    from rerun.chunk import RrdReader

    path, _ = _write(tmp_path, branches=("left",), steps=1)
    reader = RrdReader(path)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    views = {c.entity_path for c in reader.stream(store=reader.blueprints()[0]) if c.entity_path.startswith("/view/")
             and "/" not in c.entity_path[len("/view/"):]}
    assert len(views) == 2 + 6 + 1  # 3-D all + 3-D left, six cameras, the scalar plot


def test_rerun_rrd_verify_accepts_the_file(tmp_path):
    cli = _rerun_cli()
    if cli is None:
        pytest.skip("rerun CLI not installed")
    path, _ = _write(tmp_path)
    env = dict(os.environ, RERUN_ANALYTICS="0")
    res = subprocess.run([cli, "rrd", "verify", str(path)], capture_output=True, text=True, env=env, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "without error" in res.stdout + res.stderr


def test_bad_inputs_raise_value_errors(tmp_path):
    with pytest.raises(ValueError, match="sink"):
        open_recording("screen", path=tmp_path / "x.rrd")
    with pytest.raises(ValueError, match="path"):
        open_recording("file")
    with pytest.raises(ValueError, match="color_by"):
        colorize(np.zeros((3, 3)), "intensity")
    with pytest.raises(FileNotFoundError):
        read_rrd_summary(tmp_path / "missing.rrd")
    log = RerunLogger(open_recording("file", path=tmp_path / "y.rrd"), grid=GRID)
    with pytest.raises(ValueError, match="pred_points"):
        log.log_step(0, pred_points=np.zeros((5, 2)))
    with pytest.raises(ValueError, match="pred_valid"):
        log.log_step(0, pred_points=np.zeros((5, 3)), pred_valid=np.ones(4, bool))
    with pytest.raises(ValueError, match="occupancy"):
        log.log_step(0, occupancy=np.zeros((3, 8, 8)))
    with pytest.raises(ValueError, match="branch"):
        log.log_step(0, branch="a/b")
    log.close()


def test_colorize_height_orders_colours():
    low, high = colorize(np.array([[0, 0, -3.0], [0, 0, 3.0]]), "height")
    # turbo goes from dark blue to dark red: low points are bluer, high points redder.
    assert low[2] > low[0] and high[0] > high[2]
    near, far = colorize(np.array([[1.0, 0, 0], [50.0, 0, 0]]), "range")
    assert not np.array_equal(near, far)


def test_blueprint_builds_without_branches():
    assert default_blueprint() is not None

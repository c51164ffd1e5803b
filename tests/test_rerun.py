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
from vidar_world.viz.rerun_log import (
    RerunLogger,
    SinkError,
    colorize,
    default_blueprint,
    open_recording,
    read_rrd_blueprint,
    read_rrd_summary,
    show_rrd,
    viewer_executable,
)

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


BRANCHES = ("left", "straight", "right")


def _matches(expr: str, entity: str) -> bool:
    """Does a `+ path` / `+ path/**` view-contents expression include `entity`?"""
    path = expr.removeprefix("+ ").strip()
    if path.endswith("/**"):
        base = path[:-3]
        return entity == base or entity.startswith(base + "/")
    return entity == path


def _layout(path):
    """(blueprint, root container, the 2 x K grid, the grid's views in order) of an .rrd's blueprint."""
    bp = read_rrd_blueprint(path)
    root = bp["containers"][bp["root"]]
    grids = [bp["containers"][c] for c in root["contents"] if c.startswith("container/")
             and bp["containers"][c]["kind"] == "grid"]
    assert len(grids) == 1, root
    cells = [bp["views"][v] for v in grids[0]["contents"]]
    return bp, root, grids[0], cells


def test_rrd_carries_the_counterfactual_blueprint(tmp_path):
    """The default blueprint of a branched recording: a 2 x 3 grid of top-down views (imagined on top,
    true below, one column per branch) with per-branch filters, a CD-only plot, the history camera,
    and the `step` timeline."""
    from rerun.chunk import RrdReader

    path, _ = _write(tmp_path, branches=BRANCHES, steps=2)
    reader = RrdReader(path)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    bp, root, grid, cells = _layout(path)
    assert root["kind"] == "horizontal"
    assert grid["grid_columns"] == 3 and len(cells) == 6
    assert [c["name"] for c in cells] == [f"{b}: {w}" for w in ("imagined", "true") for b in BRANCHES]
    for cell in cells:
        branch, what = cell["name"].split(": ")
        assert cell["kind"] == "3D" and cell["origin"] == "/world"
        # only that branch's subtree: its cloud, its box, its path
        assert cell["contents"] and all(e.startswith(f"+ /world/branch/{branch}/") for e in cell["contents"]), cell
        cloud = "pred" if what == "imagined" else "true"
        assert f"+ /world/branch/{branch}/ego/lidar/{cloud}" in cell["contents"]
        assert {f"+ /world/branch/{branch}/ego/box", f"+ /world/branch/{branch}/path"} <= set(cell["contents"])
        assert not any(_matches(e, f"/world/branch/{branch}/ego/lidar/{'true' if cloud == 'pred' else 'pred'}")
                       for e in cell["contents"])
        # a fixed eye, high above the scene, looking (nearly) straight down, forward = up the screen
        eye = cell["eye"]
        pos, target = np.array(eye["position"]), np.array(eye["look_target"])
        assert pos[2] - target[2] > 50.0 and np.hypot(*(pos - target)[:2]) < 0.1 * (pos[2] - target[2])
        assert pos[0] < target[0] and eye["eye_up"] == [0.0, 0.0, 1.0]
    eyes = {tuple(c["eye"]["position"]) for c in cells}
    assert len(eyes) == 1  # the same eye in every cell, so the columns compare
    plots = [v for v in bp["views"].values() if v["kind"] == "TimeSeries"]
    assert len(plots) == 1 and plots[0]["origin"] == "/plots/cd"  # the reward (another unit) is not on that axis
    assert not any(_matches(e.replace("$origin", "/plots/cd"), "/plots/reward/left") for e in plots[0]["contents"])
    cam = [v for v in bp["views"].values() if v["kind"] == "2D"]
    assert len(cam) == 1 and cam[0]["origin"] == "/world/ego/cam/CAM_FRONT/image"
    assert cam[0]["name"].startswith("history: CAM_FRONT")
    assert bp["time_panel"]["timeline"] == "step"


def test_cd_series_are_drawn_in_the_branch_colours(tmp_path):
    from rerun.chunk import RrdReader

    from vidar_world.viz.rerun_log import BRANCH_COLORS

    path, _ = _write(tmp_path, branches=BRANCHES, steps=1)
    reader = RrdReader(path)
    colours = {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        batch = chunk.to_record_batch()
        if "/overrides/plots/cd/" in chunk.entity_path and "SeriesLines:colors" in batch.schema.names:
            branch = chunk.entity_path.split("/overrides/plots/cd/")[1].split("/")[0]
            colours[branch] = batch.column("SeriesLines:colors").to_pylist()[-1][0]
    for b in BRANCHES:
        r, g, bl = BRANCH_COLORS[b]
        assert colours[b] == (r << 24) | (g << 16) | (bl << 8) | 0xFF  # rerun packs RGBA into one u32


def _fake_clip(H=3, N=40, h=16, w=24):
    from types import SimpleNamespace

    rng = np.random.default_rng(1)
    return SimpleNamespace(
        num_history=H, images=rng.integers(0, 255, (H, 6, h, w, 3), dtype=np.uint8),
        history_points=rng.normal(size=(H, N, 3)).astype(np.float32), history_valid=np.ones((H, N), bool),
        ego_poses=np.stack([se2_matrix(5.0 * k, 0.0, 0.0) for k in range(H)]),
        intrinsics=np.tile(np.array([[20.0, 0, 12], [0, 20, 8], [0, 0, 1]]), (6, 1, 1)),
        cam_to_ego=np.tile(np.eye(4), (6, 1, 1)), lidar_to_ego=LIDAR_TO_EGO)


def test_branch_views_leave_out_the_history_sweep_and_cameras_are_of_now(tmp_path):
    """The demo's logging (`log_to_rerun`): no entity a branch view includes carries the history sweep at
    steps >= 1, the sweep itself is cleared at step 1, and the camera images are those of step 0 only."""
    from rerun.chunk import RrdReader

    from vidar_world.demo import (
        CounterfactualResult,
        branch_actions,
        log_to_rerun,
        poses_from_actions,
    )

    clip = _fake_clip()
    K, T, M = 3, 2, 30
    rng = np.random.default_rng(2)
    actions = branch_actions(5.0, steps=T)
    result = CounterfactualResult(
        names=BRANCHES, actions=actions, poses=np.stack([poses_from_actions(a) for a in actions]),
        pred_points=rng.normal(size=(K, T, M, 3)), pred_valid=np.ones((K, T, M), bool),
        true_points=rng.normal(size=(K, T, M, 3)), true_valid=np.ones((K, T, M), bool),
        rewards=np.full((K, T), 0.3), cd=np.ones((K, T)), lidar_to_ego=LIDAR_TO_EGO, clip=clip)
    path = tmp_path / "cf.rrd"
    log = RerunLogger.open("file", path=path, branches=BRANCHES, grid=GRID, png_style=True, point_radius=-1.5)
    log_to_rerun(result, log)
    log.close()
    _, _, _, cells = _layout(path)
    included = lambda entity: any(_matches(e, entity) for c in cells for e in c["contents"])
    rows: dict[str, list] = {}  # entity -> [(step, columns)]
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        if "step" in batch.schema.names:
            rows.setdefault(chunk.entity_path, []).extend((s, set(batch.schema.names)) for s in batch.column("step").to_pylist())
    sweep = "/world/ego/lidar/true"
    assert not included(sweep) and not any(included(e) for e in rows if e.startswith("/world/ego"))
    for entity in rows:
        if included(entity):
            assert entity.startswith("/world/branch/"), entity
    # the history sweep: logged at steps -2..0, then a Clear at step 1, so no view shows it in the future
    assert sorted(s for s, cols in rows[sweep] if "Points3D:positions" in cols) == [-2, -1, 0]
    assert [s for s, cols in rows[sweep] if any(c.startswith("Clear:") for c in cols)] == [1]
    # each branch's truth starts from the observed sweep of "now" (step 0), then its own future
    summary = read_rrd_summary(path)
    for b in BRANCHES:
        assert summary[f"/world/branch/{b}/ego/lidar/true"]["steps"] == [0, 1, 2]
        assert summary[f"/world/branch/{b}/ego/lidar/true"]["points"][0] == clip.history_valid[-1].sum()
    for name in CAMERA_NAMES:  # the cameras of "now" only: what the view titled "history: ... (t = 0)" shows
        assert summary[f"/world/ego/cam/{name}/image"]["steps"] == [0]


def _dead_url() -> str:
    import socket

    with socket.socket() as s:  # a port nothing listens on (bound, then released)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"rerun+http://127.0.0.1:{port}/proxy"


def test_grpc_sink_with_nothing_listening_fails_soft(tmp_path, capsys):
    log = RerunLogger.open("grpc", url=_dead_url(), branches=BRANCHES, grid=GRID)
    err = capsys.readouterr().err
    assert not log.enabled and "nothing listening" in log.failure
    assert len([line for line in err.splitlines() if line.startswith("warning:")]) == 1
    log.log_step(1, branch="left", pred_points=np.zeros((3, 3)), reward=1.0)  # no-ops, no errors
    assert log.seek(1) is False
    log.close()
    with pytest.raises(SinkError, match="nothing listening"):
        open_recording("grpc", url=_dead_url(), fail_soft=False)


def test_spawn_uses_the_installed_viewer_and_fails_soft(monkeypatch, capsys):
    import rerun as rr

    calls = []

    def no_viewer(**kwargs):
        calls.append(kwargs)
        raise RuntimeError("Failed to find Rerun Viewer executable in PATH.\n\n    more text")

    monkeypatch.setattr(rr, "spawn", no_viewer)
    log = RerunLogger.open("spawn", branches=BRANCHES)
    assert not log.enabled and "Failed to find Rerun Viewer" in log.failure
    here = Path(sys.executable).parent / "rerun"
    assert calls[0]["executable_path"] == (str(here) if here.is_file() else None)  # the venv's viewer, not PATH's
    assert viewer_executable() == calls[0]["executable_path"]
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warning:") and "spawn" in err[0]


def test_a_flush_that_fails_warns_instead_of_raising(tmp_path, capsys):
    log = RerunLogger(open_recording("file", path=tmp_path / "f.rrd"), grid=GRID)
    log.log_step(0, pred_points=np.zeros((3, 3)))

    def broken(**kwargs):
        raise RuntimeError("gRPC has been unable to connect for 6s, uri: rerun+http://127.0.0.1:9877/proxy")

    log.rec.flush = broken
    log.close()
    assert not log.enabled and "unable to connect" in log.failure
    assert capsys.readouterr().err.count("warning:") == 1


def test_demo_without_a_viewer_still_writes_png_and_cd_table(tmp_path, capsys):
    """`vidar-world demo --rerun grpc --rerun-url <nothing there>`: exit 0, one warning, PNG and cd.md."""
    import argparse
    import importlib.util

    from vidar_world import demo
    from vidar_world.checkpoints import save_checkpoint
    from vidar_world.train import get_preset

    spec = importlib.util.spec_from_file_location("cf_example", Path(__file__).parents[1] / "examples" / "counterfactual.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    model = example.tiny_model()
    ckpt = save_checkpoint(tmp_path / "tiny.pt", model=model.state_dict(), model_config=model.config, step=0,
                           train_config=get_preset("tiny"))
    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    out = tmp_path / "demo"
    args = parser.parse_args(["--checkpoint", str(ckpt), "--out", str(out), "--rerun", "grpc", "--rerun-url", _dead_url()])
    assert demo.run(args) == 0
    captured = capsys.readouterr()
    assert (out / "counterfactual.png").is_file() and "| mean |" in (out / "cd.md").read_text()
    assert not (out / "counterfactual.rrd").exists()
    warnings = [line for line in captured.err.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and "grpc" in warnings[0]
    assert "counterfactual.rrd" not in captured.out  # the summary line does not claim a recording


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
    with pytest.raises(FileNotFoundError):
        show_rrd(tmp_path / "missing.rrd")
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


def test_png_style_greys_the_road_and_colours_the_truth(tmp_path):
    """`png_style` colours as counterfactual.png: road returns grey (and half size), the truth like the prediction."""
    from vidar_world.viz.rerun_log import ROAD_COLOR

    log = RerunLogger(open_recording("file", path=tmp_path / "s.rrd"), lidar_to_ego=LIDAR_TO_EGO, png_style=True,
                      point_radius=-2.0)
    p = np.array([[5.0, 0.0, -1.8], [5.0, 0.0, 0.5]])  # the road (1.8 m below the LiDAR) and a wall point
    colours, radii = log._colors(p), log._radii(p, 1.0)
    assert tuple(colours[0]) == ROAD_COLOR and tuple(colours[1]) != ROAD_COLOR
    assert radii[0] == -1.0 and radii[1] == -2.0
    with pytest.raises(ValueError, match="branch_view_contents|what"):
        from vidar_world.viz.rerun_log import branch_view_contents

        branch_view_contents("left", "occupancy")

"""Issue 13, files: commands that destroyed data, checkpoints that loaded what they should not, the CLI's errors.

Each test reproduces one reported case (the envs' cases are in
test_bad_input_envs.py); docs/errors.md lists what each kind of bad input gets now.
"""
import hashlib
import json
import os
import time

import numpy as np
import pytest
import torch

import vidar_world
from vidar_world import checkpoints as ck
from vidar_world.cli import main as cli_main
from vidar_world.data.nuscenes_writer import NuScenesWriter, SceneFrames, export_synthtown
from vidar_world.model.config import preset
from vidar_world.model.vidar import ViDAR

TOWN = (1_000_000,)
WC = {"camera": {"height": 32, "width": 48}, "lidar": {"beams": 8, "azimuths": 32}}


def sha(path) -> str:
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def tree(root) -> dict:
    """Every file under `root` -> its sha256."""
    out = {}
    for d, _, files in os.walk(root):
        for f in files:
            p = os.path.join(d, f)
            out[os.path.relpath(p, root)] = sha(p)
    return out


# ----------------------------------------------------------------------------- item 1: export-nuscenes --version


def tiny_scene(name: str, T: int = 2, t0: int = 0) -> SceneFrames:
    K = np.tile(np.array([[10.0, 0, 4], [0, 10.0, 4], [0, 0, 1]]), (6, 1, 1))
    return SceneFrames(
        name=name, images=np.full((T, 6, 8, 8, 3), 100, np.uint8),
        points=[np.array([[5.0, 1.0, 0.5], [7.0, -2.0, 0.0]], np.float32) for _ in range(T)],
        ego_poses=np.tile(np.eye(4), (T, 1, 1)), intrinsics=K, cam_to_ego=np.tile(np.eye(4), (6, 1, 1)),
        lidar_to_ego=np.eye(4), timestamps_us=1_600_000_000_000_000 + t0 + 500_000 * np.arange(T),
    )


def write_version(root, version, names):
    with NuScenesWriter(str(root), version) as w:
        for i, n in enumerate(names):
            w.add_scene(tiny_scene(n, t0=10_000_000 * i), "train")


@pytest.fixture()
def two_versions(tmp_path):
    """X/precious.txt next to X/nus, which holds versions v1.0-a and v1.0-b (and a user's note in v1.0-a)."""
    x = tmp_path / "X"
    root = x / "nus"
    write_version(root, "v1.0-a", ["scene-a0", "scene-a1"])
    write_version(root, "v1.0-b", ["scene-b0"])
    (root / "v1.0-a" / "notes.txt").write_text("mine")
    (x / "precious.txt").write_text("keep me")
    return x, root


# "ABSOLUTE" stands for an absolute path inside the test's own folder (never a real system folder)
@pytest.mark.parametrize("bad", ["..", "", ".", "a/b", "../v1.0-a", "v1.0-a/..", "v1.0-a/../..", "ABSOLUTE", "v1.0-a\n", "mini"])
def test_export_refuses_a_bad_version_name_before_touching_disk(two_versions, bad):
    x, root = two_versions
    if bad == "ABSOLUTE":
        bad = str(x / "absolute-target")
    before = tree(x)
    with pytest.raises(ValueError, match="version"):
        NuScenesWriter(str(root), bad, overwrite=True)
    fresh = x / "fresh"
    with pytest.raises(ValueError, match="version"):
        export_synthtown(str(fresh), {"train": 1}, version=bad, frames=2, overwrite=True, progress=False)
    assert tree(x) == before and not fresh.exists()


def test_export_nuscenes_cli_with_version_dotdot_deletes_nothing(two_versions, capsys):
    x, root = two_versions
    before = tree(x)
    for bad in ("..", ""):
        rc = cli_main(["export-nuscenes", "--out", str(root), "--version", bad, "--overwrite", "--train", "1",
                       "--val", "0", "--test", "0", "--frames", "8", "--no-progress"])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and err[0].startswith("vidar-world: error:") and "--version" in err[0]
    assert tree(x) == before


def test_overwrite_replaces_only_that_versions_tables(two_versions):
    x, root = two_versions
    b_before = tree(root / "v1.0-b")
    b_samples = [f for f in tree(root / "samples") if "scene-b0" in f]
    assert b_samples
    with pytest.raises(FileExistsError, match="--overwrite"):
        write_version(root, "v1.0-a", ["scene-new"])
    with NuScenesWriter(str(root), "v1.0-a", overwrite=True) as w:
        w.add_scene(tiny_scene("scene-new"), "val")
    scenes = json.loads((root / "v1.0-a" / "scene.json").read_text())
    assert [s["name"] for s in scenes] == ["scene-new"]
    assert json.loads((root / "v1.0-a" / "splits.json").read_text()) == {"val": ["scene-new"]}
    assert (root / "v1.0-a" / "notes.txt").read_text() == "mine"  # not one of the writer's tables: kept
    assert tree(root / "v1.0-b") == b_before  # the sibling version is untouched
    assert all((root / "samples" / f).is_file() for f in b_samples)
    assert (x / "precious.txt").read_text() == "keep me"


# ----------------------------------------------------------------------------- item 3: export A.pt A.pt


@pytest.fixture(scope="module")
def tiny_vidar():
    torch.manual_seed(0)
    return ViDAR(preset("tiny"))


def training_checkpoint(path, model):
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    return ck.save_checkpoint(path, model=model, model_config=model.config, step=5, optimizer=opt, train_config={"lr": 1e-3})


def test_export_onto_the_source_is_refused(tmp_path, tiny_vidar, capsys):
    a = training_checkpoint(tmp_path / "run" / "last.pt", tiny_vidar)
    digest = sha(a)
    (tmp_path / "link.pt").symlink_to(a)
    for dst in (a, tmp_path / "run" / ".." / "run" / "last.pt", tmp_path / "link.pt"):
        with pytest.raises(ValueError, match="same file"):
            ck.export_weights(a, dst)
        assert ck._main(["export", str(a), str(dst)]) == 2
        err = capsys.readouterr().err
        assert "same file" in err and "python -m vidar_world.checkpoints export" in err and "last-weights.pt" in err
    assert sha(a) == digest and ck.load_checkpoint(a)["optimizer"] is not None
    out = ck.export_weights(a, tmp_path / "last-weights.pt")  # another file is fine
    assert ck.load_checkpoint(out)["optimizer"] is None


# ----------------------------------------------------------------------------- item 4: NaN weights


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_checkpoint_with_nonfinite_weights_is_refused(tmp_path, tiny_vidar, value):
    state = {k: v.clone() for k, v in tiny_vidar.state_dict().items()}
    name = next(k for k, v in state.items() if v.is_floating_point() and v.numel() > 4)
    state[name].view(-1)[3] = value
    p = ck.save_checkpoint(tmp_path / "nan.pt", model=state, model_config=tiny_vidar.config, half=True)
    for load in (ck.load_model, vidar_world.load_pretrained):
        with pytest.raises(ValueError, match=rf"nan\.pt.*non-finite.*{name.replace('.', '[.]')}"):
            load(p)
    ok = ck.save_checkpoint(tmp_path / "ok.pt", model=tiny_vidar, model_config=tiny_vidar.config)
    assert isinstance(ck.load_model(ok), ViDAR)


# ----------------------------------------------------------------------------- item 8: incomplete model_config


def test_incomplete_or_missing_model_config_is_refused(tmp_path, tiny_vidar):
    full = ck._plain(tiny_vidar.config)
    p = tmp_path / "ck.pt"

    def save(cfg):
        return ck.save_checkpoint(p, model=tiny_vidar, model_config=cfg)

    save(None)
    with pytest.raises(ValueError, match="no model_config"):
        ck.load_model(p)
    save({k: v for k, v in full.items() if k not in ("image_size", "loss")})
    with pytest.raises(ValueError, match=r"missing.*image_size.*loss|missing.*loss.*image_size"):
        ck.load_model(p)
    save({**full, "grid": {k: v for k, v in full["grid"].items() if k != "z_bins"}})
    with pytest.raises(ValueError, match=r"grid\.z_bins"):
        ck.load_model(p)
    # keys added after v1, with v1-reproducing defaults, may be absent
    save({k: v for k, v in full.items() if k not in ck.POST_V1_MODEL_KEYS})
    m = ck.load_model(p)
    assert m.config == tiny_vidar.config


@pytest.mark.parametrize("name", sorted(p.name for p in ck.DEFAULT_CHECKPOINT.parent.glob("*.pt")))
def test_shipped_checkpoints_still_load(name):
    m = ck.load_model(ck.DEFAULT_CHECKPOINT.parent / name)
    assert isinstance(m, ViDAR) and not m.training


# ----------------------------------------------------------------------------- item 10: one-line CLI errors


def test_cli_value_errors_print_one_line_and_exit_2(tmp_path, capsys, monkeypatch):
    argv = ["export-nuscenes", "--out", str(tmp_path / "nus"), "--version", "..", "--train", "1", "--val", "0",
            "--test", "0", "--no-progress"]
    monkeypatch.delenv("VIDAR_WORLD_DEBUG", raising=False)
    assert cli_main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vidar-world: error: ") and "Traceback" not in captured.err
    assert "--debug" in lines[0]  # says how to get the traceback
    with pytest.raises(ValueError, match="version"):  # the traceback on request, two ways
        cli_main(["--debug"] + argv)
    with pytest.raises(ValueError, match="version"):
        cli_main(argv + ["--debug"])
    monkeypatch.setenv("VIDAR_WORLD_DEBUG", "1")
    with pytest.raises(ValueError, match="version"):
        cli_main(argv)


# ----------------------------------------------------------------------------- item 11: file modes and orphans


@pytest.fixture()
def umask_027():
    old = os.umask(0o027)
    yield
    os.umask(old)


def clip_for_cache():
    from vidar_world.config_utils import from_dict
    from vidar_world.data.dataset import SynthTownDataset
    from vidar_world.world.config import WorldConfig

    return SynthTownDataset("val", 1, from_dict(WorldConfig, WC))[0]


DEAD_PID = 99_999_999  # above Linux's pid_max: never a live process


def test_checkpoint_and_cache_files_get_the_umask_mode(tmp_path, tiny_vidar, umask_027):
    from vidar_world.data.cache import save_clip

    p = ck.save_checkpoint(tmp_path / "ck.pt", model=tiny_vidar, model_config=tiny_vidar.config)
    assert p.stat().st_mode & 0o777 == 0o640
    c = tmp_path / "cache" / "town1_clip0.npz"
    save_clip(c, clip_for_cache(), {"x": 1})
    assert c.stat().st_mode & 0o777 == 0o640
    os.umask(0o022)
    ck.save_checkpoint(p, model=tiny_vidar, model_config=tiny_vidar.config)
    assert p.stat().st_mode & 0o777 == 0o644


def test_orphan_temp_files_of_the_same_target_are_cleaned(tmp_path, tiny_vidar):
    from vidar_world.data.cache import save_clip

    old = time.time() - 2 * 86400
    d = tmp_path / "run"
    d.mkdir()
    orphans = [f".last.pt.{DEAD_PID}.abcd_123.tmp", ".last.pt.k3j2h1g0.tmp"]  # a killed write; one of the old naming
    keep = [f".last.pt.{os.getppid()}.zzzzzzzz.tmp",  # a live writer's
            f".other.pt.{DEAD_PID}.abcd_123.tmp", "last.pt.tmp", "notes.tmp", f".last.pt.{DEAD_PID}.abc.tmp.bak"]
    for n in orphans + keep:
        (d / n).write_bytes(b"partial")
    os.utime(d / orphans[1], (old, old))
    ck.save_checkpoint(d / "last.pt", model=tiny_vidar, model_config=tiny_vidar.config)
    assert sorted(os.listdir(d)) == sorted(keep + ["last.pt"])
    cd = tmp_path / "cache"
    cd.mkdir()
    c_orphans = [f".town1_clip0.npz.{DEAD_PID}.q1w2e3r4.tmp.npz", "tmpq1w2e3r4.tmp.npz"]
    c_keep = [f".town1_clip1.npz.{DEAD_PID}.q1w2e3r4.tmp.npz", f".town1_clip0.npz.{os.getppid()}.q1w2e3r4.tmp.npz"]
    for n in c_orphans + c_keep:
        (cd / n).write_bytes(b"partial")
    os.utime(cd / c_orphans[1], (old, old))
    save_clip(cd / "town1_clip0.npz", clip_for_cache(), {"x": 1})
    assert sorted(os.listdir(cd)) == sorted(c_keep + ["town1_clip0.npz"])

"""The reader on one real nuScenes keyframe (v1.0-mini scene-0061), checked against nuscenes-devkit.

The keyframe lives outside the repository (nuScenes is CC BY-NC-SA 4.0: never copied into it):
`../shared/data/nuscenes-real-sample/` next to the checkout, or `$VIDAR_NUSCENES_REAL_SAMPLE`.
Every test here is skipped when it is absent. The golden values in
`tests/data/nuscenes_real_projection.npz` come from the official devkit
(`tests/data/make_nuscenes_golden.py`, run in a separate venv: the devkit pins numpy<2).
"""
import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest
from script_loader import load_script

from vidar_world.clip import CAMERA_NAMES
from vidar_world.data import nuscenes as nu

HERE = Path(__file__).resolve().parent
REAL = Path(os.environ.get("VIDAR_NUSCENES_REAL_SAMPLE", HERE.parents[1] / "shared" / "data" / "nuscenes-real-sample"))
VERSION = "v1.0-mini-demo"
GOLDEN = HERE / "data" / "nuscenes_real_projection.npz"
W, H = 1600, 900

pytestmark = pytest.mark.skipif(not (REAL / VERSION / "scene.json").is_file(),
                                reason=f"real nuScenes keyframe not found at {REAL} (set VIDAR_NUSCENES_REAL_SAMPLE)")


@pytest.fixture(scope="module")
def golden():
    with np.load(GOLDEN, allow_pickle=False) as g:
        return {k: g[k] for k in g.files}


@pytest.fixture(scope="module")
def real_clip():
    ds = nu.NuScenesDataset(str(REAL), VERSION, "all", num_history=1, num_future=0)
    return ds, ds[0]


def lidar_file(ds):
    scene = ds.index.scenes["scene-0061"]
    f = ds.index.sensor_file(scene.samples[0], nu.LIDAR_CHANNEL, scene)
    return os.path.join(ds.root, f.filename)


def project_clip(clip, c, points):
    """LiDAR-frame points `[n, 3]` -> pixels `[n, 2]` in the devkit's convention (centres at integers),
    through the clip's calibration exactly as the model chains it: inv(cam_to_ego) @ lidar_to_ego."""
    T = np.linalg.inv(clip.cam_to_ego[c].astype(np.float64)) @ clip.lidar_to_ego.astype(np.float64)
    p = points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    uvw = p @ clip.intrinsics[c].astype(np.float64).T
    return uvw[:, :2] / uvw[:, 2:3] - nu.PIXEL_CENTER_SHIFT


def test_real_projection_matches_the_devkit(real_clip, golden):
    """Per-camera ego poses: the reader's projection of a few hundred LiDAR points per camera lands
    where nuscenes-devkit's map_pointcloud_to_image puts them (target: median <= 1 px at 1600x900)."""
    ds, clip = real_clip
    assert clip.images.shape == (1, 6, H, W, 3)
    raw = nu.read_pcd_bin(lidar_file(ds))
    scene = ds.index.scenes["scene-0061"]
    for c, ch in enumerate(CAMERA_NAMES):
        idx, want = golden[f"{ch}_index"], golden[f"{ch}_uv"]
        assert len(idx) >= 250
        np.testing.assert_array_equal(raw[idx, :3], golden[f"{ch}_xyz"])  # the same file, the same points
        assert clip.history_valid[0][idx].all()  # the devkit's points are none of the near returns
        err = np.linalg.norm(project_clip(clip, c, clip.history_points[0][idx]) - want, axis=1)
        # float32 calibration and points give ~0.005 px; 0.1 px on the max leaves room for nothing else.
        assert np.median(err) <= 1.0 and err.max() <= 0.1, (ch, np.median(err), err.max())

        # The check can fail: with the LiDAR's ego pose for the camera (the old reader), the cameras that fire
        # 20-45 ms before the LiDAR land 14-41 px off while the car drives ~9 m/s.
        cam = ds.index.sensor_file(scene.samples[0], ch, scene)
        stale = dataclasses.replace(clip, cam_to_ego=clip.cam_to_ego.copy())
        stale.cam_to_ego[c] = ds.index.sensor_to_ego(cam).astype(np.float32)
        stale_err = np.median(np.linalg.norm(project_clip(stale, c, clip.history_points[0][idx]) - want, axis=1))
        offset_ms = abs(clip.meta["camera_time_offsets_us"][c]) / 1e3
        if offset_ms > 15:
            assert stale_err > 5.0, (ch, offset_ms, stale_err)


def test_real_projection_through_the_model_encoder(real_clip, golden):
    """The model's own projection (`encoder.project_to_cameras`) uses the same chain: its grid, turned back
    into pixels by the encoder's own formula, matches the devkit too."""
    import torch

    from vidar_world.model.encoder import project_to_cameras

    _, clip = real_clip
    for c, ch in enumerate(CAMERA_NAMES):
        idx, want = golden[f"{ch}_index"], golden[f"{ch}_uv"]
        pts = torch.from_numpy(clip.history_points[0][idx])[:, None, :]  # [Q, 1, 3]
        grid, visible = project_to_cameras(pts, torch.from_numpy(clip.intrinsics)[None], torch.from_numpy(clip.cam_to_ego)[None],
                                           torch.from_numpy(clip.lidar_to_ego)[None], (H, W))
        g = grid[0, c, :, 0].double().numpy()
        # encoder: gx = (u + 0.5) / w * 2 - 1 with u = K-projection of the clip's intrinsics
        u = np.stack([(g[:, 0] + 1) / 2 * W - 0.5, (g[:, 1] + 1) / 2 * H - 0.5], 1) - nu.PIXEL_CENTER_SHIFT
        err = np.linalg.norm(u - want, axis=1)
        assert visible[0, c, :, 0].all() and np.median(err) <= 1.0 and err.max() <= 0.1, (ch, np.median(err), err.max())


def test_real_near_returns_are_invalid(real_clip, golden):
    """The devkit's remove_close(1.0) box (|x|, |y| < 1 m in the sensor frame) is invalid in the clip,
    which covers every return within 1 m of the sensor (8,029 of 34,688 here)."""
    ds, clip = real_clip
    raw = nu.read_pcd_bin(lidar_file(ds))
    assert len(raw) == golden["num_points"] == 34688
    near = nu.near_sensor_mask(raw)
    assert near.sum() == golden["near_count"] == 8274
    valid = clip.history_valid[0]
    assert valid.shape == (34688,) and not valid[near].any() and valid[~near].all()
    ball = np.linalg.norm(raw[:, :3], axis=1) < 1.0
    assert ball.sum() == 8029 and not valid[ball].any()
    # the clip's points keep the file's order and are centred on the sensor
    np.testing.assert_allclose(np.linalg.norm(clip.history_points[0], axis=1), np.linalg.norm(raw[:, :3], axis=1), rtol=1e-5, atol=1e-5)
    # near_radius=0 keeps them (the option is real)
    keep = nu.NuScenesDataset(str(REAL), VERSION, "all", num_history=1, num_future=0, near_radius=0)[0]
    assert keep.history_valid[0].all()


def test_real_keyframe_runs_the_shipped_model_and_env(real_clip):
    """`ViDAR-Imagine-v0` with the shipped checkpoint starts from the real keyframe (1 history frame, resized
    to the model's image size) and imagines finite clouds inside its observation space."""
    import gymnasium as gym
    import torch

    import vidar_world  # noqa: F401  (registers the ids)
    from vidar_world.checkpoints import DEFAULT_CHECKPOINT, load_model
    from vidar_world.clip import collate
    from vidar_world.data.resize import scale_intrinsics

    _, full = real_clip
    model = load_model(DEFAULT_CHECKPOINT)
    size = tuple(model.config.image_size)
    clip = nu.NuScenesDataset(str(REAL), VERSION, "all", num_history=1, num_future=0, image_size=size)[0]
    assert clip.images.shape == (1, 6) + size + (3,)
    np.testing.assert_allclose(clip.intrinsics, scale_intrinsics(full.intrinsics, (H, W), size), rtol=1e-6)
    with torch.no_grad():
        occ = model.occupancy(model.encode_batch(collate([clip])))
    assert occ.shape == (1, model.config.grid.z_bins, model.config.grid.bev_size, model.config.grid.bev_size)
    assert torch.isfinite(occ).all()

    env = gym.make("ViDAR-Imagine-v0", model=model)
    obs, info = env.reset(seed=0, options={"history": full})  # the env resizes the 1600x900 clip itself
    assert env.observation_space.contains(obs)
    pts = obs["points"][obs["valid"].astype(bool)]
    assert len(pts) > 1000 and np.isfinite(pts).all()
    assert np.linalg.norm(pts, axis=1).min() >= 1.0  # the reset observation has no near return
    for _ in range(2):
        obs, reward, *_ = env.step(np.array([0.5, 0.0, 0.0], np.float32))
        assert env.observation_space.contains(obs) and np.isfinite(reward)
        imagined = obs["points"][obs["valid"].astype(bool)]
        assert len(imagined) > 0 and np.isfinite(imagined).all()
        assert np.abs(imagined[:, :2]).max() <= model.config.grid.xy_range + 1e-3
    env.close()


def test_real_keyframe_example_runs(tmp_path, capsys):
    """`examples/nuscenes_real_keyframe.py` (the docs' picture and domain-gap numbers) runs on the keyframe."""
    ex = load_script("examples/nuscenes_real_keyframe.py")
    # the constant-velocity action from the six cameras' ego poses: ~9.2 m/s straight on in scene-0061
    ds = nu.NuScenesDataset(str(REAL), VERSION, "all", num_history=1, num_future=0)
    a = ex.constant_velocity_action(ds, ds[0])
    assert 4.4 < a[0] < 4.8 and abs(a[1]) < 0.2 and abs(a[2]) < 0.01
    out = tmp_path / "real.png"
    assert ex.main(["--root", str(REAL), "--synthtown", "0", "--out", str(out)]) == 0
    assert out.stat().st_size > 20_000
    table = capsys.readouterr().out
    assert "| real nuScenes (scene-0061) | 1 frame |" in table

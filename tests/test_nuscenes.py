"""nuScenes layout: writer -> files -> reader round trips, bad input, resizing, the data-source switch."""
import dataclasses
import json
import os

import numpy as np
import pytest

from vidar_world import geometry as g
from vidar_world.clip import CAMERA_NAMES, Clip, collate
from vidar_world.data import nuscenes as nu
from vidar_world.data.nuscenes_writer import NuScenesWriter, scene_from_clip
from vidar_world.data.resize import resize_clip, scale_intrinsics
from vidar_world.data.sources import dataset_from_spec, parse_spec

VERSION = "v1.0-synthtown-mini"
YAWS = (0.0, 55.0, -55.0, 180.0, 110.0, -110.0)  # nuScenes-like ring, degrees


def rig(h=24, w=40, fov=70.0):
    """Intrinsics [6, 3, 3] (pixel centres at j + 0.5) and cam_to_ego [6, 4, 4] of a 6-camera ring."""
    f = 0.5 * w / np.tan(np.deg2rad(fov) / 2)
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    Ts = []
    for yaw in np.deg2rad(YAWS):
        fwd, right = np.array([np.cos(yaw), np.sin(yaw), 0]), np.array([np.sin(yaw), -np.cos(yaw), 0])
        T = np.eye(4)
        T[:3, :3] = np.stack([right, [0, 0, -1], fwd], axis=1)  # OpenCV axes (x right, y down, z fwd) in ego
        T[:3, 3] = [1.0 * np.cos(yaw) + 0.5, 0.4 * np.sin(yaw), 1.6]
        Ts.append(T)
    return np.repeat(K[None], 6, 0).astype(np.float32), np.stack(Ts).astype(np.float32)


def smooth_images(rng, n, h, w):
    """`[n, h, w, 3]` uint8: gradients and a few boxes (JPEG-friendly, like rendered frames)."""
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    out = np.empty((n, h, w, 3), np.uint8)
    for i in range(n):
        a = rng.uniform(0, 1, (3, 3))
        img = 40 + 160 * (a[:, 0] * xx[..., None] + a[:, 1] * yy[..., None] + 0.3 * a[:, 2])
        for _ in range(3):
            y0, x0 = rng.integers(0, h - 4), rng.integers(0, w - 4)
            img[y0 : y0 + rng.integers(3, h // 2), x0 : x0 + rng.integers(3, w // 2)] = rng.uniform(0, 255, 3)
        out[i] = np.clip(img, 0, 255)
    return out


def synthetic_clip(seed=0, H=2, F=3, N=300, h=24, w=40):
    """A plausible clip plus images for its future frames: (clip, future_images [F, 6, h, w, 3])."""
    rng = np.random.default_rng(seed)
    K, C = rig(h, w)
    poses = [g.se2_matrix(*rng.uniform([-50, -50, -np.pi], [50, 50, np.pi]))]
    acts = rng.uniform([0.0, -0.5, -0.3], [6.0, 0.5, 0.3], (H + F - 1, 3))
    for a in acts:
        poses.append(g.apply_action(poses[-1], a))
    pts = rng.normal(0, 15, (H + F, N, 3)).astype(np.float32)
    # |x| >= 1 m: outside the reader's near-return box (|x|, |y| < 1 m are marked invalid, test_near_returns_*),
    # so that every written point comes back valid.
    pts[..., 0] += np.where(pts[..., 0] >= 0, 1.0, -1.0).astype(np.float32)
    valid = rng.random((H + F, N)) < 0.7
    pts[~valid] = 0
    L = np.eye(4, dtype=np.float32)
    L[:3, 3] = [0.9, 0.0, 1.8]
    imgs = smooth_images(rng, (H + F) * 6, h, w).reshape(H + F, 6, h, w, 3)
    clip = Clip(
        images=imgs[:H], intrinsics=K, cam_to_ego=C, lidar_to_ego=L, ego_poses=np.stack(poses),
        history_points=pts[:H], history_valid=valid[:H], future_points=pts[H:], future_valid=valid[H:],
        actions=acts.astype(np.float32), meta={"start_time": 3.0 + seed},
    ).validate()
    return clip, imgs[H:]


def psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * np.log10(255.0**2 / max(mse, 1e-12))


def write_synthetic(root, clips, split="train"):
    with NuScenesWriter(str(root), VERSION) as wr:
        for i, (clip, fut) in enumerate(clips):
            wr.add_scene(scene_from_clip(clip, f"synth-{split}-{i:03d}", fut), split)
    return str(root)


def assert_same_clip(got: Clip, want: Clip, min_psnr: float):
    assert got.images.shape == want.images.shape
    for k in range(want.num_history):
        for c in range(6):
            assert psnr(got.images[k, c], want.images[k, c]) > min_psnr, (k, c)
    np.testing.assert_allclose(got.intrinsics, want.intrinsics, rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(got.cam_to_ego, want.cam_to_ego, atol=1e-6)
    np.testing.assert_allclose(got.lidar_to_ego, want.lidar_to_ego, atol=1e-6)
    np.testing.assert_allclose(got.ego_poses, want.ego_poses, atol=1e-9)
    np.testing.assert_allclose(got.actions, want.actions, atol=1e-5)
    for name in ("history", "future"):
        gp, gv = getattr(got, f"{name}_points"), getattr(got, f"{name}_valid")
        wp, wv = getattr(want, f"{name}_points"), getattr(want, f"{name}_valid")
        assert len(gp) == len(wp)
        for k in range(len(wp)):
            a, b = gp[k][gv[k]], wp[k][wv[k]]
            assert a.shape == b.shape, (name, k)
            # float32 precision: the reader rotates by a float64 quaternion matrix (entries ~1e-16 off 0 / 1).
            np.testing.assert_allclose(a, b, rtol=2e-7, atol=1e-6)


# ----------------------------------------------------------------------------- geometry helpers


def test_quaternion_roundtrip_and_nuscenes_lidar_axes():
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = nu.quaternion_to_matrix(q)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1)
        q2 = nu.matrix_to_quaternion(R)
        assert np.allclose(q2, q if q[0] >= 0 else -q, atol=1e-12)
    # A real nuScenes LIDAR_TOP calibration (w, x, y, z): a -90 deg yaw. Its x axis (right) points to ego -y,
    # its y axis (forward) to ego +x, so it is our NUSCENES_LIDAR_AXES up to the mount tilt.
    R = nu.quaternion_to_matrix([0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817])
    assert np.allclose(R, nu.NUSCENES_LIDAR_AXES, atol=0.03)
    with pytest.raises(ValueError, match="unit quaternion"):
        nu.quaternion_to_matrix([1, 1, 0, 0])


# ----------------------------------------------------------------------------- round trips


def test_roundtrip_synthetic_clips(tmp_path):
    clips = [synthetic_clip(s) for s in range(2)]
    root = write_synthetic(tmp_path, clips)
    ds = nu.NuScenesDataset(root, VERSION, "train", num_history=2, num_future=3)
    assert len(ds) == 2 and ds.scene_names == ["synth-train-000", "synth-train-001"]
    for i, (want, _) in enumerate(clips):
        got = ds[i]
        assert_same_clip(got, want, min_psnr=30.0)
        assert got.meta["scene_name"] == f"synth-train-{i:03d}" and len(got.meta["sample_tokens"]) == 5
        assert np.all(np.diff(got.meta["timestamps_us"]) == 500_000)
    batch = collate([ds[0], ds[1]])
    assert batch.images.shape == (2, 2, 6, 3, 24, 40)
    # The files are what nuScenes ships: LIDAR_TOP axes x right / y forward, 5 float32 per point.
    sd = json.load(open(os.path.join(root, VERSION, "sample_data.json")))
    lidar = next(r for r in sd if "LIDAR_TOP" in r["filename"])
    raw = np.fromfile(os.path.join(root, lidar["filename"]), "<f4").reshape(-1, 5)
    want = clips[0][0].history_points[0][clips[0][0].history_valid[0]]
    np.testing.assert_array_equal(raw[:, 0], -want[:, 1])
    np.testing.assert_array_equal(raw[:, 1], want[:, 0])
    cs = {r["token"]: r for r in json.load(open(os.path.join(root, VERSION, "calibrated_sensor.json")))}
    q = cs[lidar["calibrated_sensor_token"]]["rotation"]
    assert np.allclose(q, [np.sqrt(0.5), 0, 0, -np.sqrt(0.5)])  # -90 deg yaw, as the real car
    for t in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "log", "map", "sample_annotation"):
        assert os.path.isfile(os.path.join(root, VERSION, f"{t}.json"))


def test_sliding_windows_and_stride(tmp_path):
    # One 7-keyframe scene read as (H=2, F=3) windows: starts 0, 1, 2 (stride 1) or 0, 2 (stride 2).
    clip, fut = synthetic_clip(5, H=2, F=5)
    root = write_synthetic(tmp_path, [(clip, fut)])
    ds = nu.NuScenesDataset(root, None, "all", num_history=2, num_future=3)
    assert len(ds) == 3
    for s in range(3):
        c = ds[s]
        np.testing.assert_allclose(c.ego_poses, clip.ego_poses[s : s + 5], atol=1e-9)
        np.testing.assert_allclose(c.actions, clip.actions[s : s + 4], atol=1e-5)
        allimg = np.concatenate([clip.images, fut])
        assert psnr(c.images[1, 3], allimg[s + 1, 3]) > 30
    assert [w[1] for w in nu.NuScenesDataset(root, None, "all", 2, 3, stride=2).windows] == [0, 2]
    # F = 0 (history only) works too.
    assert nu.NuScenesDataset(root, None, "all", 3, 0)[0].num_future == 0


# ----------------------------------------------------------------------------- bad input


@pytest.fixture()
def written(tmp_path):
    return write_synthetic(tmp_path, [synthetic_clip(7)])


def test_missing_table_names_the_file(written):
    os.remove(os.path.join(written, VERSION, "ego_pose.json"))
    with pytest.raises(FileNotFoundError, match=r"ego_pose.*ego_pose\.json"):
        nu.NuScenesDataset(written, VERSION)


def test_missing_version_and_split(written):
    with pytest.raises(FileNotFoundError, match="v1.0-trainval.*found"):
        nu.NuScenesDataset(written, "v1.0-trainval")
    with pytest.raises(ValueError, match="unknown split 'mini_val'"):
        nu.NuScenesDataset(written, VERSION, "mini_val")
    with pytest.raises(FileNotFoundError, match="not a directory"):
        nu.NuScenesDataset(os.path.join(written, "nope"))


def test_sample_pointing_at_missing_file_names_file_and_token(written):
    sd = json.load(open(os.path.join(written, VERSION, "sample_data.json")))
    rec = next(r for r in sd if "CAM_BACK_LEFT" in r["filename"])
    os.remove(os.path.join(written, rec["filename"]))
    ds = nu.NuScenesDataset(written, VERSION, num_history=2, num_future=3)
    with pytest.raises(FileNotFoundError) as e:
        ds[0]
    assert rec["filename"] in str(e.value) and rec["token"] in str(e.value) and "CAM_BACK_LEFT" in str(e.value)


def test_truncated_pcd_names_the_file(written):
    sd = json.load(open(os.path.join(written, VERSION, "sample_data.json")))
    rec = [r for r in sd if r["filename"].endswith(".pcd.bin")][3]  # a future frame
    path = os.path.join(written, rec["filename"])
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) - 7)
    ds = nu.NuScenesDataset(written, VERSION, num_history=2, num_future=3)
    with pytest.raises(ValueError, match="truncated") as e:
        ds[0]
    assert rec["filename"] in str(e.value) and rec["token"] in str(e.value)
    open(path, "wb").close()  # empty file
    with pytest.raises(ValueError, match="truncated"):
        ds[0]


def test_scene_with_too_few_frames_names_the_scene(written):
    scene = json.load(open(os.path.join(written, VERSION, "scene.json")))[0]
    with pytest.raises(ValueError) as e:
        nu.NuScenesDataset(written, VERSION, num_history=2, num_future=6)
    assert scene["name"] in str(e.value) and scene["token"] in str(e.value) and "5 keyframes" in str(e.value)
    ds = nu.NuScenesDataset(written, VERSION, num_history=2, num_future=6, skip_short=True)
    assert len(ds) == 0 and ds.skipped == [scene["name"]]


def test_broken_links_and_records(written):
    vdir = os.path.join(written, VERSION)
    samples = json.load(open(os.path.join(vdir, "sample.json")))
    samples[1]["next"] = "deadbeef" * 4
    json.dump(samples, open(os.path.join(vdir, "sample.json"), "w"))
    with pytest.raises(ValueError, match="missing sample deadbeef"):
        nu.NuScenesDataset(written, VERSION)
    open(os.path.join(vdir, "sample.json"), "w").write("[{")
    with pytest.raises(ValueError, match=r"sample\.json is not valid JSON"):
        nu.NuScenesDataset(written, VERSION)


def test_corrupt_jpeg_names_the_file(written):
    sd = json.load(open(os.path.join(written, VERSION, "sample_data.json")))
    rec = next(r for r in sd if "CAM_FRONT" in r["filename"])
    open(os.path.join(written, rec["filename"]), "wb").write(b"not a jpeg")
    with pytest.raises(ValueError, match="cannot be decoded") as e:
        nu.NuScenesDataset(written, VERSION, num_history=2, num_future=3)[0]
    assert rec["token"] in str(e.value)


def test_writer_refuses_existing_version(written):
    with pytest.raises(FileExistsError, match="overwrite"):
        NuScenesWriter(written, VERSION)
    clip, fut = synthetic_clip(0)
    with pytest.raises(ValueError, match="future_images"):
        scene_from_clip(clip, "x")


# ----------------------------------------------------------------------------- resizing


def blob_image(h, w, u, v, sigma):
    """A white Gaussian blob centred at image coordinates (u, v) (pixel j covers [j, j+1))."""
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    img = 255 * np.exp(-((jj - u) ** 2 + (ii - v) ** 2) / (2 * sigma**2))
    return np.repeat(img[..., None], 3, -1).round().astype(np.uint8)


def centroid(img):
    m = img[..., 0].astype(np.float64)
    m = np.where(m > 0.1 * m.max(), m, 0)  # drop JPEG ringing far from the blob
    jj, ii = np.meshgrid(np.arange(img.shape[1]) + 0.5, np.arange(img.shape[0]) + 0.5)
    return np.array([(m * jj).sum(), (m * ii).sum()]) / m.sum()


def project(K, T_cam_to_ego, p_ego):
    p = np.linalg.inv(T_cam_to_ego.astype(np.float64)) @ np.append(p_ego, 1.0)
    uvw = K.astype(np.float64) @ p[:3]
    return uvw[:2] / uvw[2]


@pytest.mark.parametrize("size", [(24, 40), (30, 52), (200, 320)])
def test_resize_clip_scales_intrinsics_on_pixels(size):
    h, w = 96, 160
    K, C = rig(h, w)
    clip, _ = synthetic_clip(2, h=h, w=w)
    p_ego = np.array([12.0, 1.7, 0.9])  # in front of CAM_FRONT, off-centre
    u, v = project(K[0], C[0], p_ego)
    clip.images[0, 0] = blob_image(h, w, u, v, sigma=6.0)
    assert np.allclose(centroid(clip.images[0, 0]), [u, v], atol=0.05)
    small = resize_clip(clip, size)
    assert small.images.shape == (2, 6) + size + (3,)
    got = centroid(small.images[0, 0])
    want = project(small.intrinsics[0], small.cam_to_ego[0], p_ego)
    # A half-pixel convention error would be 0.375 px at 4x; stay well below it.
    assert np.allclose(got, want, atol=0.06), (got, want)
    assert small.ego_poses is clip.ego_poses and small.meta["original_image_size"] == [h, w]
    assert resize_clip(small, size) is small
    with pytest.raises(ValueError, match="positive"):
        resize_clip(clip, (0, 10))


def test_reader_resizes_jpeg_with_draft_and_keeps_projection(tmp_path):
    # Large stored images read at a small size take the JPEG draft path (DCT scaling) plus a resize.
    h, w = 360, 640
    clip, fut = synthetic_clip(3, h=h, w=w, N=50)
    p_ego = np.array([15.0, -2.0, 1.2])
    u, v = project(clip.intrinsics[0], clip.cam_to_ego[0], p_ego)
    clip.images[1, 0] = blob_image(h, w, u, v, sigma=20.0)
    root = write_synthetic(tmp_path, [(clip, fut)])
    full = nu.NuScenesDataset(root, VERSION, num_history=2, num_future=3)[0]
    small = nu.NuScenesDataset(root, VERSION, num_history=2, num_future=3, image_size=(36, 56))[0]
    np.testing.assert_allclose(small.intrinsics, scale_intrinsics(full.intrinsics, (h, w), (36, 56)), rtol=1e-6)
    got = centroid(small.images[1, 0])
    want = project(small.intrinsics[0], small.cam_to_ego[0], p_ego)
    assert np.allclose(got, want, atol=0.1), (got, want)


# ----------------------------------------------------------------------------- data-source switch


def test_parse_spec():
    assert parse_spec("synthtown") == ("synthtown", {})
    assert parse_spec("nuscenes:/data/sets/nuscenes") == ("nuscenes", {"root": "/data/sets/nuscenes", "version": None})
    assert parse_spec("nuscenes:/data/x:v1.0-mini") == ("nuscenes", {"root": "/data/x", "version": "v1.0-mini"})
    assert parse_spec("nuscenes:/data/a:b") == ("nuscenes", {"root": "/data/a:b", "version": None})
    for bad in ("", "nuscenes", "nuscenes:", "kitti:/x", "SynthTown"):
        with pytest.raises(ValueError, match="spec"):
            parse_spec(bad)


def test_dataset_from_spec_nuscenes(tmp_path):
    clip, fut = synthetic_clip(4, H=2, F=6)
    root = write_synthetic(tmp_path, [(clip, fut)])
    ds = dataset_from_spec(f"nuscenes:{root}:{VERSION}", "train", None)
    assert len(ds) == 1 and ds[0].num_future == 6
    with pytest.raises(ValueError, match="unknown split 'val'"):
        dataset_from_spec(f"nuscenes:{root}", "val", None)
    with pytest.raises(ValueError, match="num_clips"):
        dataset_from_spec("synthtown", "train", None)


# ----------------------------------------------------------------------------- real SynthTown clips

TINY_WORLD = {
    "camera": {"height": 32, "width": 56},
    "lidar": {"beams": 8, "azimuths": 64},
    "town": {"grid": 2, "moving_cars": 4},
    "num_history": 2,
    "num_future": 3,
    "clips_per_town": 2,
}


@pytest.fixture(scope="module")
def synthtown_export(tmp_path_factory):
    """`vidar-world export-nuscenes` of 3 train + 1 val tiny SynthTown scenes (16 keyframes) -> (root, WorldConfig)."""
    from vidar_world.cli import main
    from vidar_world.config_utils import from_dict
    from vidar_world.world.config import WorldConfig

    d = tmp_path_factory.mktemp("synthtown")
    cfg_path = d / "world.json"
    cfg_path.write_text(json.dumps(TINY_WORLD))
    root = d / "nuscenes"
    assert main(["export-nuscenes", "--out", str(root), "--train", "3", "--val", "1", "--test", "0", "--config", str(cfg_path), "--no-progress"]) == 0
    return str(root), from_dict(WorldConfig, TINY_WORLD)


def test_roundtrip_synthtown(synthtown_export):
    from vidar_world.data.dataset import SynthTownDataset

    root, cfg = synthtown_export
    for split, n in (("train", 3), ("val", 1)):
        ds = nu.NuScenesDataset(root, VERSION, split, cfg.num_history, cfg.num_future)
        truth = SynthTownDataset(split, n, cfg)
        per_scene = 16 - (cfg.num_history + cfg.num_future) + 1
        assert len(ds) == n * per_scene and ds.scene_names == [f"synthtown-{split}-{i:04d}" for i in range(n)]
        for i in range(n):
            got, want = ds[i * per_scene], truth[i]  # a scene's first window is the dataset's clip
            assert want.future_valid.any() and (~want.future_valid).any()  # padding really is dropped and restored
            assert_same_clip(got, want, min_psnr=32.0)
            # The logged actions come back exactly enough for true_future to replay them within the kinematic checks.
            for a in got.actions:
                g.check_action(a)
    # LiDAR rings are the beam index of each return.
    sd = json.load(open(os.path.join(root, VERSION, "sample_data.json")))
    rec = next(r for r in sd if r["filename"].endswith(".pcd.bin"))
    raw = nu.read_pcd_bin(os.path.join(root, rec["filename"]))
    assert set(np.unique(raw[:, 4])) <= set(range(8)) and len(np.unique(raw[:, 4])) > 1


def test_dataset_from_spec_both_sources(synthtown_export):
    from vidar_world.data.dataset import SynthTownDataset

    root, cfg = synthtown_export
    st = dataset_from_spec("synthtown", "val", 2, cfg)
    assert isinstance(st, SynthTownDataset) and len(st) == 2
    ns = dataset_from_spec(f"nuscenes:{root}", "train", 2, cfg)
    assert len(ns) == 2 and [ns.dataset.windows[i] for i in ns.indices] == [("synthtown-train-0000", 0), ("synthtown-train-0002", 11)]
    # image size follows the world config, so both sources feed the model alike
    big = dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, height=48, width=84))
    c = dataset_from_spec(f"nuscenes:{root}:{VERSION}", "val", None, big)[0]
    assert c.images.shape[2:4] == (48, 84)
    np.testing.assert_allclose(c.intrinsics, scale_intrinsics(st[0].intrinsics, (32, 56), (48, 84)), rtol=1e-5)


def test_imagine_env_from_nuscenes_history(synthtown_export):
    """`ViDAR-Imagine-v0` started from a clip read out of a nuScenes folder (resized to the model's size)."""
    import gymnasium as gym
    import torch

    import vidar_world  # noqa: F401  (registers the ids)
    from vidar_world.model import ViDAR, preset

    root, cfg = synthtown_export
    clip = nu.NuScenesDataset(root, VERSION, "val", num_history=2, num_future=0)[0]
    torch.manual_seed(0)
    model = ViDAR(preset("tiny"))
    size = tuple(preset("tiny").image_size)
    assert size != clip.images.shape[2:4]  # the env must resize
    env = gym.make("ViDAR-Imagine-v0", model=model, world_config=TINY_WORLD)
    obs, info = env.reset(seed=0, options={"history": clip})
    assert obs["valid"].any() and np.all(np.isfinite(obs["points"]))
    with torch.no_grad():
        batch = collate([resize_clip(clip, size)])
        batch.images = batch.images.contiguous()  # as the env does: the encoder views need contiguous images
        want = model.occupancy(model.encode_batch(batch))
        got = model.occupancy(env.unwrapped.state)
    torch.testing.assert_close(got, want)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert np.isfinite(reward) and obs["points"].shape == (8 * 64, 3)
    env.close()


def test_index_cache_is_reused_and_invalidated(tmp_path):
    root = write_synthetic(tmp_path / "ns", [synthetic_clip(8)])
    cache = str(tmp_path / "cache")
    a = nu.NuScenesDataset(root, VERSION, num_history=2, num_future=3, cache_dir=cache)
    files = os.listdir(cache)
    assert len(files) == 1 and files[0].startswith(f"nuscenes-index-{VERSION}-")
    b = nu.NuScenesDataset(root, VERSION, num_history=2, num_future=3, cache_dir=cache)
    assert b.index.keyframe_data == a.index.keyframe_data and len(os.listdir(cache)) == 1
    np.testing.assert_array_equal(a[0].future_points, b[0].future_points)
    # Editing a table makes a new cache entry (the stale one is never read).
    scene_json = os.path.join(root, VERSION, "scene.json")
    scenes = json.load(open(scene_json))
    scenes[0]["name"] = "renamed"
    json.dump(scenes, open(scene_json, "w"))
    c = nu.NuScenesDataset(root, VERSION, num_history=2, num_future=3, cache_dir=cache)
    assert c.scene_names == ["renamed"] and len(os.listdir(cache)) == 2


def test_nuscenes_devkit_reads_the_export(synthtown_export):
    """Optional: with nuscenes-devkit installed, the devkit opens the export and agrees on LiDAR and poses."""
    pytest.importorskip("nuscenes.nuscenes", reason="nuscenes-devkit not installed (optional)")
    from nuscenes.nuscenes import NuScenes
    from nuscenes.utils.data_classes import LidarPointCloud

    root, cfg = synthtown_export
    nusc = NuScenes(version=VERSION, dataroot=root, verbose=False)
    clip = nu.NuScenesDataset(root, VERSION, "train", cfg.num_history, cfg.num_future)[0]
    sample = nusc.get("sample", clip.meta["sample_tokens"][0])
    assert set(sample["data"]) == set(CAMERA_NAMES) | {"LIDAR_TOP"}
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pc = LidarPointCloud.from_file(nusc.get_sample_data_path(sd["token"]))
    ego_devkit = pc.points[:3].T @ nu.quaternion_to_matrix(cs["rotation"]).T + cs["translation"]
    L = clip.lidar_to_ego.astype(np.float64)
    ours = clip.history_points[0][clip.history_valid[0]] @ L[:3, :3].T + L[:3, 3]
    np.testing.assert_allclose(ego_devkit, ours, atol=1e-5)
    ep = nusc.get("ego_pose", sd["ego_pose_token"])
    np.testing.assert_allclose(nu.pose_matrix(ep["translation"], ep["rotation"]), clip.ego_poses[0], atol=1e-9)


# ----------------------------------------------------------------------------- real-world table variants and errors


def _edit_table(root, name, fn, version=VERSION):
    path = os.path.join(root, version, f"{name}.json")
    records = json.load(open(path))
    fn(records)
    json.dump(records, open(path, "w"))
    return records


def _camera_calibration(root, channel="CAM_FRONT_LEFT", version=VERSION):
    sensors = {r["token"]: r["channel"] for r in json.load(open(os.path.join(root, version, "sensor.json")))}
    cs = json.load(open(os.path.join(root, version, "calibrated_sensor.json")))
    return next(r for r in cs if sensors[r["sensor_token"]] == channel)


def test_rotation_stored_as_3x3_matrix_is_accepted(written):
    want = nu.NuScenesDataset(written, VERSION, num_history=2, num_future=3)[0]
    tok = _camera_calibration(written)["token"]

    def to_matrix(records):
        for r in records:
            if r["token"] == tok:
                r["rotation"] = nu.quaternion_to_matrix(r["rotation"]).tolist()  # row-major nested lists

    _edit_table(written, "calibrated_sensor", to_matrix)
    got = nu.NuScenesDataset(written, VERSION, num_history=2, num_future=3)[0]
    np.testing.assert_allclose(got.cam_to_ego, want.cam_to_ego, atol=1e-6)
    # a 3x3 that is not a rotation (scaled) fails, naming the file, the token and the key
    _edit_table(written, "calibrated_sensor",
                lambda rs: [r.update(rotation=(1.1 * np.asarray(r["rotation"])).tolist()) for r in rs if r["token"] == tok])
    with pytest.raises(ValueError, match=r"calibrated_sensor\.json: record " + tok + r".*key 'rotation'.*not a rotation"):
        nu.NuScenesDataset(written, VERSION)
    with pytest.raises(ValueError, match="quaternion .* or a 3x3"):
        nu.rotation_matrix([[1, 0], [0, 1]], "here")


@pytest.mark.parametrize("table, key", [("sample_data", "filename"), ("sample_data", "ego_pose_token"),
                                        ("ego_pose", "rotation"), ("calibrated_sensor", "camera_intrinsic"),
                                        ("sample", "next"), ("scene", "first_sample_token")])
def test_record_missing_a_key_names_file_token_and_key(written, table, key):
    cam = _camera_calibration(written)["token"]
    sd = json.load(open(os.path.join(written, VERSION, "sample_data.json")))
    pose = next(r["ego_pose_token"] for r in sd if r["filename"].endswith(".jpg"))
    pick = {"sample_data": lambda r: r["filename"].endswith(".pcd.bin"), "ego_pose": lambda r: r["token"] == pose,
            "calibrated_sensor": lambda r: r["token"] == cam, "sample": lambda r: True, "scene": lambda r: True}[table]
    victim = []

    def drop(records):
        r = next(r for r in records if pick(r))
        victim.append(r["token"])
        del r[key]

    _edit_table(written, table, drop)
    with pytest.raises(ValueError) as e:
        nu.NuScenesDataset(written, VERSION, num_history=2, num_future=3)[0]
    msg = str(e.value)
    assert f"{table}.json" in msg and victim[0] in msg and repr(key) in msg, msg


def test_malformed_splits_json_names_the_path(written):
    path = os.path.join(written, VERSION, "splits.json")
    open(path, "w").write('{"train": ["synth-train-000"')
    with pytest.raises(ValueError, match=r"splits\.json is not valid JSON") as e:
        nu.NuScenesDataset(written, VERSION, "train")
    assert path in str(e.value)
    json.dump({"train": "synth-train-000"}, open(path, "w"))
    with pytest.raises(ValueError, match=r"splits\.json: expected \{split name: \[scene names\]\}") as e:
        nu.NuScenesDataset(written, VERSION, "train")
    assert path in str(e.value)


def test_split_lists_say_where_they_came_from(tmp_path):
    # A version that merely ends in "mini" gets no official lists: the error says why.
    clip, fut = synthetic_clip(9)
    with NuScenesWriter(str(tmp_path / "a"), "v1.0-custom-mini") as wr:
        wr.add_scene(scene_from_clip(clip, "scene-9001", fut), "train")
    os.remove(tmp_path / "a" / "v1.0-custom-mini" / "splits.json")
    with pytest.raises(ValueError, match=r"unknown split 'val'.*no .*splits\.json; only v1\.0-mini"):
        nu.NuScenesDataset(str(tmp_path / "a"), "v1.0-custom-mini", "val", 2, 3)
    assert len(nu.NuScenesDataset(str(tmp_path / "a"), "v1.0-custom-mini", "all", 2, 3)) == 1
    # A folder named v1.0-mini gets nuScenes' official mini lists; when they name none of its scenes, it says so.
    with NuScenesWriter(str(tmp_path / "b"), "v1.0-mini") as wr:
        wr.add_scene(scene_from_clip(clip, "scene-9001", fut), "train")
        wr.add_scene(scene_from_clip(synthetic_clip(10)[0], "scene-0103", synthetic_clip(10)[1]), "val")
    os.remove(tmp_path / "b" / "v1.0-mini" / "splits.json")
    with pytest.raises(ValueError, match=r"split 'train' names no scene.*official v1\.0-mini split.*splits\.json"):
        nu.NuScenesDataset(str(tmp_path / "b"), "v1.0-mini", "train", 2, 3)
    for split in ("val", "mini_val"):  # the reader's names for the official mini_val
        assert nu.NuScenesDataset(str(tmp_path / "b"), "v1.0-mini", split, 2, 3).scene_names == ["scene-0103"]
    assert nu.default_eval_split(str(tmp_path / "b"), "v1.0-mini") == "val"  # v1.0-mini has no test split
    assert nu.default_eval_split(str(tmp_path / "a"), "v1.0-custom-mini") == "all"


# ----------------------------------------------------------------------------- index cache: data, not code


class _Payload:
    """Unpickling this creates `marker`: what a planted pickle cache would do to the old reader."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_index_cache_is_json_and_a_planted_or_truncated_file_is_rebuilt(tmp_path, monkeypatch):
    import pickle

    root = write_synthetic(tmp_path / "ns", [synthetic_clip(8)])
    cache = tmp_path / "cache"
    a = nu.NuScenesDataset(root, VERSION, num_history=2, num_future=3, cache_dir=str(cache))
    (path,) = cache.iterdir()
    assert path.name.startswith(f"nuscenes-index-{VERSION}-") and path.suffix == ".json"
    assert json.loads(path.read_text())["format"] == nu.INDEX_CACHE_FORMAT  # plain data

    marker = tmp_path / "pwned"
    for damage in ("pickle", "truncated", "other tables", "wrong shape"):
        good = path.read_bytes()
        if damage == "pickle":
            path.write_bytes(pickle.dumps(_Payload(str(marker))))
        elif damage == "truncated":
            path.write_bytes(good[: len(good) // 2])
        elif damage == "other tables":
            d = json.loads(good)
            d["stamp"][0] = "/elsewhere"
            path.write_text(json.dumps(d))
        else:
            d = json.loads(good)
            next(iter(d["calibrations"].values()))["sensor_to_ego"] = [[1.0]]
            path.write_text(json.dumps(d))
        with pytest.warns(RuntimeWarning, match=r"index cache .* is unreadable.*rebuilding"):
            b = nu.NuScenesDataset(root, VERSION, num_history=2, num_future=3, cache_dir=str(cache))
        assert not marker.exists(), damage
        assert b.index.keyframe_data == a.index.keyframe_data and b.index.calibrations == a.index.calibrations
        assert path.read_bytes() == good, damage  # rewritten whole
    # An old pickle cache beside it is never opened, and the good JSON one is what is read (no rebuild).
    (cache / path.name.replace(".json", ".pkl")).write_bytes(pickle.dumps(_Payload(str(marker))))
    monkeypatch.setattr(nu.NuScenesIndex, "__init__", lambda *a, **k: pytest.fail("rebuilt instead of read from the cache"))
    c = nu.NuScenesDataset(root, VERSION, num_history=2, num_future=3, cache_dir=str(cache))
    assert not marker.exists() and c.index.keyframe_data == a.index.keyframe_data
    np.testing.assert_array_equal(c[0].history_points, a[0].history_points)


# ----------------------------------------------------------------------------- evaluate's split


def test_evaluate_split_defaults_per_version(synthtown_export, tmp_path):
    from vidar_world.evaluate import eval_split

    root, _ = synthtown_export  # train + val scenes, no test
    assert eval_split("synthtown", None) == "test" and eval_split("synthtown", "val") == "val"
    with pytest.raises(ValueError, match="--split 'all'"):
        eval_split("synthtown", "all")
    assert eval_split(f"nuscenes:{root}", None) == "val"  # no test scene: val
    assert eval_split(f"nuscenes:{root}:{VERSION}", "train") == "train"
    with_test = write_synthetic(tmp_path / "t", [synthetic_clip(11)], split="test")
    assert eval_split(f"nuscenes:{with_test}", None) == "test"


def test_evaluate_runs_on_a_folder_without_test_split(synthtown_export, tmp_path):
    """`vidar-world evaluate --data nuscenes:<root>` on a folder with only train / val (as v1.0-mini) scores val;
    `--split` picks another, and an unknown one fails naming the folder's splits."""
    import torch

    from vidar_world.checkpoints import save_checkpoint
    from vidar_world.cli import main
    from vidar_world.model import ViDAR, preset

    root, _ = synthtown_export
    torch.manual_seed(0)
    ck = save_checkpoint(tmp_path / "m.pt", model=ViDAR(preset("tiny")).eval(), model_config=preset("tiny"))
    common = ["evaluate", "--checkpoint", str(ck), "--data", f"nuscenes:{root}:{VERSION}", "--num-clips", "1",
              "--histories", "2", "--simulator-clips", "0", "--counterfactual-clips", "0"]
    assert main(common + ["--out", str(tmp_path / "val")]) == 0
    res = json.loads((tmp_path / "val" / "results.json").read_text())
    assert res["split"] == "val" and np.isfinite(res["tables"]["1 s"]["ViDAR (ours)"]["cd"]).all()
    assert f"nuscenes:{root}:{VERSION}, split val." in (tmp_path / "val" / "table.md").read_text()
    assert main(common + ["--split", "train", "--out", str(tmp_path / "train")]) == 0
    assert json.loads((tmp_path / "train" / "results.json").read_text())["split"] == "train"
    assert main(common + ["--split", "test", "--out", str(tmp_path / "test")]) == 2  # the folder has no test split

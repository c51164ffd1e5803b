"""Clips/s read from a nuScenes-layout folder (JPEG decode + .pcd.bin + tables), as a table.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_nuscenes.py [--clips 8] [--synthtown 2]

Cases:
- nuScenes-sized: a synthetic scene with 1600x900 JPEGs (smooth images with
  sensor noise, about nuScenes' file sizes) and 34,720-point sweeps (nuScenes'
  mean), read at full size, at 64x112 through the JPEG draft path
  (`image_size=`), and at full size followed by `resize_clip` (what you would
  do without the draft path).
- synthtown-mini: `vidar-world export-nuscenes` output at the world's default
  64x112 (skipped with `--synthtown 0`).

Best of 3 passes per case. One process, single-threaded, no DataLoader workers: multiply by workers for a
loader's throughput when the disk keeps up. A last line times building the
table index on trainval-shaped tables (`--index-scenes`), with and without the cache.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

from vidar_world import geometry as g
from vidar_world.clip import Clip
from vidar_world.data.nuscenes import NuScenesDataset
from vidar_world.data.nuscenes_writer import NuScenesWriter, scene_from_clip
from vidar_world.data.resize import resize_clip

NU_H, NU_W, NU_POINTS = 900, 1600, 34720


def ring_rig(h: int, w: int, fov: float = 70.0):
    """Intrinsics [6, 3, 3] and cam_to_ego [6, 4, 4] of a nuScenes-like 6-camera ring."""
    f = 0.5 * w / np.tan(np.deg2rad(fov) / 2)
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    Ts = []
    for yaw in np.deg2rad([0.0, 55.0, -55.0, 180.0, 110.0, -110.0]):
        T = np.eye(4)
        T[:3, :3] = np.stack([[np.sin(yaw), -np.cos(yaw), 0], [0, 0, -1], [np.cos(yaw), np.sin(yaw), 0]], axis=1)
        T[:3, 3] = [1.0 * np.cos(yaw) + 0.5, 0.4 * np.sin(yaw), 1.6]
        Ts.append(T)
    return np.repeat(K[None], 6, 0).astype(np.float32), np.stack(Ts).astype(np.float32)


def nuscenes_sized_scene(frames: int, seed: int = 0) -> tuple[Clip, np.ndarray]:
    rng = np.random.default_rng(seed)
    K, C = ring_rig(NU_H, NU_W)
    small = rng.uniform(30, 220, (frames * 6, 9, 16, 3))
    yy, xx = np.linspace(0, 8, NU_H), np.linspace(0, 15, NU_W)
    imgs = np.empty((frames * 6, NU_H, NU_W, 3), np.uint8)
    for i, s in enumerate(small):  # bilinear upsampling of a coarse colour field + per-pixel noise
        y0, x0 = np.floor(yy).astype(int).clip(0, 7), np.floor(xx).astype(int).clip(0, 14)
        fy, fx = (yy - y0)[:, None, None], (xx - x0)[None, :, None]
        img = (s[y0][:, x0] * (1 - fy) * (1 - fx) + s[y0 + 1][:, x0] * fy * (1 - fx)
               + s[y0][:, x0 + 1] * (1 - fy) * fx + s[y0 + 1][:, x0 + 1] * fy * fx)
        imgs[i] = np.clip(img + rng.normal(0, 3, img.shape), 0, 255)
    imgs = imgs.reshape(frames, 6, NU_H, NU_W, 3)
    poses = [np.eye(4)]
    for _ in range(frames - 1):
        poses.append(g.apply_action(poses[-1], [4.0, 0.0, 0.02]))
    pts = rng.normal(0, 15, (frames, NU_POINTS, 3)).astype(np.float32)
    L = np.eye(4, dtype=np.float32)
    L[:3, 3] = [0.94, 0.0, 1.84]
    H = 2
    clip = Clip(images=imgs[:H], intrinsics=K, cam_to_ego=C, lidar_to_ego=L, ego_poses=np.stack(poses),
                history_points=pts[:H], history_valid=np.ones(pts[:H].shape[:2], bool), future_points=pts[H:],
                future_valid=np.ones(pts[H:].shape[:2], bool), actions=g.actions_from_poses(np.stack(poses)).astype(np.float32))
    return clip, imgs[H:]


def trainval_like_tables(vdir: str, scenes: int, samples: int = 40, records_per_sample: int = 78) -> int:
    """Tables only (no files) shaped like nuScenes: 40 keyframes a scene and ~78 sample_data records per
    keyframe (6 cameras at 12 Hz, LiDAR at 20 Hz, 5 radars at 13 Hz); 850 scenes = v1.0-trainval's 2.6 M."""
    from vidar_world.clip import CAMERA_NAMES
    from vidar_world.data.nuscenes_writer import token

    channels = list(CAMERA_NAMES) + ["LIDAR_TOP"] + [f"RADAR_{i}" for i in range(5)]
    sensor = [{"token": token("s", c), "channel": c, "modality": "camera" if c.startswith("CAM") else c.split("_")[0].lower()} for c in channels]
    cal = [{"token": token("cs", c), "sensor_token": token("s", c), "translation": [1.0, 0.0, 1.5], "rotation": [1.0, 0, 0, 0],
            "camera_intrinsic": [[1266.0, 0, 816.0], [0, 1266.0, 491.0], [0, 0, 1]] if c.startswith("CAM") else []} for c in channels]
    scene, sample, sd, ego = [], [], [], []
    pose = {"translation": [100.0, 200.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
    for s in range(scenes):
        toks = [token("smp", s, k) for k in range(samples)]
        scene.append({"token": token("sc", s), "name": f"scene-{s:04d}", "log_token": "", "nbr_samples": samples,
                      "first_sample_token": toks[0], "last_sample_token": toks[-1], "description": ""})
        for k, t in enumerate(toks):
            sample.append({"token": t, "timestamp": 10**15 + k * 500_000, "scene_token": token("sc", s),
                           "prev": toks[k - 1] if k else "", "next": toks[k + 1] if k + 1 < samples else ""})
            for r in range(records_per_sample):
                c = channels[r % len(channels)]
                et = token("ep", s, k, r)
                ego.append({"token": et, "timestamp": 10**15 + k * 500_000 + r, **pose})
                sd.append({"token": token("sd", s, k, r), "sample_token": t, "ego_pose_token": et, "calibrated_sensor_token": token("cs", c),
                           "timestamp": 10**15 + k * 500_000 + r, "fileformat": "jpg", "is_key_frame": r < len(channels),
                           "height": 900, "width": 1600, "filename": f"samples/{c}/{s}_{k}_{r}.jpg", "prev": "", "next": ""})
    os.makedirs(vdir, exist_ok=True)
    for name, recs in (("scene", scene), ("sample", sample), ("sample_data", sd), ("ego_pose", ego), ("calibrated_sensor", cal), ("sensor", sensor)):
        with open(os.path.join(vdir, f"{name}.json"), "w") as f:
            json.dump(recs, f)
    return len(sd)


def time_reads(ds, n: int, post=None, repeat: int = 3) -> float:
    """Best clips/s of `repeat` passes over `n` reads (the best pass is the least disturbed by other jobs)."""
    ds[0]  # warm the page cache and the import paths
    best = 0.0
    for _ in range(repeat):
        t = time.perf_counter()
        for i in range(n):
            c = ds[i % len(ds)]
            if post is not None:
                post(c)
        best = max(best, n / (time.perf_counter() - t))
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clips", type=int, default=8, help="clips read per case")
    ap.add_argument("--synthtown", type=int, default=2, help="SynthTown scenes to export (0 = skip that case)")
    ap.add_argument("--index-scenes", type=int, default=85, help="scenes of the table-index case (850 = v1.0-trainval; 0 = skip)")
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        H, F = 2, 6
        root = os.path.join(tmp, "nusized")
        clip, fut = nuscenes_sized_scene(H + F + 2)
        with NuScenesWriter(root, "v1.0-bench", jpeg_quality=90) as wr:
            wr.add_scene(scene_from_clip(clip, "bench-0000", fut), "all")
        jpg = os.path.join(root, "samples", "CAM_FRONT")
        kb = np.mean([os.path.getsize(os.path.join(jpg, f)) for f in os.listdir(jpg)]) / 1024
        t = time.perf_counter()
        full = NuScenesDataset(root, "v1.0-bench", "all", H, F)
        t_index = time.perf_counter() - t
        small = NuScenesDataset(root, "v1.0-bench", "all", H, F, image_size=(64, 112))
        desc = f"1600x900 JPEG ({kb:.0f} KB), {NU_POINTS} pts"
        rows.append(("nuScenes-sized", desc, "1600x900", time_reads(full, args.clips)))
        rows.append(("nuScenes-sized", desc, "64x112 (draft)", time_reads(small, args.clips)))
        rows.append(("nuScenes-sized", desc, "64x112 (full + resize_clip)", time_reads(full, args.clips, lambda c: resize_clip(c, (64, 112)))))
        if args.synthtown:
            from vidar_world.data.nuscenes_writer import export_synthtown

            sroot = os.path.join(tmp, "synthtown")
            export_synthtown(sroot, {"train": args.synthtown}, progress=False)
            ds = NuScenesDataset(sroot, None, "train", H, F)
            n_pts = int(ds[0].future_valid.sum(1).mean())
            rows.append(("synthtown-mini", f"64x112 JPEG, ~{n_pts} pts", "64x112", time_reads(ds, args.clips)))
        if args.index_scenes:
            from vidar_world.data.nuscenes import NuScenesIndex

            vdir = os.path.join(tmp, "tables", "v1.0-trainval")
            n_sd = trainval_like_tables(vdir, args.index_scenes)
            mb = sum(os.path.getsize(os.path.join(vdir, f)) for f in os.listdir(vdir)) / 2**20
            t = time.perf_counter()
            NuScenesIndex.load(os.path.dirname(vdir), "v1.0-trainval", os.path.join(tmp, "cache"))
            t_build = time.perf_counter() - t
            t = time.perf_counter()
            NuScenesIndex.load(os.path.dirname(vdir), "v1.0-trainval", os.path.join(tmp, "cache"))
            t_cached = time.perf_counter() - t
            index_row = (args.index_scenes, n_sd, mb, t_build, t_cached)
    print(f"\nnuScenes-layout read speed: H={H} history frames x 6 cameras + {H + F} LiDAR sweeps per clip, "
          f"one process, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')} (table index of one scene: {t_index * 1e3:.1f} ms)\n")
    print("| folder | stored | read as | clips/s | ms/clip |")
    print("|---|---|---|---:|---:|")
    for name, desc, size, cps in rows:
        print(f"| {name} | {desc} | {size} | {cps:.1f} | {1e3 / cps:.0f} |")
    if args.index_scenes:
        n, n_sd, mb, tb, tc = index_row
        print(f"\nTable index: {n} scenes x 40 keyframes, {n_sd:,} sample_data records ({mb:.0f} MB of JSON): "
              f"parse + index {tb:.1f} s, from the index cache {tc:.2f} s "
              f"(v1.0-trainval is 850 scenes, ~2.6 M records: scale the first number by about {850 / n:.0f}).")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Write scenes in the nuScenes folder layout; `vidar-world export-nuscenes` exports SynthTown clips.

Each scene becomes one nuScenes `scene` whose keyframes (`sample`s, 0.5 s
apart) each carry six camera JPEGs and one LIDAR_TOP `.pcd.bin`, with the
tables `vidar_world.data.nuscenes` reads (and the empty annotation tables, one
log per scene and a map record, so nuscenes-devkit's `NuScenes(...)` loads the
folder too). Tokens are md5 hashes of names, so the same input gives the same
bytes. `<version>/splits.json` lists the scene names of each split.

Conversions (the inverse of the reader's): LiDAR points go from our LiDAR
frame (x forward, y left, z up) to nuScenes' LIDAR_TOP axes (x right,
y forward, z up) by an exact axis swap, intrinsics lose the reader's 0.5 px
pixel-centre shift, and the LIDAR_TOP calibration gets
`R(lidar_to_ego) @ NUSCENES_LIDAR_AXES`, a -90 deg yaw as on the real car.
Only valid points are written (a sweep holds returns only); column 4 (ring)
is the beam index when the rig is known, column 3 (intensity) is 0.

All sensors of a keyframe get the keyframe's timestamp and ego pose (SynthTown
renders cameras and LiDAR at one instant), so the reader's per-camera ego-pose
chain is the identity on an export, and a clip's `cam_to_ego` (already relative
to the LiDAR's time when it came from real nuScenes) is written as the camera
calibration: the devkit projects such a file as the clip did. Returns within
the reader's near-return box (|x|, |y| < 1 m of the sensor) are written but
read back as invalid; SynthTown's LiDAR has none (its nearest ground hit is ~3 m).
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass

import numpy as np
from PIL import Image

from vidar_world.clip import CAMERA_NAMES, NUM_CAMERAS, Clip
from vidar_world.data.nuscenes import LIDAR_CHANNEL, NUSCENES_LIDAR_AXES, PIXEL_CENTER_SHIFT, matrix_to_quaternion
from vidar_world.data.sources import VERSION_RE
from vidar_world.geometry import KEYFRAME_DT

DEFAULT_VERSION = "v1.0-synthtown-mini"
BASE_TIMESTAMP_US = 1_600_000_000_000_000  # 2020-09-13: nuScenes-like Unix microseconds
DEFAULT_FRAMES = 16  # keyframes per exported scene (8 s): room for 6 history + 6 future frames, as evaluate's longest
EMPTY_TABLES = ("category", "attribute", "visibility", "instance", "sample_annotation")
TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "log", "map")  # with records


def version_files() -> list[str]:
    """The files the writer puts in `<root>/<version>/`: all `--overwrite` ever removes there."""
    return [f"{n}.json" for n in TABLES + EMPTY_TABLES] + ["splits.json"]


def check_version(version) -> str:
    """A version folder name like `v1.0-mini` (`sources.VERSION_RE`), else ValueError.

    One plain folder name: no path separator, no `.` / `..`, not empty, so that
    `<root>/<version>` is always a child of the root (and `nuscenes:/root:<version>` can name it).
    """
    ok = isinstance(version, str) and VERSION_RE.fullmatch(version) is not None and \
        "/" not in version and (os.altsep is None or os.altsep not in version) and ".." not in version
    if not ok:
        raise ValueError(f"--version must be one folder name like 'v1.0-mini' or {DEFAULT_VERSION!r} "
                         f"(v<major>.<minor>-<name>; letters, digits, '_', '-', '.'; no path), got {version!r}")
    return version


def token(*parts) -> str:
    """Deterministic 32-hex nuScenes-style token from names."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


@dataclass
class SceneFrames:
    """One scene to write: T keyframes with all six cameras and a LiDAR sweep each.

    images `[T, 6, h, w, 3]` uint8; points: T arrays `[N_k, 3]` float32 of
    returns in our LiDAR frame; rings: optional T arrays `[N_k]` (beam index);
    ego_poses `[T, 4, 4]` world-from-ego; intrinsics `[6, 3, 3]`, cam_to_ego
    `[6, 4, 4]`, lidar_to_ego `[4, 4]`; timestamps_us `[T]` int.
    """

    name: str
    images: np.ndarray
    points: list
    ego_poses: np.ndarray
    intrinsics: np.ndarray
    cam_to_ego: np.ndarray
    lidar_to_ego: np.ndarray
    timestamps_us: np.ndarray
    rings: list | None = None
    description: str = ""
    location: str = "synthtown"

    def __post_init__(self):
        T = len(self.ego_poses)
        if self.images.ndim != 5 or self.images.shape[:2] != (T, NUM_CAMERAS) or self.images.dtype != np.uint8:
            raise ValueError(f"SceneFrames {self.name}: images must be [T={T}, 6, h, w, 3] uint8, got {self.images.shape} {self.images.dtype}")
        if len(self.points) != T or len(self.timestamps_us) != T:
            raise ValueError(f"SceneFrames {self.name}: {T} poses but {len(self.points)} sweeps and {len(self.timestamps_us)} timestamps")
        if T < 1:
            raise ValueError(f"SceneFrames {self.name}: no frames")
        if np.any(np.diff(np.asarray(self.timestamps_us)) <= 0):
            raise ValueError(f"SceneFrames {self.name}: timestamps must increase")


def scene_from_clip(clip: Clip, name: str, future_images: np.ndarray | None = None, start_time: float | None = None,
                    rings: list | None = None) -> SceneFrames:
    """A clip's H + F frames as a scene. Future frames need camera images: pass `future_images [F, 6, h, w, 3]`.

    Timestamps: `start_time` (seconds; default `clip.meta["start_time"]` or 0) + k * 0.5 s.
    """
    H, F = clip.num_history, clip.num_future
    if F:
        if future_images is None or future_images.shape != (F,) + clip.images.shape[1:]:
            got = None if future_images is None else future_images.shape
            raise ValueError(f"scene_from_clip({name}): need future_images of shape {(F,) + clip.images.shape[1:]}, got {got}")
        images = np.concatenate([clip.images, future_images])
    else:
        images = clip.images
    pts = [clip.history_points[k][clip.history_valid[k]] for k in range(H)]
    pts += [clip.future_points[k][clip.future_valid[k]] for k in range(F)]
    t0 = float(clip.meta.get("start_time", 0.0) if start_time is None else start_time)
    ts = BASE_TIMESTAMP_US + np.round((t0 + KEYFRAME_DT * np.arange(H + F)) * 1e6).astype(np.int64)
    return SceneFrames(
        name=name, images=images, points=pts, ego_poses=clip.ego_poses, intrinsics=clip.intrinsics,
        cam_to_ego=clip.cam_to_ego, lidar_to_ego=clip.lidar_to_ego, timestamps_us=ts, rings=rings,
        description=json.dumps({k: v for k, v in clip.meta.items() if isinstance(v, (int, float, str))}, sort_keys=True),
    )


def _points_to_nuscenes(points: np.ndarray) -> np.ndarray:
    """Our LiDAR axes (x fwd, y left, z up) -> nuScenes LIDAR_TOP axes (x right, y fwd, z up), exactly."""
    p = np.asarray(points, np.float32)
    return np.stack([-p[:, 1], p[:, 0], p[:, 2]], axis=1)


def _transform_record(T: np.ndarray) -> dict:
    T = np.asarray(T, np.float64)
    return {"translation": [float(v) for v in T[:3, 3]], "rotation": [float(v) for v in matrix_to_quaternion(T[:3, :3])]}


class NuScenesWriter:
    """Accumulates scenes under `root`; `close()` writes the tables. Use as a context manager.

    `version` must be a plain version folder name (`check_version`). Refuses to
    write into an existing `<root>/<version>` unless `overwrite=True`; then the
    writer's own tables there (`version_files()`) are replaced, each atomically
    by `close()`, and nothing else is removed:
    other files in that folder, other versions, `maps/` and the `samples/` of
    other scenes are left in place (files under `samples/` of scenes with the
    same names and timestamps are overwritten).
    """

    def __init__(self, root: str, version: str = DEFAULT_VERSION, jpeg_quality: int = 95, overwrite: bool = False):
        if not 1 <= int(jpeg_quality) <= 100:
            raise ValueError(f"NuScenesWriter: jpeg_quality must be in [1, 100], got {jpeg_quality}")
        check_version(version)
        self.root, self.version, self.quality = os.path.abspath(root), version, int(jpeg_quality)
        self.vdir = os.path.join(self.root, version)
        if os.path.lexists(self.vdir):
            if not os.path.isdir(self.vdir) or os.path.islink(self.vdir):
                raise FileExistsError(f"NuScenesWriter: {self.vdir} exists and is not a folder (or is a link); "
                                      "move it away or pick another --version")
            if not overwrite:
                raise FileExistsError(f"NuScenesWriter: {self.vdir} already exists; pass overwrite=True (--overwrite) to replace it")
            # nothing is removed: close() replaces each of version_files() atomically, so until then the old
            # version stays readable, and files there that are not the writer's are never touched
        self.tables: dict[str, list] = {n: [] for n in TABLES}
        self.splits: dict[str, list[str]] = {}
        self._calibs: set[str] = set()
        for ch in CAMERA_NAMES + (LIDAR_CHANNEL,):
            self.tables["sensor"].append({"token": token("sensor", ch), "channel": ch, "modality": "lidar" if ch == LIDAR_CHANNEL else "camera"})
        self._closed = False

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *_):
        if exc_type is None:
            self.close()

    def _calibration(self, channel: str, T: np.ndarray, K: np.ndarray | None) -> str:
        rec = _transform_record(T)
        rec["camera_intrinsic"] = [] if K is None else np.asarray(K, np.float64).tolist()
        tok = token("calibrated_sensor", channel, json.dumps(rec, sort_keys=True))
        if tok not in self._calibs:
            self._calibs.add(tok)
            self.tables["calibrated_sensor"].append({"token": tok, "sensor_token": token("sensor", channel), **rec})
        return tok

    def add_scene(self, scene: SceneFrames, split: str | None = None) -> str:
        """Write a scene's files and records; returns the scene token."""
        if self._closed:
            raise RuntimeError("NuScenesWriter: already closed")
        if any(s["name"] == scene.name for s in self.tables["scene"]):
            raise ValueError(f"NuScenesWriter: duplicate scene name {scene.name!r}")
        T = len(scene.ego_poses)
        scene_tok, log_tok = token("scene", scene.name), token("log", scene.name)
        L = np.asarray(scene.lidar_to_ego, np.float64).copy()
        L[:3, :3] = L[:3, :3] @ NUSCENES_LIDAR_AXES  # nuScenes sensor axes -> our LiDAR axes -> ego
        K = np.asarray(scene.intrinsics, np.float64).copy()
        K[:, :2, 2] -= PIXEL_CENTER_SHIFT * K[:, 2:3, 2]  # our pixel centres at j + 0.5 -> nuScenes' at j
        cal = {ch: self._calibration(ch, scene.cam_to_ego[c], K[c]) for c, ch in enumerate(CAMERA_NAMES)}
        cal[LIDAR_CHANNEL] = self._calibration(LIDAR_CHANNEL, L, None)
        sample_toks = [token("sample", scene.name, k) for k in range(T)]
        h, w = scene.images.shape[2:4]
        prev_sd = {ch: "" for ch in cal}
        for k in range(T):
            ts = int(scene.timestamps_us[k])
            self.tables["sample"].append({
                "token": sample_toks[k], "timestamp": ts, "scene_token": scene_tok,
                "prev": sample_toks[k - 1] if k else "", "next": sample_toks[k + 1] if k + 1 < T else "",
            })
            for c, ch in enumerate(CAMERA_NAMES + (LIDAR_CHANNEL,)):
                sd_tok, pose_tok = token("sample_data", scene.name, k, ch), token("ego_pose", scene.name, k, ch)
                self.tables["ego_pose"].append({"token": pose_tok, "timestamp": ts, **_transform_record(scene.ego_poses[k])})
                if ch == LIDAR_CHANNEL:
                    rel = f"samples/{ch}/{scene.name}__{ch}__{ts}.pcd.bin"
                    pts = scene.points[k]
                    data = np.zeros((len(pts), 5), np.float32)
                    data[:, :3] = _points_to_nuscenes(pts)
                    if scene.rings is not None:
                        data[:, 4] = scene.rings[k]
                    os.makedirs(os.path.join(self.root, "samples", ch), exist_ok=True)
                    data.astype("<f4").tofile(os.path.join(self.root, rel))
                    fmt, size = "pcd", (0, 0)
                else:
                    rel = f"samples/{ch}/{scene.name}__{ch}__{ts}.jpg"
                    os.makedirs(os.path.join(self.root, "samples", ch), exist_ok=True)
                    # 4:4:4 chroma: the images are small, and 4:2:0 smears colour edges across pixels.
                    Image.fromarray(scene.images[k, c]).save(os.path.join(self.root, rel), quality=self.quality, subsampling=0)
                    fmt, size = "jpg", (h, w)
                next_tok = token("sample_data", scene.name, k + 1, ch) if k + 1 < T else ""
                self.tables["sample_data"].append({
                    "token": sd_tok, "sample_token": sample_toks[k], "ego_pose_token": pose_tok,
                    "calibrated_sensor_token": cal[ch], "timestamp": ts, "fileformat": fmt, "is_key_frame": True,
                    "height": int(size[0]), "width": int(size[1]), "filename": rel, "prev": prev_sd[ch], "next": next_tok,
                })
                prev_sd[ch] = sd_tok
        self.tables["scene"].append({
            "token": scene_tok, "log_token": log_tok, "nbr_samples": T, "first_sample_token": sample_toks[0],
            "last_sample_token": sample_toks[-1], "name": scene.name, "description": scene.description,
        })
        self.tables["log"].append({
            "token": log_tok, "logfile": scene.name, "vehicle": "synthtown-ego",
            "date_captured": time.strftime("%Y-%m-%d", time.gmtime(int(scene.timestamps_us[0]) / 1e6)), "location": scene.location,
        })
        if split is not None:
            self.splits.setdefault(split, []).append(scene.name)
        return scene_tok

    def close(self) -> str:
        """Write the tables (each atomically) and `splits.json`; returns the version folder."""
        if self._closed:
            return self.vdir
        os.makedirs(self.vdir, exist_ok=True)
        os.makedirs(os.path.join(self.root, "maps"), exist_ok=True)
        map_file = "maps/synthtown-blank.png"
        if not os.path.exists(os.path.join(self.root, map_file)):
            Image.new("L", (1, 1)).save(os.path.join(self.root, map_file))
        self.tables["map"] = [{
            "token": token("map", self.version), "log_tokens": [r["token"] for r in self.tables["log"]],
            "category": "semantic_prior", "filename": map_file,
        }]
        out = {f"{n}.json": r for n, r in dict(self.tables, **{n: [] for n in EMPTY_TABLES}).items()}
        out["splits.json"] = self.splits
        assert sorted(out) == sorted(version_files())
        for name, records in out.items():
            path = os.path.join(self.vdir, name)
            with open(path + ".tmp", "w") as f:
                json.dump(records, f, indent=1)
            os.replace(path + ".tmp", path)
        self._closed = True
        return self.vdir


# ----------------------------------------------------------------------------- SynthTown export


def export_synthtown(root: str, splits: dict[str, int], version: str = DEFAULT_VERSION, config=None, frames: int | None = None,
                     jpeg_quality: int = 95, overwrite: bool = False, progress: bool = True) -> str:
    """Export `splits = {"train": n, "val": m, ...}` SynthTown clips as scenes `synthtown-<split>-<i>`.

    Scene i of a split is clip i of `SynthTownDataset(split, n, config)` (same
    town seeds, so the splits stay disjoint), extended to `frames` keyframes
    (default `max(DEFAULT_FRAMES, num_history + num_future)`); frames past the
    history get their cameras rendered by the same town. The reader's first
    window of a scene is that dataset clip. Returns the version folder.
    """
    from tqdm import tqdm

    from vidar_world.data.dataset import SynthTownDataset
    from vidar_world.world.config import WorldConfig

    check_version(version)  # before anything touches the disk
    config = WorldConfig() if config is None else config
    H = config.num_history
    T = max(DEFAULT_FRAMES, H + config.num_future) if frames is None else int(frames)
    if T < H:
        raise ValueError(f"export_synthtown: frames={T} is fewer than num_history={H}")
    bad = {k: v for k, v in splits.items() if not isinstance(v, int) or v < 0}
    if bad:
        raise ValueError(f"export_synthtown: scene counts must be integers >= 0, got {bad}")
    bar = tqdm(total=sum(splits.values()), desc=f"export-nuscenes {version}", unit="scene", disable=not progress)
    with NuScenesWriter(root, version, jpeg_quality, overwrite) as writer:
        for split, n in splits.items():
            ds = SynthTownDataset(split, n, config)
            for i in range(n):
                seed, index = ds.locate(i)
                world = ds.town(seed)
                clip = world.clip(index, H, T - H)
                t0 = clip.meta["start_time"]
                future = None
                if T > H:
                    future = np.stack([world.render_cameras(clip.ego_poses[k], world.frame_time(t0, k)) for k in range(H, T)])
                beam = np.arange(world.lidar_rig.num_rays) // world.lidar_rig.shape[1]  # rays are beam-major
                valid = np.concatenate([clip.history_valid, clip.future_valid])
                scene = scene_from_clip(clip, f"synthtown-{split}-{i:04d}", future, rings=[beam[v] for v in valid])
                scene.location = f"synthtown-town-{seed}"
                writer.add_scene(scene, split)
                bar.update()
    bar.close()
    return writer.vdir


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser) -> None:
    parser.add_argument("--out", required=True, help="root folder to write (holds <version>/, samples/, maps/)")
    parser.add_argument("--version", default=DEFAULT_VERSION, help=f"version folder name (default {DEFAULT_VERSION})")
    parser.add_argument("--train", type=int, default=8, help="number of train scenes (default 8)")
    parser.add_argument("--val", type=int, default=2, help="number of val scenes (default 2)")
    parser.add_argument("--test", type=int, default=2, help="number of test scenes (default 2; `vidar-world evaluate` reads test)")
    parser.add_argument("--frames", type=int, default=None,
                        help=f"keyframes per scene (default max({DEFAULT_FRAMES}, num_history + num_future))")
    parser.add_argument("--config", default=None, help="WorldConfig as a JSON file (default: the CPU default world)")
    parser.add_argument("--jpeg-quality", type=int, default=95)
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the tables of an existing <out>/<version> (nothing else there is removed)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    check_version(args.version)
    config = None
    if args.config:
        from vidar_world.config_utils import from_dict
        from vidar_world.world.config import WorldConfig

        with open(args.config) as f:
            config = from_dict(WorldConfig, json.load(f))
    splits = {k: v for k, v in (("train", args.train), ("val", args.val), ("test", args.test)) if v > 0}
    if not splits:
        raise SystemExit("export-nuscenes: nothing to export (--train 0 --val 0 --test 0)")
    vdir = export_synthtown(args.out, splits, args.version, config, args.frames, args.jpeg_quality, args.overwrite, not args.no_progress)
    print(f"wrote {sum(splits.values())} scenes ({', '.join(f'{k}: {v}' for k, v in splits.items())}) to {vdir}")
    return 0

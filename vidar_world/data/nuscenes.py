"""Reader for folders in the nuScenes layout -> `Clip`s in this project's conventions.

Layout (what nuScenes ships, and what `nuscenes_writer` writes)::

    <root>/<version>/scene.json, sample.json, sample_data.json, ego_pose.json,
                     calibrated_sensor.json, sensor.json (+ log.json, map.json, ...)
    <root>/samples/CAM_FRONT/*.jpg ... samples/CAM_BACK_RIGHT/*.jpg
    <root>/samples/LIDAR_TOP/*.pcd.bin     5 float32 per point: x, y, z, intensity, ring

The tables are read directly (no nuscenes-devkit). Only keyframes (`sample`s,
2 Hz) are used: a clip is `num_history + num_future` consecutive keyframes of
one scene; the history frames carry the six camera images, every frame its
LIDAR_TOP sweep.

Conventions (see `vidar_world.geometry` and `vidar_world.clip`):

- nuScenes quaternions are `(w, x, y, z)`; `calibrated_sensor` maps sensor ->
  ego, `ego_pose` maps ego -> global. Both are used as given.
- Cameras: the nuScenes camera frame is OpenCV's (x right, y down, z forward),
  like ours, so `cam_to_ego` is the calibrated_sensor transform and
  `intrinsics` its `camera_intrinsic`, with one shift: nuScenes (OpenCV) puts
  pixel centres at integer coordinates, this project at `j + 0.5` (pixel j
  covers `[j, j + 1)`, see `resize`), so `cx, cy` gain 0.5 (`PIXEL_CENTER_SHIFT`);
  then scaled if images are resized.
- LiDAR: nuScenes' LIDAR_TOP frame has x right, y forward, z up, mounted with
  a small calibration tilt. Our Clip promises LiDAR axes equal to the ego's
  (x forward, y left, z up). We therefore rotate every sweep by the *full*
  calibrated rotation (sensor -> ego axes) and keep only the mount translation
  in `lidar_to_ego`: points stay centred at the sensor, their axes are exactly
  the ego's, and `lidar_to_ego` is a pure translation. The axis swap itself
  (`NUSCENES_LIDAR_AXES`) is part of that rotation; the writer puts it back.
- Ego pose of a frame: the ego_pose of its LIDAR_TOP sample_data (the cameras
  fire at slightly different times on a real car; we ignore that, as BEVFormer
  and ViDAR do).
- Calibration of a clip: that of the current frame (`num_history - 1`);
  nuScenes calibrations are constant within a scene.
- Actions: `geometry.actions_from_poses` on the keyframe ego poses.
- LiDAR sweeps hold returns only, so every read point is valid; frames are
  padded to the clip's largest sweep with `valid = False`.

Splits: `split="all"` takes every scene. Other names come from
`<root>/<version>/splits.json` (`{"train": [scene names], ...}`, which the
writer writes) or, for the official versions, from nuscenes-devkit's
`create_splits_scenes()` if that package is installed (the official lists are
not copied here); for `v1.0-mini`, "train"/"val" mean "mini_train"/"mini_val".
"""
from __future__ import annotations

import hashlib
import json
import os
import pickle
from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image

from vidar_world.clip import CAMERA_NAMES, NUM_CAMERAS, Clip
from vidar_world.data.resize import scale_intrinsics
from vidar_world.geometry import actions_from_poses

LIDAR_CHANNEL = "LIDAR_TOP"
PCD_FIELDS = 5  # x, y, z, intensity, ring (float32 each)
REQUIRED_TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor")
# p_ours = NUSCENES_LIDAR_AXES @ p_nuscenes for an ideally mounted LIDAR_TOP:
# nuScenes (x right, y forward, z up) -> ours (x forward, y left, z up).
NUSCENES_LIDAR_AXES = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
# cx, cy (ours) = cx, cy (nuScenes) + 0.5: integer pixel centres -> centres at j + 0.5.
PIXEL_CENTER_SHIFT = 0.5


# ----------------------------------------------------------------------------- rotations


def quaternion_to_matrix(q) -> np.ndarray:
    """Unit quaternion `(w, x, y, z)` (nuScenes order) -> rotation `[3, 3]` float64."""
    w, x, y, z = (float(v) for v in q)
    n = w * w + x * x + y * y + z * z
    if not np.isfinite(n) or abs(n - 1.0) > 1e-3:
        raise ValueError(f"quaternion {list(q)} is not a unit quaternion (norm^2 = {n})")
    s = 2.0 / n
    return np.array(
        [
            [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
            [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
            [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation `[3, 3]` -> unit quaternion `[4]` = `(w, x, y, z)` with `w >= 0` (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def pose_matrix(translation, rotation) -> np.ndarray:
    """nuScenes `translation [3]` + `rotation (w, x, y, z)` -> SE(3) `[4, 4]` float64."""
    m = np.eye(4)
    m[:3, :3] = quaternion_to_matrix(rotation)
    m[:3, 3] = np.asarray(translation, dtype=np.float64)
    return m


# ----------------------------------------------------------------------------- files


def load_table(version_dir: str, name: str) -> list[dict]:
    """`<version_dir>/<name>.json` -> list of records; missing or malformed -> error naming the file."""
    path = os.path.join(version_dir, f"{name}.json")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"nuScenes table {name!r} not found: {path} does not exist")
    try:
        with open(path, "rb") as f:
            records = json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"nuScenes table {path} is not valid JSON: {e}") from None
    if not isinstance(records, list):
        raise ValueError(f"nuScenes table {path}: expected a JSON list of records, got {type(records).__name__}")
    return records


def read_pcd_bin(path: str, where: str = "") -> np.ndarray:
    """A nuScenes `.pcd.bin` -> `[N, 5]` float32 (x, y, z, intensity, ring) in the file's sensor frame."""
    suffix = f" ({where})" if where else ""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"LiDAR file {path} does not exist{suffix}")
    size = os.path.getsize(path)
    stride = 4 * PCD_FIELDS
    if size == 0 or size % stride:
        raise ValueError(
            f"LiDAR file {path} is truncated or corrupt{suffix}: {size} bytes is not a positive multiple of "
            f"{stride} ({PCD_FIELDS} float32 per point: x, y, z, intensity, ring)"
        )
    pts = np.fromfile(path, dtype="<f4").reshape(-1, PCD_FIELDS)
    if not np.all(np.isfinite(pts[:, :3])):
        raise ValueError(f"LiDAR file {path} has NaN or infinite coordinates{suffix}")
    return pts


def read_jpeg(path: str, size: tuple[int, int] | None = None, where: str = "") -> tuple[np.ndarray, tuple[int, int]]:
    """Read an image -> (`[h, w, 3]` uint8, original `(H, W)`); resized to `size = (h, w)` if given.

    With `size`, the JPEG decoder's DCT scaling (`Image.draft`, 1/2 .. 1/8) does
    most of the reduction and PIL's antialiased resize the rest; the `box`
    argument keeps the exact scale when the draft size was rounded up, so the
    intrinsics from `resize.scale_intrinsics(K, (H, W), size)` stay correct.
    """
    suffix = f" ({where})" if where else ""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"image file {path} does not exist{suffix}")
    try:
        with Image.open(path) as img:
            W, H = img.size
            if size is None or tuple(size) == (H, W):
                return np.asarray(img.convert("RGB")), (H, W)
            h, w = size
            img.draft("RGB", (w, h))
            dw, dh = img.size
            # draft reduces by 2^k and rounds the size up: the decoded image covers W / s of it exactly.
            scale = W / dw if dw else 1.0
            box = (0.0, 0.0, W / scale, H / scale)
            out = img.convert("RGB").resize((w, h), Image.BILINEAR, box=box)
            return np.asarray(out), (H, W)
    except (OSError, SyntaxError) as e:  # PIL raises these on truncated / non-image files
        raise ValueError(f"image file {path} cannot be decoded{suffix}: {e}") from None


def available_versions(root: str) -> list[str]:
    """Sub-folders of `root` that hold a `scene.json` (e.g. `v1.0-mini`), sorted."""
    if not os.path.isdir(root):
        raise FileNotFoundError(f"nuScenes root {root} is not a directory")
    return sorted(d for d in os.listdir(root) if os.path.isfile(os.path.join(root, d, "scene.json")))


def resolve_version(root: str, version: str | None) -> str:
    """The version folder to read: the given one (must exist) or the only one present."""
    found = available_versions(root)
    if version is None:
        if len(found) != 1:
            raise ValueError(f"nuScenes root {root}: pass a version; found {found or 'no version folder with scene.json'}")
        return found[0]
    if not os.path.isdir(os.path.join(root, version)):
        raise FileNotFoundError(f"nuScenes version folder {os.path.join(root, version)} does not exist; found {found}")
    return version


def scene_splits(root: str, version: str) -> dict[str, list[str]]:
    """Split name -> scene names: `<version>/splits.json` if present, else nuscenes-devkit's lists."""
    path = os.path.join(root, version, "splits.json")
    if os.path.isfile(path):
        with open(path) as f:
            splits = json.load(f)
        if not isinstance(splits, dict) or not all(isinstance(v, list) for v in splits.values()):
            raise ValueError(f"{path}: expected {{split name: [scene names]}}")
        return splits
    try:
        from nuscenes.utils.splits import create_splits_scenes  # optional: pip install nuscenes-devkit
    except ImportError:
        return {}
    splits = dict(create_splits_scenes(verbose=False))
    if version.endswith("mini"):
        splits.update(train=splits["mini_train"], val=splits["mini_val"])
    return splits


# ----------------------------------------------------------------------------- index


@dataclass(frozen=True)
class SensorFile:
    """One keyframe sample_data record, the fields a clip needs."""

    token: str
    filename: str  # relative to the root
    calibrated_sensor_token: str
    ego_pose_token: str


@dataclass(frozen=True)
class Scene:
    token: str
    name: str
    samples: tuple[str, ...]  # keyframe sample tokens in time order


class NuScenesIndex:
    """The tables of one version, reduced to what clips need (keyframes only).

    Real trainval tables hold millions of sweep records; only keyframe
    sample_data and the ego poses / calibrations they reference are kept.
    """

    def __init__(self, root: str, version: str | None = None):
        self.root = os.path.abspath(root)
        self.version = resolve_version(self.root, version)
        vdir = os.path.join(self.root, self.version)
        tables = {name: load_table(vdir, name) for name in REQUIRED_TABLES}
        self.vdir = vdir

        sensors = {r["token"]: r for r in tables["sensor"]}
        self.calibrations: dict[str, dict] = {}
        for r in tables["calibrated_sensor"]:
            if r.get("sensor_token") not in sensors:
                raise ValueError(f"{vdir}/calibrated_sensor.json: record {r.get('token')} points at unknown sensor {r.get('sensor_token')}")
            self.calibrations[r["token"]] = dict(r, channel=sensors[r["sensor_token"]]["channel"])

        wanted = set(CAMERA_NAMES) | {LIDAR_CHANNEL}
        # (sample token, channel) -> keyframe sample_data
        self.keyframe_data: dict[tuple[str, str], SensorFile] = {}
        for r in tables["sample_data"]:
            if not r.get("is_key_frame", False):
                continue
            cal = self.calibrations.get(r["calibrated_sensor_token"])
            if cal is None:
                raise ValueError(f"{vdir}/sample_data.json: record {r['token']} points at unknown calibrated_sensor {r['calibrated_sensor_token']}")
            if cal["channel"] in wanted:
                self.keyframe_data[(r["sample_token"], cal["channel"])] = SensorFile(
                    r["token"], r["filename"], r["calibrated_sensor_token"], r["ego_pose_token"]
                )
        needed_poses = {f.ego_pose_token for f in self.keyframe_data.values()}
        self.ego_poses = {r["token"]: r for r in tables["ego_pose"] if r["token"] in needed_poses}

        samples = {r["token"]: r for r in tables["sample"]}
        self.sample_timestamps = {t: int(r["timestamp"]) for t, r in samples.items()}
        self.scenes: dict[str, Scene] = {}
        for s in tables["scene"]:
            chain, tok = [], s["first_sample_token"]
            while tok:
                if tok not in samples:
                    raise ValueError(f"{vdir}/sample.json: scene {s['name']} (token {s['token']}) links to missing sample {tok}")
                if len(chain) > len(samples):
                    raise ValueError(f"{vdir}/sample.json: scene {s['name']} (token {s['token']}) has a cycle in its sample chain")
                chain.append(tok)
                tok = samples[tok]["next"]
            self.scenes[s["name"]] = Scene(s["token"], s["name"], tuple(chain))

    @classmethod
    def load(cls, root: str, version: str | None = None, cache_dir: str | None = None) -> "NuScenesIndex":
        """The index, from `cache_dir` when a copy built from the same table files (path, size, mtime) is there.

        Parsing v1.0-trainval's tables takes about a minute and several GB; the
        reduced index is a few tens of MB and loads in a second.
        """
        if cache_dir is None:
            return cls(root, version)
        root = os.path.abspath(root)
        vdir = os.path.join(root, resolve_version(root, version))
        stamp = [vdir] + [(n, os.stat(os.path.join(vdir, f"{n}.json")).st_size, os.stat(os.path.join(vdir, f"{n}.json")).st_mtime_ns)
                          for n in REQUIRED_TABLES if os.path.isfile(os.path.join(vdir, f"{n}.json"))]
        key = hashlib.md5(repr(stamp).encode()).hexdigest()[:16]
        path = os.path.join(cache_dir, f"nuscenes-index-{os.path.basename(vdir)}-{key}.pkl")
        if os.path.isfile(path):
            with open(path, "rb") as f:
                return pickle.load(f)  # our own cache file, written below
        index = cls(root, version)
        os.makedirs(cache_dir, exist_ok=True)
        with open(path + ".tmp", "wb") as f:
            pickle.dump(index, f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(path + ".tmp", path)
        return index

    def sensor_file(self, sample_token: str, channel: str, scene: Scene) -> SensorFile:
        f = self.keyframe_data.get((sample_token, channel))
        if f is None:
            raise ValueError(
                f"{self.vdir}: sample {sample_token} of scene {scene.name} has no keyframe {channel} record in sample_data.json"
            )
        return f

    def calibration(self, f: SensorFile) -> dict:
        return self.calibrations[f.calibrated_sensor_token]

    def ego_pose(self, f: SensorFile) -> np.ndarray:
        r = self.ego_poses.get(f.ego_pose_token)
        if r is None:
            raise ValueError(f"{self.vdir}/ego_pose.json: no record {f.ego_pose_token} (needed by sample_data {f.token})")
        return pose_matrix(r["translation"], r["rotation"])


# ----------------------------------------------------------------------------- dataset


def _pad(clouds: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    n = max(len(c) for c in clouds)
    pts = np.zeros((len(clouds), n, 3), np.float32)
    valid = np.zeros((len(clouds), n), bool)
    for i, c in enumerate(clouds):
        pts[i, : len(c)] = c
        valid[i, : len(c)] = True
    return pts, valid


class NuScenesDataset(torch.utils.data.Dataset):
    """Keyframe clips from a nuScenes-layout folder, as `Clip` (use `clip.collate` as collate_fn).

    Args:
        root: the folder holding `<version>/` and `samples/`.
        version: e.g. "v1.0-mini", "v1.0-trainval", "v1.0-synthtown-mini"; None = the only one present.
        split: "all", or a split name (see the module docstring).
        num_history, num_future: frames with cameras, LiDAR-only future frames.
        stride: keyframes between the starts of consecutive clips of a scene.
        image_size: `(h, w)` to decode images at (intrinsics scaled to match), None = as stored.
        skip_short: skip scenes with fewer than `num_history + num_future` keyframes
            instead of raising `ValueError`.
        cache_dir: keep the parsed table index there (`NuScenesIndex.load`), None = parse every time.

    Item `i` is the `i`-th window over the split's scenes in table order.
    Missing or broken files raise when the clip that needs them is read, naming
    the file and the sample_data token.
    """

    def __init__(
        self,
        root: str,
        version: str | None = None,
        split: str = "all",
        num_history: int = 2,
        num_future: int = 6,
        stride: int = 1,
        image_size: tuple[int, int] | None = None,
        skip_short: bool = False,
        cache_dir: str | None = None,
    ):
        if num_history < 1 or num_future < 0 or stride < 1:
            raise ValueError(f"NuScenesDataset: need num_history >= 1, num_future >= 0, stride >= 1; got {num_history}, {num_future}, {stride}")
        if image_size is not None and (len(image_size) != 2 or min(image_size) <= 0):
            raise ValueError(f"NuScenesDataset: image_size must be (h, w) > 0, got {image_size}")
        self.index = NuScenesIndex.load(root, version, cache_dir)
        self.root, self.version = self.index.root, self.index.version
        self.num_history, self.num_future, self.stride = num_history, num_future, stride
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        self.split = split

        if split == "all":
            names = list(self.index.scenes)
        else:
            splits = scene_splits(self.root, self.version)
            if split not in splits:
                raise ValueError(
                    f"NuScenesDataset: unknown split {split!r} for {self.index.vdir}; known: {sorted(splits) + ['all']}"
                    + ("" if splits else " (no splits.json there, and nuscenes-devkit is not installed for the official lists)")
                )
            wanted = set(splits[split])
            names = [n for n in self.index.scenes if n in wanted]
            if not names:
                raise ValueError(f"NuScenesDataset: split {split!r} names no scene of {self.index.vdir}")
        need = num_history + num_future
        self.windows: list[tuple[str, int]] = []
        self.skipped: list[str] = []
        for name in names:
            scene = self.index.scenes[name]
            n = len(scene.samples)
            if n < need:
                if skip_short:
                    self.skipped.append(name)
                    continue
                raise ValueError(
                    f"NuScenesDataset: scene {name} (token {scene.token}) has {n} keyframes, fewer than "
                    f"num_history + num_future = {need}; pass skip_short=True to skip short scenes"
                )
            self.windows.extend((name, s) for s in range(0, n - need + 1, stride))
        self.scene_names = [n for n in names if n not in self.skipped]

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> Clip:
        if not -len(self) <= i < len(self):
            raise IndexError(f"NuScenesDataset: index {i} out of range for {len(self)} clips")
        name, start = self.windows[i]
        return self.read_clip(name, start)

    def read_clip(self, scene_name: str, start: int = 0) -> Clip:
        """The clip of keyframes `start .. start + H + F - 1` of a scene."""
        idx = self.index
        if scene_name not in idx.scenes:
            raise ValueError(f"{idx.vdir}: no scene named {scene_name!r}")
        scene = idx.scenes[scene_name]
        H, F = self.num_history, self.num_future
        tokens = scene.samples[start : start + H + F]
        if len(tokens) < H + F:
            raise ValueError(f"scene {scene_name} (token {scene.token}): no {H + F} keyframes from index {start}")
        now = tokens[H - 1]

        def where(f: SensorFile, tok: str, ch: str) -> str:
            return f"sample_data {f.token}, sample {tok}, {ch}, scene {scene_name}"

        # Calibration of the current frame.
        intrinsics = np.zeros((NUM_CAMERAS, 3, 3), np.float64)
        cam_to_ego = np.zeros((NUM_CAMERAS, 4, 4), np.float64)
        for c, ch in enumerate(CAMERA_NAMES):
            cal = idx.calibration(idx.sensor_file(now, ch, scene))
            K = np.asarray(cal.get("camera_intrinsic") or [], dtype=np.float64)
            if K.shape != (3, 3):
                raise ValueError(f"{idx.vdir}/calibrated_sensor.json: {ch} record {cal['token']} has no 3x3 camera_intrinsic")
            intrinsics[c] = K
            intrinsics[c, :2, 2] += PIXEL_CENTER_SHIFT * K[2, 2]
            cam_to_ego[c] = pose_matrix(cal["translation"], cal["rotation"])
        lidar_now = idx.calibration(idx.sensor_file(now, LIDAR_CHANNEL, scene))
        lidar_t = np.asarray(lidar_now["translation"], dtype=np.float64)
        lidar_to_ego = np.eye(4)
        lidar_to_ego[:3, 3] = lidar_t  # axes as the ego's: the rotation goes into the points (module docstring)

        frames = []  # H lists of 6 images [h, w, 3]
        for k in range(H):
            frames.append([])
            for c, ch in enumerate(CAMERA_NAMES):
                f = idx.sensor_file(tokens[k], ch, scene)
                img, orig = read_jpeg(os.path.join(self.root, f.filename), self.image_size, where(f, tokens[k], ch))
                frames[k].append(img)
                if k == H - 1 and orig != img.shape[:2]:
                    intrinsics[c] = scale_intrinsics(intrinsics[c], orig, img.shape[:2])
        shapes = {a.shape for frame in frames for a in frame}
        if len(shapes) != 1:
            raise ValueError(f"scene {scene_name}: camera images differ in size {sorted(shapes)}; pass image_size to read them at one size")
        images = np.stack([np.stack(frame) for frame in frames])

        poses, clouds = [], []
        for tok in tokens:
            f = idx.sensor_file(tok, LIDAR_CHANNEL, scene)
            poses.append(idx.ego_pose(f))
            raw = read_pcd_bin(os.path.join(self.root, f.filename), where(f, tok, LIDAR_CHANNEL))
            cal = idx.calibration(f)
            R = quaternion_to_matrix(cal["rotation"])
            # Sensor frame -> ego axes at the current frame's mount point (same mount within a scene).
            offset = np.asarray(cal["translation"], dtype=np.float64) - lidar_t
            clouds.append((raw[:, :3].astype(np.float64) @ R.T + offset).astype(np.float32))
        poses = np.stack(poses)
        hist_pts, hist_valid = _pad(clouds[:H])
        if F:
            fut_pts, fut_valid = _pad(clouds[H:])
        else:
            fut_pts, fut_valid = np.zeros((0, 1, 3), np.float32), np.zeros((0, 1), bool)
        ts = [idx.sample_timestamps[t] for t in tokens]
        clip = Clip(
            images=images,
            intrinsics=intrinsics.astype(np.float32),
            cam_to_ego=cam_to_ego.astype(np.float32),
            lidar_to_ego=lidar_to_ego.astype(np.float32),
            ego_poses=poses,
            history_points=hist_pts,
            history_valid=hist_valid,
            future_points=fut_pts,
            future_valid=fut_valid,
            actions=actions_from_poses(poses).astype(np.float32) if len(poses) > 1 else np.zeros((0, 3), np.float32),
            meta={
                "source": "nuscenes",
                "root": self.root,
                "version": self.version,
                "scene_name": scene_name,
                "scene_token": scene.token,
                "start": int(start),
                "sample_tokens": list(tokens),
                "timestamps_us": ts,
            },
        )
        return clip.validate()

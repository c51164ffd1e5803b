"""Reader for folders in the nuScenes layout -> `Clip`s in this project's conventions.

Layout (what nuScenes ships, and what `nuscenes_writer` writes)::

    <root>/<version>/scene.json, sample.json, sample_data.json, ego_pose.json,
                     calibrated_sensor.json, sensor.json (+ log.json, map.json, ...)
    <root>/samples/CAM_FRONT/*.jpg ... samples/CAM_BACK_RIGHT/*.jpg
    <root>/samples/LIDAR_TOP/*.pcd.bin     5 float32 per point: x, y, z, intensity, ring

The tables are read directly (no nuscenes-devkit). Only keyframes (`sample`s,
2 Hz) are used: a clip is `num_history + num_future` consecutive keyframes of
one scene; the history frames carry the six camera images, every frame its
LIDAR_TOP sweep. Not read: the sweeps between keyframes (`is_key_frame` false),
radar, intensity and ring, annotations, CAN bus, maps.

Conventions (see `vidar_world.geometry` and `vidar_world.clip`):

- nuScenes rotations are `(w, x, y, z)` quaternions; a 3x3 rotation matrix (as
  some nuScenes-layout datasets of other rigs store it) is accepted too
  (`rotation_matrix`). `calibrated_sensor` maps sensor -> ego, `ego_pose` maps
  ego -> global.
- Cameras: the nuScenes camera frame is OpenCV's (x right, y down, z forward),
  like ours; `intrinsics` is its `camera_intrinsic` with one shift: nuScenes
  (OpenCV) puts pixel centres at integer coordinates, this project at `j + 0.5`
  (pixel j covers `[j, j + 1)`, see `resize`), so `cx, cy` gain 0.5
  (`PIXEL_CENTER_SHIFT`); then scaled if images are resized.
- Camera extrinsics use each camera's own ego pose. The six cameras fire at
  their own times, up to ~45 ms before the LiDAR keyframe, and the car moves
  (~0.4 m at 9 m/s). As nuscenes-devkit's `map_pointcloud_to_image` and
  BEVFormer / ViDAR's `obtain_sensor2top` do, the chain is
  camera -> ego at the camera's time -> global -> ego at the LiDAR's time:
  `cam_to_ego = inv(E_lidar) @ E_cam @ C_cam`. So `Clip.cam_to_ego` is the
  camera's pose in the ego frame *of the current LiDAR sweep*, and
  `inv(cam_to_ego) @ lidar_to_ego` (what the model projects with) is the
  devkit's lidar -> camera transform. The Clip has one `cam_to_ego` per camera,
  taken at the current frame and used for every history frame; on a car at
  steady speed the earlier frames' chains are the same (the trigger offsets are
  fixed), a speed change of dv between frames moves a camera by dv * dt
  (1 m/s x 45 ms = 4.5 cm).
- LiDAR: nuScenes' LIDAR_TOP frame has x right, y forward, z up, mounted with
  a small calibration tilt. Our Clip promises LiDAR axes equal to the ego's
  (x forward, y left, z up). We therefore rotate every sweep by the *full*
  calibrated rotation (sensor -> ego axes) and keep only the mount translation
  in `lidar_to_ego`: points stay centred at the sensor, their axes are exactly
  the ego's, and `lidar_to_ego` is a pure translation. The axis swap itself
  (`NUSCENES_LIDAR_AXES`) is part of that rotation; the writer puts it back.
- Ego pose of a frame: the ego_pose of its LIDAR_TOP sample_data.
- Calibration of a clip: that of the current frame (`num_history - 1`);
  nuScenes calibrations are constant within a scene.
- Actions: `geometry.actions_from_poses` on the keyframe ego poses.
- Points keep the file's order (point i of a frame is row i of its `.pcd.bin`);
  frames are padded to the clip's largest sweep with `valid = False`. Returns
  within the devkit's `remove_close(1.0)` box of the sensor (|x| < 1 m and
  |y| < 1 m in the LIDAR_TOP frame: the car's own roof and body, 24% of a real
  sweep) are `valid = False` too, so they reach neither the loss nor the env.

Splits: `split="all"` takes every scene. Other names come from
`<root>/<version>/splits.json` (`{"train": [scene names], ...}`, which the
writer writes); without one, only the official versions have lists: v1.0-mini
its 10-scene mini_train / mini_val (built in, also as "train" / "val"),
v1.0-trainval nuscenes-devkit's `create_splits_scenes()` when that package is
installed (those lists are not copied here), v1.0-test "test" = every scene.
`default_eval_split` picks what `vidar-world evaluate` scores by default.

The parsed index can be cached (`NuScenesIndex.load(cache_dir=...)`) as JSON,
which cannot run code; a damaged cache file is rebuilt with a warning.
"""
from __future__ import annotations

import hashlib
import json
import os
import warnings
from dataclasses import astuple, dataclass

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
# nuscenes-devkit's LidarPointCloud.remove_close(radius): |x| < r and |y| < r in the sensor frame
# (a box, not a ball), with r = 1.0 m as the devkit's from_file_multisweep default.
NEAR_RETURN_RADIUS = 1.0
# A 3x3 `rotation` is accepted when max |R^T R - I| is below this (then snapped to the nearest rotation);
# about what the quaternion path accepts (|q|^2 within 1e-3 of 1).
ROTATION_TOLERANCE = 1e-3
OFFICIAL_VERSIONS = ("v1.0-mini", "v1.0-trainval", "v1.0-test")
# nuScenes' own v1.0-mini split, as nuscenes-devkit 1.2.0's create_splits_scenes() (Apache-2.0) lists it.
MINI_SPLITS = {
    "mini_train": ["scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077", "scene-1094", "scene-1100"],
    "mini_val": ["scene-0103", "scene-0916"],
}
INDEX_CACHE_FORMAT = "vidar-world nuscenes index"
INDEX_CACHE_VERSION = 2  # 1 was a pickle (nuscenes-index-*.pkl; never read any more)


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


def rotation_matrix(value, where: str = "rotation") -> np.ndarray:
    """A nuScenes `rotation` field -> `[3, 3]` float64.

    Accepts a unit quaternion `(w, x, y, z)` (what nuScenes stores) or a 3x3
    rotation matrix as nested lists, row-major (what some nuScenes-layout datasets
    of other rigs store); a matrix within `ROTATION_TOLERANCE` of orthonormal with
    det > 0 is snapped to the nearest rotation. Anything else raises `ValueError`
    naming `where` (the file, record token and key).
    """
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape not in ((4,), (3, 3)):
        raise ValueError(f"{where}: expected a quaternion (w, x, y, z) or a 3x3 rotation matrix, got {value!r}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: rotation has NaN or infinite entries: {value!r}")
    if a.shape == (4,):
        try:
            return quaternion_to_matrix(a)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
    err = float(np.abs(a.T @ a - np.eye(3)).max())
    det = float(np.linalg.det(a))
    if err > ROTATION_TOLERANCE or det <= 0:
        raise ValueError(f"{where}: 3x3 rotation is not a rotation matrix (max |R^T R - I| = {err:.3g}, "
                         f"det = {det:.4g}; need orthonormal rows within {ROTATION_TOLERANCE:g} and det = +1): {value!r}")
    U, _, Vt = np.linalg.svd(a)
    return U @ Vt  # the nearest rotation (det stays +1 this close to one)


def pose_matrix(translation, rotation, where: str = "pose") -> np.ndarray:
    """nuScenes `translation [3]` + `rotation` (see `rotation_matrix`) -> SE(3) `[4, 4]` float64.

    `where` names the record for errors (", key 'rotation'" / ", key 'translation'" is appended)."""
    try:
        t = np.asarray(translation, dtype=np.float64)
    except (TypeError, ValueError):
        t = None
    if t is None or t.shape != (3,) or not np.all(np.isfinite(t)):
        raise ValueError(f"{where}, key 'translation': expected 3 finite numbers, got {translation!r}")
    m = np.eye(4)
    m[:3, :3] = rotation_matrix(rotation, f"{where}, key 'rotation'")
    m[:3, 3] = t
    return m


def rigid_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of an SE(3) `[4, 4]` as `(R^T, -R^T t)`: exact to float64 even for global poses ~1 km out."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def near_sensor_mask(points: np.ndarray, radius: float = NEAR_RETURN_RADIUS) -> np.ndarray:
    """`[N, >=2]` points in the LIDAR_TOP sensor frame -> `[N]` bool: within the devkit's
    `remove_close(radius)` box (|x| < radius and |y| < radius). `radius <= 0` marks none."""
    if radius <= 0:
        return np.zeros(len(points), bool)
    return (np.abs(points[:, 0]) < radius) & (np.abs(points[:, 1]) < radius)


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
            dw, _ = img.size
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



def _record_error(path: str, i: int, record, exc: Exception) -> ValueError:
    """A `ValueError` naming the table file, the record (token, or position without one) and the missing key."""
    if not isinstance(record, dict):
        return ValueError(f"{path}: record #{i} is not a JSON object (got {type(record).__name__})")
    tok = record.get("token")
    who = f"record {tok}" if isinstance(tok, str) else f"record #{i} (no token)"
    if isinstance(exc, KeyError):
        return ValueError(f"{path}: {who} has no key {exc.args[0]!r}")
    return ValueError(f"{path}: {who}: {exc}")


def _scene_names(vdir: str) -> list[str]:
    path = os.path.join(vdir, "scene.json")
    names = []
    for i, r in enumerate(load_table(vdir, "scene")):
        try:
            names.append(r["name"])
        except (KeyError, TypeError) as e:
            raise _record_error(path, i, r, e) from None
    return names


def scene_splits(root: str, version: str, scene_names=()) -> tuple[dict[str, list[str]], str]:
    """(split name -> scene names, where those lists came from) for `<root>/<version>`.

    In order: `<version>/splits.json` if present; for v1.0-mini the built-in
    official mini split (`MINI_SPLITS`, also as "train" / "val"); for
    v1.0-trainval and v1.0-test nuscenes-devkit's `create_splits_scenes()` if
    installed, else for v1.0-test "test" = `scene_names` (every scene of it is a
    test scene). Other versions have no lists (a name that merely ends in "mini"
    gets none): only "all", or a splits.json of your own.
    """
    path = os.path.join(root, version, "splits.json")
    if os.path.isfile(path):
        try:
            with open(path, "rb") as f:
                splits = json.load(f)
        except ValueError as e:  # JSONDecodeError, UnicodeDecodeError
            raise ValueError(f"{path} is not valid JSON ({e}); expected {{split name: [scene names]}}") from None
        ok = isinstance(splits, dict) and all(isinstance(v, list) and all(isinstance(n, str) for n in v) for v in splits.values())
        if not ok:
            raise ValueError(f"{path}: expected {{split name: [scene names]}}, got {json.dumps(splits)[:200]}")
        return splits, path
    if version == "v1.0-mini":
        return ({"train": MINI_SPLITS["mini_train"], "val": MINI_SPLITS["mini_val"], **MINI_SPLITS},
                "nuScenes' official v1.0-mini split (mini_train / mini_val, built into vidar_world.data.nuscenes)")
    if version in ("v1.0-trainval", "v1.0-test"):
        try:
            from nuscenes.utils.splits import (
                create_splits_scenes,  # optional: pip install nuscenes-devkit
            )
        except ImportError:
            create_splits_scenes = None
        if create_splits_scenes is not None:
            lists = create_splits_scenes(verbose=False)
            return ({k: list(v) for k, v in lists.items() if not k.startswith("mini")},
                    f"nuscenes-devkit's official lists (create_splits_scenes()) for {version}")
        if version == "v1.0-test":
            return {"test": list(scene_names)}, "v1.0-test: every scene of it is a test scene"
        return {}, f"no {path}, and nuscenes-devkit (which holds the official {version} lists) is not installed"
    return {}, (f"no {path}; only {', '.join(OFFICIAL_VERSIONS)} fall back to nuScenes' own lists "
                f"(not a version that is merely named like one)")


def default_eval_split(root: str, version: str | None = None) -> str:
    """The split `vidar-world evaluate` scores by default: "test" where the version's test list names
    one of its scenes (v1.0-test, an export with test scenes), else "val" (v1.0-mini, v1.0-trainval),
    else "all"."""
    root = os.path.abspath(root)
    version = resolve_version(root, version)
    names = _scene_names(os.path.join(root, version))
    splits, _ = scene_splits(root, version, names)
    for split in ("test", "val"):
        if set(names) & set(splits.get(split, ())):
            return split
    return "all"


# ----------------------------------------------------------------------------- index


@dataclass(frozen=True)
class SensorFile:
    """One keyframe sample_data record, the fields a clip needs."""

    token: str
    filename: str  # relative to the root
    calibrated_sensor_token: str
    ego_pose_token: str
    timestamp: int  # microseconds; each camera's differs from the LiDAR's by tens of ms


@dataclass(frozen=True)
class Scene:
    token: str
    name: str
    samples: tuple[str, ...]  # keyframe sample tokens in time order


class NuScenesIndex:
    """The tables of one version, reduced to what clips need (keyframes only).

    Real trainval tables hold millions of sweep records; only keyframe
    sample_data and the ego poses / calibrations they reference are kept.
    Everything in it is plain JSON data (`to_json` / `from_json`), which is what
    the cache stores. Records missing a key, references to unknown records and
    malformed rotations raise `ValueError` naming the table file, the token and
    the key.
    """

    def __init__(self, root: str, version: str | None = None):
        self.root = os.path.abspath(root)
        self.version = resolve_version(self.root, version)
        vdir = self.vdir = os.path.join(self.root, self.version)
        tables = {name: load_table(vdir, name) for name in REQUIRED_TABLES}
        paths = {name: os.path.join(vdir, f"{name}.json") for name in REQUIRED_TABLES}

        channels = {}  # sensor token -> channel
        for i, r in enumerate(tables["sensor"]):
            try:
                channels[r["token"]] = r["channel"]
            except (KeyError, TypeError) as e:
                raise _record_error(paths["sensor"], i, r, e) from None
        cal_records = {}  # calibrated_sensor token -> (record, channel)
        for i, r in enumerate(tables["calibrated_sensor"]):
            try:
                if r["sensor_token"] not in channels:
                    raise ValueError(f"{paths['calibrated_sensor']}: record {r['token']} points at unknown sensor "
                                     f"{r['sensor_token']} (not in sensor.json)")
                cal_records[r["token"]] = (r, channels[r["sensor_token"]])
            except (KeyError, TypeError) as e:
                raise _record_error(paths["calibrated_sensor"], i, r, e) from None

        wanted = set(CAMERA_NAMES) | {LIDAR_CHANNEL}
        # (sample token, channel) -> keyframe sample_data. The fast path indexes directly (v1.0-trainval
        # has 2.6 M records); a missing key lands in the except and is named there.
        self.keyframe_data: dict[tuple[str, str], SensorFile] = {}
        for i, r in enumerate(tables["sample_data"]):
            try:
                if not r["is_key_frame"]:
                    continue
                cal = cal_records.get(r["calibrated_sensor_token"])
                if cal is None:
                    raise ValueError(f"{paths['sample_data']}: record {r['token']} points at unknown calibrated_sensor "
                                     f"{r['calibrated_sensor_token']} (not in calibrated_sensor.json)")
                if cal[1] in wanted:
                    self.keyframe_data[(r["sample_token"], cal[1])] = SensorFile(
                        r["token"], r["filename"], r["calibrated_sensor_token"], r["ego_pose_token"], int(r["timestamp"]))
            except (KeyError, TypeError) as e:
                raise _record_error(paths["sample_data"], i, r, e) from None

        # Calibrations the keyframes use, parsed now so that a bad one fails at load, naming its record.
        self.calibrations: dict[str, dict] = {}  # token -> {"channel", "sensor_to_ego" [4][4], "camera_intrinsic" [3][3] or []}
        for tok in sorted({f.calibrated_sensor_token for f in self.keyframe_data.values()}):
            r, ch = cal_records[tok]
            where = f"{paths['calibrated_sensor']}: record {tok} ({ch})"
            try:
                T = pose_matrix(r["translation"], r["rotation"], where)
                K = []
                if ch != LIDAR_CHANNEL:
                    K = _intrinsic(r["camera_intrinsic"], where)
            except KeyError as e:
                raise ValueError(f"{where} has no key {e.args[0]!r}") from None
            self.calibrations[tok] = {"channel": ch, "sensor_to_ego": T.tolist(), "camera_intrinsic": K}

        needed_poses = {f.ego_pose_token for f in self.keyframe_data.values()}
        self.ego_poses: dict[str, dict] = {}  # token -> {"translation", "rotation"} as stored (parsed on use)
        for i, r in enumerate(tables["ego_pose"]):
            try:
                if r["token"] in needed_poses:
                    self.ego_poses[r["token"]] = {"translation": r["translation"], "rotation": r["rotation"]}
            except (KeyError, TypeError) as e:
                raise _record_error(paths["ego_pose"], i, r, e) from None

        samples = {}  # token -> (timestamp, next token)
        for i, r in enumerate(tables["sample"]):
            try:
                samples[r["token"]] = (int(r["timestamp"]), r["next"])
            except (KeyError, TypeError, ValueError) as e:
                raise _record_error(paths["sample"], i, r, e) from None
        self.sample_timestamps = {t: ts for t, (ts, _) in samples.items()}
        self.scenes: dict[str, Scene] = {}
        for i, s in enumerate(tables["scene"]):
            try:
                name, tok, chain = s["name"], s["first_sample_token"], []
                while tok:
                    if tok not in samples:
                        raise ValueError(f"{paths['sample']}: scene {name} (token {s['token']}) links to missing sample {tok}")
                    if len(chain) > len(samples):
                        raise ValueError(f"{paths['sample']}: scene {name} (token {s['token']}) has a cycle in its sample chain")
                    chain.append(tok)
                    tok = samples[tok][1]
                self.scenes[name] = Scene(s["token"], name, tuple(chain))
            except (KeyError, TypeError) as e:
                raise _record_error(paths["scene"], i, s, e) from None

    # ---------------------------------------------------------------- the cache (JSON: data only, never code)

    def to_json(self) -> dict:
        """The index as plain JSON data (`from_json` reads it back)."""
        return {
            "format": INDEX_CACHE_FORMAT, "format_version": INDEX_CACHE_VERSION,
            "root": self.root, "version": self.version,
            "calibrations": self.calibrations,
            "keyframe_data": [[s, ch, *astuple(f)] for (s, ch), f in self.keyframe_data.items()],
            "ego_poses": self.ego_poses,
            "sample_timestamps": self.sample_timestamps,
            "scenes": [[sc.token, sc.name, list(sc.samples)] for sc in self.scenes.values()],
        }

    @classmethod
    def from_json(cls, d) -> NuScenesIndex:
        """`to_json`'s output -> the index; anything malformed raises `ValueError`."""
        try:
            if d.get("format") != INDEX_CACHE_FORMAT or d.get("format_version") != INDEX_CACHE_VERSION:
                raise ValueError(f"not a {INDEX_CACHE_FORMAT!r} version {INDEX_CACHE_VERSION}")
            self = cls.__new__(cls)
            self.root, self.version = str(d["root"]), str(d["version"])
            self.vdir = os.path.join(self.root, self.version)
            self.calibrations = {}
            for tok, c in d["calibrations"].items():
                T, K = np.asarray(c["sensor_to_ego"], np.float64), np.asarray(c["camera_intrinsic"], np.float64)
                if T.shape != (4, 4) or K.shape not in ((0,), (3, 3)):
                    raise ValueError(f"calibration {tok} has the wrong shapes {T.shape}, {K.shape}")
                self.calibrations[str(tok)] = {"channel": str(c["channel"]), "sensor_to_ego": T.tolist(), "camera_intrinsic": K.tolist()}
            self.keyframe_data = {(str(s), str(ch)): SensorFile(str(tok), str(fn), str(ct), str(et), int(ts))
                                  for s, ch, tok, fn, ct, et, ts in d["keyframe_data"]}
            self.ego_poses = {str(t): {"translation": p["translation"], "rotation": p["rotation"]} for t, p in d["ego_poses"].items()}
            self.sample_timestamps = {str(t): int(ts) for t, ts in d["sample_timestamps"].items()}
            self.scenes = {str(name): Scene(str(tok), str(name), tuple(str(s) for s in samples)) for tok, name, samples in d["scenes"]}
        except (AttributeError, KeyError, TypeError, ValueError) as e:
            raise ValueError(f"malformed index: {type(e).__name__}: {e}") from None
        return self

    @classmethod
    def load(cls, root: str, version: str | None = None, cache_dir: str | None = None) -> NuScenesIndex:
        """The index, from `cache_dir` when a copy built from the same table files (path, size, mtime) is there.

        Parsing v1.0-trainval's tables takes about a minute and several GB; the
        reduced index is a JSON file of some tens of MB. The cache holds data
        only (JSON cannot run code); a file that is damaged, truncated or built
        from other tables is rebuilt, with a `RuntimeWarning`.
        """
        if cache_dir is None:
            return cls(root, version)
        root = os.path.abspath(root)
        vdir = os.path.join(root, resolve_version(root, version))
        stamp = [vdir] + [[n, os.stat(p).st_size, os.stat(p).st_mtime_ns] for n in REQUIRED_TABLES
                          if os.path.isfile(p := os.path.join(vdir, f"{n}.json"))]
        key = hashlib.md5(json.dumps(stamp).encode()).hexdigest()[:16]
        path = os.path.join(cache_dir, f"nuscenes-index-{os.path.basename(vdir)}-{key}.json")
        if os.path.isfile(path):
            try:
                with open(path, "rb") as f:
                    d = json.load(f)
                if not isinstance(d, dict) or d.get("stamp") != stamp:
                    raise ValueError("it was not built from these table files")
                return cls.from_json(d)
            except (OSError, ValueError, RecursionError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
                warnings.warn(f"nuScenes index cache {path} is unreadable ({e}); rebuilding it from the tables in {vdir}",
                              RuntimeWarning, stacklevel=2)
        index = cls(root, version)
        os.makedirs(cache_dir, exist_ok=True)
        tmp = f"{path}.tmp-{os.getpid()}"
        with open(tmp, "w") as f:
            json.dump(dict(index.to_json(), stamp=stamp), f, separators=(",", ":"))
        os.replace(tmp, path)  # atomic: a reader never sees a half-written cache
        return index

    # ---------------------------------------------------------------- lookups

    def sensor_file(self, sample_token: str, channel: str, scene: Scene) -> SensorFile:
        f = self.keyframe_data.get((sample_token, channel))
        if f is None:
            raise ValueError(
                f"{self.vdir}: sample {sample_token} of scene {scene.name} has no keyframe {channel} record in sample_data.json"
            )
        return f

    def calibration(self, f: SensorFile) -> dict:
        return self.calibrations[f.calibrated_sensor_token]

    def sensor_to_ego(self, f: SensorFile) -> np.ndarray:
        """The sensor's calibrated pose on the ego, `[4, 4]` float64."""
        return np.asarray(self.calibrations[f.calibrated_sensor_token]["sensor_to_ego"], np.float64)

    def intrinsic(self, f: SensorFile) -> np.ndarray:
        """A camera's `camera_intrinsic` `[3, 3]` float64, as stored (pixel centres at integers)."""
        return np.asarray(self.calibrations[f.calibrated_sensor_token]["camera_intrinsic"], np.float64)

    def ego_pose(self, f: SensorFile) -> np.ndarray:
        """World-from-ego `[4, 4]` float64 at the sample_data's own timestamp."""
        r = self.ego_poses.get(f.ego_pose_token)
        if r is None:
            raise ValueError(f"{self.vdir}/ego_pose.json: no record {f.ego_pose_token} (needed by sample_data {f.token})")
        return pose_matrix(r["translation"], r["rotation"], f"{self.vdir}/ego_pose.json: record {f.ego_pose_token}")


def _intrinsic(value, where: str) -> list:
    """A `camera_intrinsic` field -> 3x3 nested list, or `ValueError` naming `where`."""
    try:
        K = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        K = None
    if K is None or K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[2, 2] == 0:
        raise ValueError(f"{where}, key 'camera_intrinsic': expected a finite 3x3 camera matrix, got {value!r}")
    return K.tolist()


# ----------------------------------------------------------------------------- dataset


def _pad(clouds: list[np.ndarray], valids: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Frames of `[N_k, 3]` points and `[N_k]` validity -> `[K, max N_k, 3]`, `[K, max N_k]` (padding invalid)."""
    n = max(len(c) for c in clouds)
    pts = np.zeros((len(clouds), n, 3), np.float32)
    valid = np.zeros((len(clouds), n), bool)
    for i, (c, v) in enumerate(zip(clouds, valids)):
        pts[i, : len(c)] = c
        valid[i, : len(c)] = v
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
        near_radius: returns with |x| and |y| below this in the LIDAR_TOP frame are marked invalid
            (`near_sensor_mask`, the devkit's `remove_close`); 0 keeps them.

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
        near_radius: float = NEAR_RETURN_RADIUS,
    ):
        if num_history < 1 or num_future < 0 or stride < 1:
            raise ValueError(f"NuScenesDataset: need num_history >= 1, num_future >= 0, stride >= 1; got {num_history}, {num_future}, {stride}")
        if image_size is not None and (len(image_size) != 2 or min(image_size) <= 0):
            raise ValueError(f"NuScenesDataset: image_size must be (h, w) > 0, got {image_size}")
        if not np.isfinite(near_radius) or near_radius < 0:
            raise ValueError(f"NuScenesDataset: near_radius must be a finite number >= 0, got {near_radius}")
        self.index = NuScenesIndex.load(root, version, cache_dir)
        self.root, self.version = self.index.root, self.index.version
        self.num_history, self.num_future, self.stride = num_history, num_future, stride
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        self.near_radius = float(near_radius)
        self.split = split

        if split == "all":
            names = list(self.index.scenes)
        else:
            splits, source = scene_splits(self.root, self.version, list(self.index.scenes))
            if split not in splits:
                raise ValueError(f"NuScenesDataset: unknown split {split!r} for {self.index.vdir}; known: "
                                 f"{sorted(splits) + ['all']} (split lists: {source})")
            wanted = set(splits[split])
            names = [n for n in self.index.scenes if n in wanted]
            if not names:
                have = list(self.index.scenes)
                raise ValueError(
                    f"NuScenesDataset: split {split!r} names no scene of {self.index.vdir} (split lists: {source}; "
                    f"the folder's scenes: {have[:5]}{' ...' if len(have) > 5 else ''}); "
                    f"write {os.path.join(self.index.vdir, 'splits.json')} to choose them, or use split 'all'"
                )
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

        # Calibration of the current frame. Each camera's extrinsic goes through its own ego pose
        # (module docstring): camera -> ego at the camera's time -> global -> ego at the LiDAR's time.
        lidar_now = idx.sensor_file(now, LIDAR_CHANNEL, scene)
        ego_at_lidar_from_global = rigid_inverse(idx.ego_pose(lidar_now))
        intrinsics = np.zeros((NUM_CAMERAS, 3, 3), np.float64)
        cam_to_ego = np.zeros((NUM_CAMERAS, 4, 4), np.float64)
        cam_offsets_us = []
        for c, ch in enumerate(CAMERA_NAMES):
            f = idx.sensor_file(now, ch, scene)
            K = idx.intrinsic(f)
            intrinsics[c] = K
            intrinsics[c, :2, 2] += PIXEL_CENTER_SHIFT * K[2, 2]
            cam_to_ego[c] = ego_at_lidar_from_global @ idx.ego_pose(f) @ idx.sensor_to_ego(f)
            cam_offsets_us.append(f.timestamp - lidar_now.timestamp)
        lidar_t = idx.sensor_to_ego(lidar_now)[:3, 3]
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

        poses, clouds, valids = [], [], []
        for tok in tokens:
            f = idx.sensor_file(tok, LIDAR_CHANNEL, scene)
            poses.append(idx.ego_pose(f))
            raw = read_pcd_bin(os.path.join(self.root, f.filename), where(f, tok, LIDAR_CHANNEL))
            S = idx.sensor_to_ego(f)
            # Sensor frame -> ego axes at the current frame's mount point (same mount within a scene).
            clouds.append((raw[:, :3].astype(np.float64) @ S[:3, :3].T + (S[:3, 3] - lidar_t)).astype(np.float32))
            # The car's own roof and body: the devkit's remove_close box, in the sensor frame as the devkit tests it.
            valids.append(~near_sensor_mask(raw, self.near_radius))
        poses = np.stack(poses)
        hist_pts, hist_valid = _pad(clouds[:H], valids[:H])
        if F:
            fut_pts, fut_valid = _pad(clouds[H:], valids[H:])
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
                # current frame: each camera's timestamp minus the LiDAR's (its cam_to_ego includes the motion between)
                "camera_time_offsets_us": [int(v) for v in cam_offsets_us],
                "near_radius": self.near_radius,
            },
        )
        return clip.validate()

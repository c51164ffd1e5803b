"""nuScenes tables: the JSON files of a version folder, their fields, and the split lists.

Everything here reads `<root>/<version>/*.json` or one field of a record, and
fails with a `ValueError` / `FileNotFoundError` that names the file, the record
(token, or position without one) and the key, so a broken export can be fixed
without a debugger. What the fields mean in this project's frames is in
`vidar_world.data.nuscenes`; the keyframe index built from the tables is in
`vidar_world.data.nuscenes_index`.

- Tables: `load_table`, `record_error`; `available_versions`, `resolve_version`.
- Fields: `rotation_matrix` (a `(w, x, y, z)` quaternion, as nuScenes stores,
  or a 3x3 matrix, as some nuScenes-layout datasets of other rigs store),
  `pose_matrix`, `camera_intrinsic`; `quaternion_to_matrix` /
  `matrix_to_quaternion`, `rigid_inverse`.
- Splits: `scene_splits` (`splits.json`, else the official lists),
  `default_eval_split`.
"""
from __future__ import annotations

import json
import os

import numpy as np

LIDAR_CHANNEL = "LIDAR_TOP"
REQUIRED_TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor")
# A 3x3 `rotation` is accepted when max |R^T R - I| is below this (then snapped to the nearest rotation);
# about what the quaternion path accepts (|q|^2 within 1e-3 of 1).
ROTATION_TOLERANCE = 1e-3
OFFICIAL_VERSIONS = ("v1.0-mini", "v1.0-trainval", "v1.0-test")
# nuScenes' own v1.0-mini split, as nuscenes-devkit 1.2.0's create_splits_scenes() (Apache-2.0) lists it.
MINI_SPLITS = {
    "mini_train": ["scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077", "scene-1094", "scene-1100"],
    "mini_val": ["scene-0103", "scene-0916"],
}


# ----------------------------------------------------------------------------- tables


def table_path(version_dir: str, name: str) -> str:
    """`<version_dir>/<name>.json`: the file every error about table `name` names."""
    return os.path.join(version_dir, f"{name}.json")


def load_table(version_dir: str, name: str) -> list[dict]:
    """`<version_dir>/<name>.json` -> list of records; missing or malformed -> error naming the file."""
    path = table_path(version_dir, name)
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


def record_error(path: str, i: int, record, exc: Exception) -> ValueError:
    """A `ValueError` naming the table file, the record (token, or position without one) and the missing key.

    Callers index records directly (v1.0-trainval's sample_data has 2.6 M of
    them) and turn the `KeyError` / `TypeError` of a bad one into this."""
    if not isinstance(record, dict):
        return ValueError(f"{path}: record #{i} is not a JSON object (got {type(record).__name__})")
    tok = record.get("token")
    who = f"record {tok}" if isinstance(tok, str) else f"record #{i} (no token)"
    if isinstance(exc, KeyError):
        return ValueError(f"{path}: {who} has no key {exc.args[0]!r}")
    return ValueError(f"{path}: {who}: {exc}")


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


# ----------------------------------------------------------------------------- fields: rotations, poses, intrinsics


def _float_array(value) -> np.ndarray | None:
    """`value` as a float64 array, or None where numpy cannot read it as numbers (a string, ragged lists)."""
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return None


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
    a = _float_array(value)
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
    t = _float_array(translation)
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


def camera_intrinsic(value, where: str) -> list:
    """A `camera_intrinsic` field -> 3x3 nested list (as stored: pixel centres at integers), or `ValueError` naming `where`."""
    K = _float_array(value)
    if K is None or K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[2, 2] == 0:
        raise ValueError(f"{where}, key 'camera_intrinsic': expected a finite 3x3 camera matrix, got {value!r}")
    return K.tolist()


# ----------------------------------------------------------------------------- splits


def read_scene_names(vdir: str) -> list[str]:
    """The `name` of every record of `<vdir>/scene.json`, in table order."""
    path = table_path(vdir, "scene")
    names = []
    for i, r in enumerate(load_table(vdir, "scene")):
        try:
            names.append(r["name"])
        except (KeyError, TypeError) as e:
            raise record_error(path, i, r, e) from None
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
    names = read_scene_names(os.path.join(root, version))
    splits, _ = scene_splits(root, version, names)
    for split in ("test", "val"):
        if set(names) & set(splits.get(split, ())):
            return split
    return "all"

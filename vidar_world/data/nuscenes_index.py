"""The keyframe index of one nuScenes version (`NuScenesIndex`), and its JSON cache.

Built from the tables of `vidar_world.data.nuscenes_tables`; read by
`vidar_world.data.nuscenes.NuScenesDataset`. Per (sample, channel) it keeps the
keyframe sample_data record (`SensorFile`), the calibrations and ego poses those
reference, and each scene's keyframe chain (`Scene`); `NuScenesIndex.load`
caches it as JSON.
"""
from __future__ import annotations

import hashlib
import json
import os
import warnings
from dataclasses import astuple, dataclass

import numpy as np

from vidar_world.clip import CAMERA_NAMES
from vidar_world.data.nuscenes_tables import (
    LIDAR_CHANNEL,
    REQUIRED_TABLES,
    camera_intrinsic,
    load_table,
    pose_matrix,
    record_error,
    resolve_version,
    table_path,
)

INDEX_CACHE_FORMAT = "vidar-world nuscenes index"
INDEX_CACHE_VERSION = 2  # 1 was a pickle (nuscenes-index-*.pkl; never read any more)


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
    """One scene.json record and its keyframes (the sample chain from `first_sample_token`)."""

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
        paths = {name: table_path(vdir, name) for name in REQUIRED_TABLES}

        channels = {}  # sensor token -> channel
        for i, r in enumerate(tables["sensor"]):
            try:
                channels[r["token"]] = r["channel"]
            except (KeyError, TypeError) as e:
                raise record_error(paths["sensor"], i, r, e) from None
        cal_records = {}  # calibrated_sensor token -> (record, channel)
        for i, r in enumerate(tables["calibrated_sensor"]):
            try:
                if r["sensor_token"] not in channels:
                    raise ValueError(f"{paths['calibrated_sensor']}: record {r['token']} points at unknown sensor "
                                     f"{r['sensor_token']} (not in sensor.json)")
                cal_records[r["token"]] = (r, channels[r["sensor_token"]])
            except (KeyError, TypeError) as e:
                raise record_error(paths["calibrated_sensor"], i, r, e) from None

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
                raise record_error(paths["sample_data"], i, r, e) from None

        # Calibrations the keyframes use, parsed now so that a bad one fails at load, naming its record.
        self.calibrations: dict[str, dict] = {}  # token -> {"channel", "sensor_to_ego" [4][4], "camera_intrinsic" [3][3] or []}
        for tok in sorted({f.calibrated_sensor_token for f in self.keyframe_data.values()}):
            r, ch = cal_records[tok]
            where = f"{paths['calibrated_sensor']}: record {tok} ({ch})"
            try:
                T = pose_matrix(r["translation"], r["rotation"], where)
                K = []
                if ch != LIDAR_CHANNEL:
                    K = camera_intrinsic(r["camera_intrinsic"], where)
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
                raise record_error(paths["ego_pose"], i, r, e) from None

        samples = {}  # token -> (timestamp, next token)
        for i, r in enumerate(tables["sample"]):
            try:
                samples[r["token"]] = (int(r["timestamp"]), r["next"])
            except (KeyError, TypeError, ValueError) as e:
                raise record_error(paths["sample"], i, r, e) from None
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
                raise record_error(paths["scene"], i, s, e) from None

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
                          if os.path.isfile(p := table_path(vdir, n))]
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
        """The keyframe sample_data of `channel` in a sample; `scene` only names it in the error."""
        f = self.keyframe_data.get((sample_token, channel))
        if f is None:
            raise ValueError(
                f"{self.vdir}: sample {sample_token} of scene {scene.name} has no keyframe {channel} record in sample_data.json"
            )
        return f

    def calibration(self, f: SensorFile) -> dict:
        """`{"channel", "sensor_to_ego" [4][4], "camera_intrinsic" [3][3] or []}` of the sensor that recorded `f`."""
        return self.calibrations[f.calibrated_sensor_token]

    def sensor_to_ego(self, f: SensorFile) -> np.ndarray:
        """The sensor's calibrated pose on the ego, `[4, 4]` float64."""
        return np.asarray(self.calibration(f)["sensor_to_ego"], np.float64)

    def intrinsic(self, f: SensorFile) -> np.ndarray:
        """A camera's `camera_intrinsic` `[3, 3]` float64, as stored (pixel centres at integers)."""
        return np.asarray(self.calibration(f)["camera_intrinsic"], np.float64)

    def ego_pose(self, f: SensorFile) -> np.ndarray:
        """World-from-ego `[4, 4]` float64 at the sample_data's own timestamp."""
        path, r = f"{self.vdir}/ego_pose.json", self.ego_poses.get(f.ego_pose_token)
        if r is None:
            raise ValueError(f"{path}: no record {f.ego_pose_token} (needed by sample_data {f.token})")
        return pose_matrix(r["translation"], r["rotation"], f"{path}: record {f.ego_pose_token}")


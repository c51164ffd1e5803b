"""On-disk clip cache (compressed npz, versioned) and the `make-cache` command.

Layout: `<cache_dir>/synthtown-v<CACHE_VERSION>-<config hash>/town<seed>_clip<index>.npz`.
The config hash covers every `WorldConfig` field (resolutions, H, F, town
parameters), so a changed config never reads another config's clips. Each file
also stores the version, hash, seed and index; a file whose stamp does not
match, or that cannot be read, is regenerated (with a warning) and rewritten
atomically. Bump `CACHE_VERSION` whenever the renderer's output changes.

    vidar-world make-cache --split train --num-clips 256 --cache-dir cache/
"""
from __future__ import annotations

import hashlib
import json
import os
import warnings
import zipfile
from pathlib import Path
from typing import Callable

import numpy as np

from vidar_world.atomic import make_temp
from vidar_world.clip import Clip
from vidar_world.config_utils import to_dict
from vidar_world.world.config import WorldConfig

CACHE_VERSION = 6  # 2: shadows; 3: cars follow; 4: L-shapes; 5: longer routes; 6: collision-free ego clips
_ARRAYS = ("images", "intrinsics", "cam_to_ego", "lidar_to_ego", "ego_poses", "history_points", "history_valid",
           "future_points", "future_valid", "actions")


def config_hash(config: WorldConfig) -> str:
    """Short stable hash of the full world config."""
    blob = json.dumps(to_dict(config), sort_keys=True, default=list).encode()
    return hashlib.sha256(blob).hexdigest()[:12]


class CacheError(ValueError):
    pass


def save_clip(path: str | os.PathLike, clip: Clip, stamp: dict) -> None:
    """Write `clip` to `path` (compressed npz) atomically: a reader never sees a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: getattr(clip, k) for k in _ARRAYS}
    arrays["meta_json"] = np.array(json.dumps(clip.meta, sort_keys=True))
    arrays["stamp_json"] = np.array(json.dumps(stamp, sort_keys=True))
    # `.<name>.<pid>.<random>.tmp.npz` with the umask's mode; orphans of killed writes of this clip (and of
    # the older naming `tmp<random>.tmp.npz`, after an hour) are removed first (vidar_world.atomic)
    fd, tmp = make_temp(path, ".tmp.npz", legacy=(r"tmp[a-z0-9_]{8}\.tmp\.npz",))
    os.close(fd)
    try:
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def load_clip(path: str | os.PathLike, expect_stamp: dict | None = None) -> Clip:
    """Read a cached clip; `CacheError` if the file is corrupt or its stamp differs from `expect_stamp`."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"cached clip not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            stamp = json.loads(str(z["stamp_json"]))
            if expect_stamp is not None and stamp != expect_stamp:
                raise CacheError(f"{path}: stale cache entry, stamp {stamp} != expected {expect_stamp}")
            clip = Clip(**{k: z[k] for k in _ARRAYS}, meta=json.loads(str(z["meta_json"])))
    except CacheError:
        raise
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise CacheError(f"{path}: corrupt cache entry ({type(e).__name__}: {e})") from e
    try:
        return clip.validate()
    except ValueError as e:
        raise CacheError(f"{path}: cached clip fails validation: {e}") from e


class ClipCache:
    """Clips of one `WorldConfig` under `root`; `get` loads or (re)generates."""

    def __init__(self, root: str | os.PathLike, config: WorldConfig):
        self.config = config
        self.hash = config_hash(config)
        self.dir = Path(root) / f"synthtown-v{CACHE_VERSION}-{self.hash}"

    def path(self, seed: int, index: int) -> Path:
        return self.dir / f"town{seed}_clip{index}.npz"

    def stamp(self, seed: int, index: int) -> dict:
        return {"cache_version": CACHE_VERSION, "config_hash": self.hash, "town_seed": int(seed), "index": int(index)}

    def get(self, seed: int, index: int, make: Callable[[], Clip]) -> Clip:
        p = self.path(seed, index)
        if p.exists():
            try:
                return load_clip(p, self.stamp(seed, index))
            except CacheError as e:
                warnings.warn(f"regenerating cache entry: {e}", RuntimeWarning, stacklevel=2)
        clip = make()
        save_clip(p, clip, self.stamp(seed, index))
        if not self.dir.joinpath("config.json").exists():
            self.dir.joinpath("config.json").write_text(json.dumps(to_dict(self.config), indent=1, default=list))
        return clip

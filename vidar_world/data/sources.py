"""The data-source switch behind `vidar-world train/evaluate --data SPEC`.

SPEC is one of:

- `synthtown`: procedurally rendered SynthTown clips (`SynthTownDataset`).
- `nuscenes:/path/to/root` or `nuscenes:/path/to/root:v1.0-mini`: keyframe
  clips of a folder in the nuScenes layout (`NuScenesDataset`); without a
  version, the root's only version folder.

Both give a torch Dataset of `Clip` (use `vidar_world.clip.collate`).
"""
from __future__ import annotations

import os
import re

import numpy as np
import torch

VERSION_RE = re.compile(r"^v\d+\.\d+-[\w.-]+$")  # v1.0-mini, v1.0-trainval, v1.0-synthtown-mini


def parse_spec(spec: str) -> tuple[str, dict]:
    """`"synthtown"` -> ("synthtown", {}); `"nuscenes:/root[:version]"` -> ("nuscenes", {"root", "version"})."""
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"data spec must be 'synthtown' or 'nuscenes:/path[:version]', got {spec!r}")
    if spec == "synthtown":
        return "synthtown", {}
    kind, sep, rest = spec.partition(":")
    if kind != "nuscenes" or not sep or not rest:
        raise ValueError(f"unknown data spec {spec!r}: expected 'synthtown' or 'nuscenes:/path[:version]'")
    root, version = rest, None
    head, sep, tail = rest.rpartition(":")
    if sep and head and VERSION_RE.match(tail):
        root, version = head, tail
    return "nuscenes", {"root": os.path.expanduser(root), "version": version}


def _spread(n_total: int, n: int) -> list[int]:
    """`n` indices spread evenly over `range(n_total)`, so a few clips still span all scenes."""
    return np.unique(np.linspace(0, n_total - 1, n).round().astype(int)).tolist()


def dataset_from_spec(spec: str, split: str, num_clips: int | None, world_config=None, cache_dir=None,
                      image_size: tuple[int, int] | None = None) -> torch.utils.data.Dataset:
    """A Dataset of `Clip` for a data spec (see the module docstring).

    Args:
        split: "train" | "val" | "test" for SynthTown; a split of the folder (or "all") for nuScenes.
        num_clips: SynthTown: how many clips (required). nuScenes: at most this many,
            spread evenly over the split's windows; None = all of them.
        world_config: WorldConfig; gives num_history / num_future (and SynthTown's world).
            For nuScenes it also gives the image size (`camera.height, camera.width`)
            unless `image_size` is passed, so both sources feed the model the same size.
        cache_dir: SynthTown's on-disk clip cache; for nuScenes, where the parsed table index is kept.
        image_size: `(h, w)` for nuScenes images; None = world_config's, or as stored.
    """
    kind, opts = parse_spec(spec)
    if num_clips is not None and num_clips <= 0:
        raise ValueError(f"dataset_from_spec({spec!r}): num_clips must be positive or None, got {num_clips}")
    if kind == "synthtown":
        if num_clips is None:
            raise ValueError("dataset_from_spec('synthtown'): num_clips is required (SynthTown has no natural size)")
        from vidar_world.data.dataset import SynthTownDataset

        return SynthTownDataset(split, num_clips, world_config, cache_dir)

    from vidar_world.data.nuscenes import NuScenesDataset

    H, F = (2, 6) if world_config is None else (world_config.num_history, world_config.num_future)
    if image_size is None and world_config is not None:
        image_size = (world_config.camera.height, world_config.camera.width)
    ds = NuScenesDataset(opts["root"], opts["version"], split, H, F, image_size=image_size, cache_dir=cache_dir)
    if num_clips is None or num_clips >= len(ds):
        return ds
    return torch.utils.data.Subset(ds, _spread(len(ds), num_clips))

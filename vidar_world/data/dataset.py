"""`SynthTownDataset`: a torch Dataset of SynthTown clips, generated on the fly, optionally cached on disk.

Item `i` of a split is clip `i % clips_per_town` of town seed
`SPLIT_SEED_BASE[split] + i // clips_per_town`. The seed ranges of the splits
are disjoint (train towns never appear in val or test). Each process keeps a
small LRU of built towns, so iterating in order builds each town once.

    ds = SynthTownDataset("train", num_clips=1024, cache_dir="cache/")
    loader = DataLoader(ds, batch_size=4, shuffle=True, collate_fn=collate)
"""
from __future__ import annotations

from collections import OrderedDict

from torch.utils.data import Dataset

from vidar_world.clip import Clip
from vidar_world.world.config import WorldConfig
from vidar_world.world.synthtown import SynthTown

# Town seeds: train [0, 1e6), val [1e6, 2e6), test [2e6, 3e6).
SPLIT_SEED_BASE = {"train": 0, "val": 1_000_000, "test": 2_000_000}
SPLIT_SEED_SPAN = 1_000_000
TOWN_LRU = 4


def split_seed(split: str, item: int, clips_per_town: int) -> tuple[int, int]:
    """Dataset item of a split -> (town seed, clip index within that town)."""
    if split not in SPLIT_SEED_BASE:
        raise ValueError(f"split must be one of {sorted(SPLIT_SEED_BASE)}, got {split!r}")
    town = item // clips_per_town
    if town >= SPLIT_SEED_SPAN:
        raise ValueError(f"{split}: item {item} needs more than {SPLIT_SEED_SPAN} towns")
    return SPLIT_SEED_BASE[split] + town, item % clips_per_town


class SynthTownDataset(Dataset):
    def __init__(self, split: str, num_clips: int, config: WorldConfig | None = None, cache_dir: str | None = None):
        if split not in SPLIT_SEED_BASE:
            raise ValueError(f"SynthTownDataset: split must be one of {sorted(SPLIT_SEED_BASE)}, got {split!r}")
        if isinstance(num_clips, bool) or not isinstance(num_clips, int) or num_clips < 0:
            raise ValueError(f"SynthTownDataset: num_clips must be an integer >= 0, got {num_clips!r}")
        self.split, self.num_clips = split, num_clips
        self.config = config if config is not None else WorldConfig()
        if not isinstance(self.config, WorldConfig):
            raise ValueError(f"SynthTownDataset: config must be a WorldConfig, got {type(self.config).__name__}")
        self.cache = None
        if cache_dir is not None:
            from vidar_world.data.cache import ClipCache

            self.cache = ClipCache(cache_dir, self.config)
        self._towns: OrderedDict[int, SynthTown] = OrderedDict()

    def __len__(self) -> int:
        return self.num_clips

    def town(self, seed: int) -> SynthTown:
        """The built town of `seed`, from the LRU (built on a miss)."""
        if seed in self._towns:
            self._towns.move_to_end(seed)
            return self._towns[seed]
        t = SynthTown(seed, self.config)
        self._towns[seed] = t
        while len(self._towns) > TOWN_LRU:
            self._towns.popitem(last=False)
        return t

    def locate(self, item: int) -> tuple[int, int]:
        """Item -> (town seed, clip index)."""
        return split_seed(self.split, item, self.config.clips_per_town)

    def __getitem__(self, item: int) -> Clip:
        if not isinstance(item, int):
            item = int(item)
        if item < 0:
            item += self.num_clips
        if not 0 <= item < self.num_clips:
            raise IndexError(f"SynthTownDataset({self.split!r}): index {item} out of range [0, {self.num_clips})")
        seed, index = self.locate(item)
        if self.cache is not None:
            return self.cache.get(seed, index, lambda: self.town(seed).clip(index))
        return self.town(seed).clip(index)

    def __getstate__(self):
        # DataLoader workers get the recipe, not the built towns (embree scenes do not pickle)
        state = self.__dict__.copy()
        state["_towns"] = OrderedDict()
        return state

"""`vidar-world make-cache`: pre-render SynthTown clips of a split into the on-disk cache."""
from __future__ import annotations

from vidar_world.data.dataset import SynthTownDataset
from vidar_world.world.config import load_world_config


def add_arguments(parser) -> None:
    parser.add_argument("--split", default="train", choices=["train", "val", "test"])
    parser.add_argument("--num-clips", type=int, default=64, help="clips 0..N-1 of the split")
    parser.add_argument("--cache-dir", default="cache", help="cache root folder")
    parser.add_argument("--config", default=None, help="JSON file or inline JSON of WorldConfig overrides")


def run(args) -> int:
    from tqdm import tqdm

    if args.num_clips < 0:
        raise ValueError(f"--num-clips must be >= 0, got {args.num_clips}")
    cfg = load_world_config(args.config)
    ds = SynthTownDataset(args.split, args.num_clips, cfg, cache_dir=args.cache_dir)
    for i in tqdm(range(len(ds)), desc=f"make-cache {args.split}", unit="clip"):
        ds[i]
    size = sum(f.stat().st_size for f in ds.cache.dir.glob("*.npz"))
    print(f"{len(ds)} clips of split {args.split!r} in {ds.cache.dir} ({size / 1e6:.1f} MB in that folder)")
    return 0

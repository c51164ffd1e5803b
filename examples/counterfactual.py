"""Left / straight / right: three imagined 3 s futures from one SynthTown history.

    python examples/counterfactual.py                        # the shipped default model
    python examples/counterfactual.py --checkpoint runs/cpu/last.pt --out out/cf
    python examples/counterfactual.py --tiny                 # random tiny model, small rig: a smoke test
    python examples/counterfactual.py --rerun spawn          # stream to a live viewer instead of a file

Writes counterfactual.png (BEV of the three branches, imagined over true, ego
paths drawn; x forward = up, y left = left), counterfactual.rrd (open it with
`rerun out/cf/counterfactual.rrd`) and cd.md, and prints the per-step squared
Chamfer distance of each branch against SynthTown's true future under the
same actions. `vidar-world demo` runs the same logic on the shipped model.
"""
from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    from vidar_world.demo import add_common_arguments

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_arguments(p)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", default=None, help="a checkpoint (default: the shipped vidar_world/assets/vidar_default.pt)")
    src.add_argument("--tiny", action="store_true", help="a random tiny model and a small LiDAR rig (seconds; for tests)")
    p.add_argument("--lidar", type=int, nargs=2, default=None, metavar=("BEAMS", "AZIMUTHS"),
                   help="override the LiDAR rig size, e.g. --lidar 16 256")
    p.add_argument("--clips", type=int, default=0, metavar="N",
                   help="also score clips 0..N-1: is each imagined branch closest to its own true future?")
    p.set_defaults(out="out/counterfactual")
    return p


def tiny_model(seed: int = 0):
    """A random `ViDAR` of the "tiny" preset (what the tests use)."""
    import torch

    from vidar_world.model.config import preset
    from vidar_world.model.vidar import ViDAR

    torch.manual_seed(seed)
    return ViDAR(preset("tiny")).eval()


def main(argv: list[str] | None = None):
    args = build_parser().parse_args(argv)
    from vidar_world.checkpoints import DEFAULT_CHECKPOINT
    from vidar_world.demo import load_model_or_explain, run_counterfactual, world_config_of_checkpoint, world_for_model

    model = tiny_model() if args.tiny else load_model_or_explain(args.checkpoint)
    if model is None:
        return None
    trained_on = None if args.tiny else world_config_of_checkpoint(args.checkpoint or DEFAULT_CHECKPOINT)
    world = world_for_model(model, args.seed, lidar=args.lidar or ((16, 128) if args.tiny else None), config=trained_on)
    from vidar_world.demo import pick_clip

    index = pick_clip(world, yaw_step=args.yaw_step, speed=args.speed) if args.index is None else args.index
    clip = world.clip(index)
    name = "random tiny model" if args.tiny else (args.checkpoint or "shipped default")
    result = run_counterfactual(
        model, world, clip, args.out, yaw_step=args.yaw_step, speed=args.speed, rerun_sink=args.rerun,
        rerun_url=args.rerun_url, color_by=args.color_by, log_occupancy=args.occupancy,
        title=f"{name}: town {world.seed} clip {index}; imagined (top) vs SynthTown truth (bottom); x forward = up, y left = left",
    )
    if args.clips > 0:
        from vidar_world.demo import action_following

        table, wins, total = action_following(model, world, range(args.clips), yaw_step=args.yaw_step, speed=args.speed)
        print(f"\nDoes each imagined branch match its own true future best? (town {world.seed}, mean CD over 6 steps)\n")
        print(table)
    return result


if __name__ == "__main__":
    sys.exit(0 if main() is not None else 1)

"""`vidar-world <command> ...`: one console entry point, one module per command.

Each command module defines `add_arguments(parser)` and `run(args) -> int | None`.
Modules are imported only when their command runs, so `vidar-world --help`
stays fast and one broken command cannot break the others.
"""
from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("vidar_world.demo", "the main job: left/straight/right imagined futures on the embedded default"),
    "world-demo": ("vidar_world.world.demo", "render a SynthTown clip and write a PNG contact sheet"),
    "make-cache": ("vidar_world.data.cache", "pre-render SynthTown clips into the on-disk cache"),
    "train": ("vidar_world.train", "train a ViDAR model (CPU, or torchrun for DDP)"),
    "evaluate": ("vidar_world.evaluate", "Table-1 style Chamfer evaluation against baselines"),
    "export-nuscenes": ("vidar_world.data.nuscenes_writer", "export SynthTown clips in the nuScenes folder layout"),
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    rows = "\n".join(f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items())
    return f"usage: vidar-world <command> [options]\n\ncommands:\n{rows}\n\n`vidar-world <command> --help` for a command's options."


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"vidar-world: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"vidar-world {name}", description=COMMANDS[name][1])
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())

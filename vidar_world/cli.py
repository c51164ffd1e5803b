"""`vidar-world <command> ...`: one console entry point, one module per command.

Each command module defines `add_arguments(parser)` and `run(args) -> int | None`.
Modules are imported only when their command runs, so `vidar-world --help`
stays fast and one broken command cannot break the others.

Bad input (a `ValueError`, or a missing / already existing file) prints one
line, `vidar-world: error: ...`, and exits 2; `--debug` (before or after the
command) or `VIDAR_WORLD_DEBUG=1` shows the full traceback instead.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

DEBUG_ENV = "VIDAR_WORLD_DEBUG"
# what a user's bad input raises; anything else is a bug and keeps its traceback
USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError)

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("vidar_world.demo", "the main job: left/straight/right imagined futures on the embedded default"),
    "world-demo": ("vidar_world.world.demo", "render a SynthTown clip and write a PNG contact sheet"),
    "make-cache": ("vidar_world.data.make_cache", "pre-render SynthTown clips into the on-disk cache"),
    "train": ("vidar_world.train", "train a ViDAR model (CPU, or torchrun for DDP)"),
    "evaluate": ("vidar_world.evaluate", "Table-1 style Chamfer evaluation against baselines"),
    "export-nuscenes": ("vidar_world.data.nuscenes_writer", "export SynthTown clips in the nuScenes folder layout"),
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    rows = "\n".join(f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items())
    return (f"usage: vidar-world [--debug] <command> [options]\n\ncommands:\n{rows}\n\n"
            f"`vidar-world <command> --help` for a command's options; --debug (or {DEBUG_ENV}=1): full tracebacks.")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = os.environ.get(DEBUG_ENV, "").strip().lower() not in ("", "0", "false", "no")
    while argv and argv[0] == "--debug":
        debug = True
        argv = argv[1:]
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
    try:
        parser.add_argument("--debug", action="store_true", dest="_cli_debug",
                            help=f"show the full traceback of an error (also {DEBUG_ENV}=1)")
    except argparse.ArgumentError:  # the command has its own --debug: only the form before the command then
        pass
    args = parser.parse_args(rest)
    debug = debug or bool(getattr(args, "_cli_debug", False))
    if hasattr(args, "_cli_debug"):
        del args._cli_debug
    try:
        return int(module.run(args) or 0)
    except USER_ERRORS as e:
        if debug:
            raise
        msg = " ".join(str(e).split()) or type(e).__name__
        print(f"vidar-world: error: {msg} (--debug or {DEBUG_ENV}=1 for the traceback)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

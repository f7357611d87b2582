"""The ``colloc`` command: a thin dispatcher; each subcommand lives with the code it runs."""

from __future__ import annotations

import importlib
import os
import sys

from colloc import __version__
from colloc.base import progress
from colloc.base.errors import CollocError

# subcommand -> (module, one-line help). Each module has main(argv: list[str]) -> int.
COMMANDS = {
    "track": ("colloc.apps.track", "track colour-pair landmarks in a video or camera"),
    "bench": ("colloc.apps.bench", "run a benchmark and print its table (tracker, fusion, ...)"),
    "emulate": ("colloc.drivers.emulate", "run a device emulator (xl430) on a pseudo-terminal"),
    "characterize": ("colloc.experiments.characterize", "measure a sensor's noise table"),
    "eval": ("colloc.experiments.evaluate", "evaluate fusion on a dataset (mrclam)"),
    "sim": ("colloc.apps.sim", "run a simulated scenario end to end"),
    "replay": ("colloc.hub.replay", "re-run fusion on a recorded tlog"),
    "colours": ("colloc.apps.colour_calibration",
                "list named colours; fit HSV ranges from a frame"),
    "calibrate-pose": ("colloc.apps.pose_calibration",
                       "a unit pose from a landmark at known spots"),
    "key": ("colloc.mavlink.keys", "generate a swarm key file or print its fingerprint"),
    "demo": ("colloc.apps.demo", "the main job: a simulated swarm over signed MAVLink"),
}


def _usage() -> str:
    lines = ["usage: colloc COMMAND [options]", "", "commands:"]
    width = max(map(len, COMMANDS))
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    lines += ["", "colloc COMMAND --help for a command's options; colloc --version",
              "(COLLOC_TRACEBACK=1 shows the traceback behind an error message)"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(sys.argv[1:] if argv is None else argv)
    except BrokenPipeError:  # output piped into `head` and the like: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def os_error_message(exc: OSError) -> str:
    """A file-system error as one line that names the path and what to do about it."""
    path = exc.filename
    if path is None:
        return str(exc)
    if isinstance(exc, FileExistsError):
        return f"{path} already exists and is in the way (give a new name or an existing folder)"
    if isinstance(exc, FileNotFoundError):
        parent = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(parent):
            return f"cannot create or open {path}: folder {parent} does not exist"
        return f"{path}: no such file"
    if isinstance(exc, NotADirectoryError):
        return f"{path}: a part of this path is a file, not a folder"
    return f"{path}: {exc.strerror}"


def _main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    if argv[0] in ("-V", "--version"):
        print(f"colloc {__version__}")
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"colloc: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    debug = os.environ.get("COLLOC_TRACEBACK") == "1"
    try:
        with progress.bar(f"colloc {name}", enabled=progress.wanted(rest)):
            return int(module.main(rest) or 0)
    except CollocError as exc:
        if debug:
            raise
        print(f"colloc {name}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # a path the user gave: a message, not a traceback
        if debug or isinstance(exc, BrokenPipeError):
            raise
        print(f"colloc {name}: {type(exc).__name__}: {os_error_message(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())

"""The ``colloc`` command: a thin dispatcher; each subcommand lives with the code it runs."""

from __future__ import annotations

import importlib
import os
import sys

from colloc.errors import CollocError

# subcommand -> (module, one-line help). Each module has main(argv: list[str]) -> int.
COMMANDS = {
    "track": ("colloc.tracker.cli", "track colour-pair landmarks in a video or camera"),
    "bench": ("colloc.bench_cli", "run a benchmark and print its table (tracker, fusion, ...)"),
    "emulate": ("colloc.drivers.emulate", "run a device emulator (xl430) on a pseudo-terminal"),
    "characterize": ("colloc.drivers.characterize", "measure a sensor's noise table"),
    "eval": ("colloc.fusion.evaluate", "evaluate fusion on a dataset (mrclam)"),
    "sim": ("colloc.sim.cli", "run a simulated scenario end to end"),
    "replay": ("colloc.mavlink.replay", "re-run fusion on a recorded tlog"),
    "colours": ("colloc.colour_calibration", "list named colours; fit HSV ranges from a frame"),
    "calibrate-pose": ("colloc.pose_calibration", "a unit pose from a landmark at known spots"),
    "key": ("colloc.mavlink.keys", "generate a swarm key file or print its fingerprint"),
    "demo": ("colloc.demo", "the main job: a simulated swarm over signed MAVLink"),
}


def _usage() -> str:
    lines = ["usage: colloc COMMAND [options]", "", "commands:"]
    width = max(map(len, COMMANDS))
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    lines += ["", "colloc COMMAND --help for a command's options"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(sys.argv[1:] if argv is None else argv)
    except BrokenPipeError:  # output piped into `head` and the like: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def _main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"colloc: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    try:
        return int(module.main(rest) or 0)
    except CollocError as exc:
        print(f"colloc {name}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())

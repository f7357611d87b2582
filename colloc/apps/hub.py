"""``colloc-hub [--config swarm.toml]``: listen to every unit, fuse, stream each robot's pose.

The command line of the fusion node (colloc.hub.node.Hub) with its optional outputs
(``--ros2``, ``--view``, ``--record``: colloc.apps.hub_extras); ``colloc-ros2`` is
``colloc-hub --ros2`` under its own name.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from colloc.base.errors import CollocError, ConfigError
from colloc.hub import swarm
from colloc.hub.node import Hub
from colloc.mavlink.keys import load_key


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="colloc-hub", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", required=True,
                        help="swarm.toml: anchors, units, autopilot links "
                             "(docs/swarm.example.toml)")
    parser.add_argument("--listen", help="override [swarm] listen (udpin:HOST:PORT)")
    parser.add_argument("--tlog", help="override [swarm] tlog")
    parser.add_argument("--key-file", help="override [swarm] key_file")
    parser.add_argument("--duration", type=float, help="stop after this many seconds")
    parser.add_argument("--quiet", action="store_true", help="no status lines")
    from colloc.apps import hub_extras  # --ros2, --view, --record: optional outputs

    hub_extras.add_arguments(parser)
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        hub = _build(args)
    except CollocError as exc:
        print(f"colloc-hub: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    try:
        extras = hub_extras.attach(hub, args)
    except CollocError as exc:
        hub.close()
        print(f"colloc-hub: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    try:
        try:
            hub_extras.run(hub, extras, args.duration)
        except KeyboardInterrupt:
            pass
        hub.finish()  # Ctrl-C (the demo's stop) ends the run; the last counts still print
    except KeyboardInterrupt:
        pass
    finally:
        hub_extras.close(extras)
        hub.close()
    return 0


def _build(args) -> Hub:
    cfg = swarm.load(args.config)
    if args.listen:
        cfg.listen = args.listen
    if args.key_file:
        cfg.key_file = args.key_file
    if not cfg.unit_ids:
        raise ConfigError("no units: give a swarm.toml with [[unit]] / [[anchor]] tables")
    tlog = args.tlog or cfg.tlog
    if tlog and not Path(tlog).resolve().parent.is_dir():
        raise ConfigError(f"tlog {tlog}: folder {Path(tlog).resolve().parent} does not exist")
    key = load_key(cfg.key_file) if cfg.key_file else None
    if key is None:
        print("colloc-hub: no key_file: accepting UNSIGNED observations", file=sys.stderr)
    hub = Hub(cfg, key=key, out=None if args.quiet else sys.stdout, tlog_path=args.tlog)
    lst = hub.listener
    if lst.rcvbuf_bytes < lst.rcvbuf_requested:  # Linux reports twice what it keeps
        print(f"colloc-hub: UDP receive buffer {lst.rcvbuf_bytes // 2048} kB, asked for "
              f"{lst.rcvbuf_requested // 1024} kB: a burst past it is dropped by the kernel "
              f"(counted, status line 'kernel'); raise net.core.rmem_max", file=sys.stderr)
    return hub


def ros2_main(argv: list[str] | None = None) -> int:
    """``colloc-ros2``: ``colloc-hub --ros2`` under its own name."""
    argv = sys.argv[1:] if argv is None else argv
    return main(["--ros2", *argv])


if __name__ == "__main__":
    sys.exit(main())

"""Optional outputs of ``colloc-hub``: ``--ros2`` (colloc.ros2) and ``--view`` / ``--record``
(colloc.view). Each wraps the running Hub and is polled after every turn of its loop; the hub
itself imports neither rclpy nor rerun."""

from __future__ import annotations

import sys
import time


def add_arguments(parser) -> None:
    parser.add_argument("--ros2", action="store_true",
                        help="also publish to ROS 2 (pip install 'colloc[ros2]'; docs/ros2.md)")
    parser.add_argument("--view", nargs="?", const="9090", metavar="PORT|URL",
                        help="live view in the browser (pip install 'colloc[view]'): serve it on "
                             "PORT (default 9090; data on PORT+1) and print the URL, or send it "
                             "to a running Rerun server at URL (as it prints it: "
                             "rerun+http://HOST:PORT/...)")
    parser.add_argument("--record", metavar="FILE.rrd",
                        help="save the live view as a Rerun recording (open it later with "
                             "`rerun FILE.rrd`)")
    parser.add_argument("--sim-truth", metavar="SCENARIO",
                        help="simulation only: also draw the scenario's true poses in the view")
    parser.add_argument("--sim-seed", type=int, default=0, help="the simulation's seed")


def attach(hub, args, out=sys.stderr) -> list:
    """The extras the arguments ask for (ConfigError when one cannot start)."""
    extras = []
    try:
        if getattr(args, "ros2", False):
            from colloc.ros2 import layout
            from colloc.ros2.node import Ros2Bridge

            extras.append(Ros2Bridge(hub, layout.load(args.config), out=out))
        if getattr(args, "view", None) or getattr(args, "record", None):
            from colloc.view.live import LiveView

            extras.append(LiveView.from_args(hub, args, out=out))
    except BaseException:
        close(extras)
        raise
    return extras


def run(hub, extras: list, duration_s: float | None) -> None:
    if not extras:
        hub.run(duration_s)
        return
    end = None if duration_s is None else time.monotonic() + duration_s
    while end is None or time.monotonic() < end:
        hub.step()
        for extra in extras:
            extra.poll()


def close(extras: list) -> None:
    for extra in reversed(extras):
        try:
            extra.close()
        except Exception as exc:  # closing one must not keep the others (or the hub) open
            print(f"colloc-hub: closing {type(extra).__name__}: {exc}", file=sys.stderr)

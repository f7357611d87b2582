"""What --ros2 and --view cost the hub: the same hub, fed the same observations, with each in
turn (plain, --ros2, --view, repeated), the pose frames its autopilot link delivers over the last
15 s and the hub process's CPU time over the whole run (start-up imports included).

    .venv/bin/python bench/hub_extras_ab.py [--seconds 25] [--rounds 2]

Two robots streamed at 30 Hz (heartbeats included, about 62 frames/s are expected), two anchors
sighting them at 50 Hz each, signed, on loopback. Needs the ros2 and view extras.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from colloc.base.types import Observation
from colloc.transport.bus import ObservationPublisher

KEY = bytes(range(32))
ROBOTS = {3: (2.0, 1.5), 4: (1.0, 2.0)}
ANCHORS = {1: (0.0, 0.0, 0.0), 2: (4.0, 0.0, math.pi / 2)}


def _free(kind=socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config(folder: Path, listen: int, autopilot: int) -> Path:
    lines = ["[swarm]", f'listen = "udpin:127.0.0.1:{listen}"', 'key_file = "swarm.key"',
             "status_period_s = 0", ""]
    for uid in ROBOTS:
        lines += ["[[unit]]", f"id = {uid}", f'autopilot = "udpout:127.0.0.1:{autopilot}"',
                  "rate_hz = 30.0", ""]
    for uid, (x, y, phi) in ANCHORS.items():
        lines += ["[[anchor]]", f"id = {uid}", f"x_m = {x}", f"y_m = {y}", f"phi_rad = {phi}", ""]
    (folder / "swarm.key").write_text(KEY.hex())
    path = folder / "swarm.toml"
    path.write_text("\n".join(lines))
    return path


def run(extra: str, seconds: float, folder: Path) -> tuple[float, float]:
    """(pose frames/s over the last 15 s, hub CPU seconds)."""
    listen, autopilot = _free(), _free()
    config = _config(folder, listen, autopilot)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", autopilot))
    sink.settimeout(0.01)
    argv = [sys.executable, "-m", "colloc.hub.node", "--config", str(config), "--quiet",
            "--duration", str(seconds + 5)]
    if extra == "--view":
        argv += ["--view", str(_free(socket.SOCK_STREAM))]
    elif extra == "--ros2":
        argv += ["--ros2"]
    hub = subprocess.Popen(argv, cwd=folder, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    pubs = {uid: ObservationPublisher([f"udpout:127.0.0.1:{listen}"], KEY, system_id=uid)
            for uid in ANCHORS}
    end = time.monotonic() + seconds
    frames, next_send = 0, 0.0
    try:
        while time.monotonic() < end:
            now = time.monotonic()
            if now >= next_send:
                next_send = now + 0.02
                t_us = time.time_ns() // 1000
                for aid, (ax, ay, aphi) in ANCHORS.items():
                    for rid, (x, y) in ROBOTS.items():
                        bearing = math.remainder(math.atan2(y - ay, x - ax) - aphi, 2 * math.pi)
                        pubs[aid].send(Observation(aid, rid, t_us, math.hypot(x - ax, y - ay),
                                                   bearing, 1e-4, 1e-5))
            try:
                sink.recv(4096)
            except TimeoutError:
                continue
            if now > end - 15.0:  # well after start-up
                frames += 1
    finally:
        for p in pubs.values():
            p.close()
        sink.close()
        hub.send_signal(signal.SIGINT)
        _, _, usage = os.wait4(hub.pid, 0)
        hub.returncode = 0
    return frames / 15.0, usage.ru_utime + usage.ru_stime


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=25.0)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args(argv)
    if args.seconds < 16:
        parser.error("--seconds must be at least 16 (the rate is taken over the last 15 s)")
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.rounds):
            for extra in ("plain", "--ros2", "--view"):
                rate, cpu = run(extra, args.seconds, Path(tmp))
                print(f"{extra:>7}: {rate:5.1f} pose frames/s, hub CPU {cpu:4.1f} s over "
                      f"{args.seconds + 2:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

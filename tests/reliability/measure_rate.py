"""How many genuine observations per second the hub fuses before it falls behind (a figure for
docs/reliability.md, not a test: run it by hand on a quiet machine).

``.venv/bin/python tests/reliability/measure_rate.py [RATE ...]`` — for each RATE, another
process sends 3 s of signed observations (pre-built, so the sender is not the limit) to a real
hub (real engine, tlog, one robot streamed at 30 Hz); prints what the hub fused, what the kernel
dropped, and the pose rate it kept.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SEND = r"""
import socket, sys, time
port, rate, path = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
data = open(path, "rb").read()
frames, i = [], 0
while i < len(data):
    n = int.from_bytes(data[i:i + 2], "big"); frames.append(data[i + 2:i + 2 + n]); i += 2 + n
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
t0 = time.monotonic()
k = 0
while k < len(frames):  # what is due every millisecond, sleeping in between (no busy wait)
    due = min(len(frames), int((time.monotonic() - t0) * rate) + 1)
    while k < due:
        s.sendto(frames[k], ("127.0.0.1", port))
        k += 1
    time.sleep(0.001)
elapsed = time.monotonic() - t0
time.sleep(max(0.0, t0 + float(sys.argv[4]) - time.monotonic()))  # the baseline (rate 0)
print(elapsed)
"""


def measure(rate: float, seconds: float = 3.0) -> dict:
    from colloc.base.types import Observation
    from colloc.hub import swarm
    from colloc.hub.node import Hub
    from colloc.transport.bus import ObservationListener, ObservationPublisher

    key = bytes(range(32))
    tmp = Path(tempfile.mkdtemp())
    (tmp / "swarm.key").write_text(key.hex())
    (tmp / "swarm.key").chmod(0o600)
    ap = ObservationListener("udpin:127.0.0.1:0", None)
    cfg = swarm.from_dict({
        "swarm": {"listen": "udpin:127.0.0.1:0", "status_period_s": 0.0},
        "unit": [{"id": 2, "autopilot": f"udpout:127.0.0.1:{ap.port}", "rate_hz": 30.0}],
        "anchor": [{"id": 1, "x_m": 1.0, "y_m": 1.0, "phi_rad": 0.0}]})
    hub = Hub(cfg, key=key, out=None, tlog_path=str(tmp / "hub.tlog"))
    pub = ObservationPublisher(["udpout:127.0.0.1:9"], key, system_id=1)
    n = int(rate * seconds)
    t0 = time.time_ns() // 1000 + 2_000_000  # capture times as they will be when sent
    frames = [pub.encode(Observation(1, 2, t0 + int(k * 1e6 / rate), 5.0, math.atan2(4, 3),
                                     1e-4, 1e-5)) for k in range(n)]
    path = tmp / "frames.bin"
    path.write_bytes(b"".join(len(f).to_bytes(2, "big") + f for f in frames))
    while time.time_ns() // 1000 < t0 - 300_000:
        hub.step(0.01)
    sender = subprocess.Popen([sys.executable, "-c", SEND, str(hub.listener.port),
                               str(max(rate, 1.0)),
                               str(path), str(seconds)], stdout=subprocess.PIPE, text=True)
    poses, first = 0, None  # counted from the first pose (the first fix starts the stream)
    while sender.poll() is None:
        hub.step()
        ap.poll()
        n_odo = sum(m.get_type() == "ODOMETRY" for m in ap.messages)
        if n_odo and first is None:
            first, n_odo = time.monotonic(), n_odo - 1
        poses += n_odo
    sent_s = float(sender.stdout.read() or 1.0)
    busy_end = time.monotonic()
    for _ in range(2000):  # drain what is queued
        before = sum(hub.listener.counters.values())
        hub.step(0.01)
        if sum(hub.listener.counters.values()) == before:
            break
    drain_s = time.monotonic() - busy_end
    kernel = hub.listener.kernel_drops()
    hub.close()
    ap.close()
    c = hub.listener.counters
    return {"rate_sent": round(n / sent_s) if n else 0, "fused": c["accepted"], "sent": n,
            "kernel_drops": kernel, "drain_s": round(drain_s, 2),
            "pose_rate_hz": round(poses / (busy_end - first), 1) if first else 0.0}


def main(argv: list[str]) -> int:
    for rate in [float(r) for r in argv] or [2000.0, 5000.0, 10000.0]:
        print(json.dumps({"rate": rate, **measure(rate)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""The hub under a bounded hostile traffic mix on loopback (issue 15).

A real hub (real FusionEngine, tlog, two robots streamed to two autopilot sinks at 30 Hz) takes
genuine observations from an anchor while another process sends every kind of bad datagram of
``hostile_traffic.MIX`` for ATTACK_S seconds. Asserted: the hub never raises; no non-finite
pose reaches an autopilot; each robot's pose rate stays within 5 % of 30 Hz; every hostile
datagram is counted under its reason (the kernel's drops included); every genuine observation
is fused; ``colloc replay`` of the tlog is bit-identical. The figures go to docs/reliability.md.
"""

from __future__ import annotations

import json
import math
import os
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from colloc.base.types import Observation
from colloc.hub import replay, swarm
from colloc.hub.node import Hub
from colloc.transport.bus import ObservationListener, ObservationPublisher

HERE = Path(__file__).resolve().parent
ATTACK_S = float(os.environ.get("COLLOC_RELIABILITY_S", "6"))
RATE_HZ = 30.0
TRUTH = {2: (4.0, 5.0), 3: (-2.0, 3.0)}

CONFIG = """
[swarm]
listen = "udpin:127.0.0.1:{listen}"
key_file = "swarm.key"
tlog = "hub.tlog"
status_period_s = 0.0

[[unit]]
id = 2
autopilot = "udpout:127.0.0.1:{ap2}"
rate_hz = {rate}
messages = ["odometry", "vision_position_estimate"]

[[unit]]
id = 3
autopilot = "udpout:127.0.0.1:{ap3}"
rate_hz = {rate}

[[anchor]]
id = 1
x_m = 1.0
y_m = 1.0
phi_rad = 0.0
"""


def _port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sighting(target: int) -> Observation:
    x, y = TRUTH[target]
    dx, dy = x - 1.0, y - 1.0
    return Observation(1, target, time.time_ns() // 1000, math.hypot(dx, dy),
                       math.atan2(dy, dx), 1e-4, 1e-5)


class Sink(threading.Thread):
    """An autopilot: receives the pose stream, keeps each message's arrival time."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.listener = ObservationListener(f"udpin:127.0.0.1:{port}", None)
        self.poses: list[tuple[float, object]] = []
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.is_set():
            self.listener.poll(0.02)
            now = time.monotonic()
            self.poses += [(now, m) for m in self.listener.messages
                           if m.get_type() in ("ODOMETRY", "VISION_POSITION_ESTIMATE")]

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=5.0)
        self.listener.close()


def _finite(m) -> bool:
    values = (m.x, m.y, m.z, *m.q) if m.get_type() == "ODOMETRY" else (m.x, m.y, m.z, m.yaw)
    return all(math.isfinite(v) for v in values)


@pytest.mark.timeout(120)
def test_hub_under_the_hostile_mix(tmp_path):
    key = bytes(range(32))
    (tmp_path / "swarm.key").write_text(key.hex())
    (tmp_path / "swarm.key").chmod(0o600)
    ports = {"listen": _port(), "ap2": _port(), "ap3": _port()}
    (tmp_path / "swarm.toml").write_text(CONFIG.format(rate=RATE_HZ, **ports))
    cfg = swarm.load(tmp_path / "swarm.toml")
    hub = Hub(cfg, key=key, out=None)
    sinks = {2: Sink(ports["ap2"]), 3: Sink(ports["ap3"])}
    for s in sinks.values():
        s.start()
    pub = ObservationPublisher([f"udpout:127.0.0.1:{ports['listen']}"], key, system_id=1)
    genuine = [0]
    captured: list[bytes] = []
    halt = threading.Event()

    def feed():  # the anchor sees both robots, 20 Hz each
        while not halt.wait(0.025):
            for target in (2, 3):
                frame = pub.encode(_sighting(target))
                pub._send_frame(frame)
                genuine[0] += 1
                if len(captured) < 200:
                    captured.append(frame)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        warm_end = time.monotonic() + 1.5
        while time.monotonic() < warm_end:
            hub.step()
        assert len(captured) >= 40
        cap_file = tmp_path / "captured.bin"
        cap_file.write_bytes(b"".join(struct.pack(">H", len(f)) + f for f in captured))
        out_json = tmp_path / "attack.json"
        attacker = subprocess.Popen(
            [sys.executable, str(HERE / "hostile_traffic.py"), str(ports["listen"]), key.hex(),
             str(cap_file), str(ATTACK_S), str(out_json)], stderr=subprocess.PIPE,
            # it stands for another machine: on this (small, shared) host it must not take the
            # hub's share of the CPU, or the test measures the scheduler, not the hub
            preexec_fn=lambda: os.nice(10))
        t_start = time.monotonic()
        while attacker.poll() is None:
            hub.step()
        t_end = time.monotonic()
        assert attacker.returncode == 0, attacker.stderr.read().decode()[-2000:]
        attacker.stderr.close()
        settle = time.monotonic() + 0.5
        while time.monotonic() < settle:
            hub.step()
    finally:
        halt.set()
        feeder.join(timeout=5.0)
        pub.close()
        hub.finish()
        hub.close()
        for s in sinks.values():
            s.stop()

    attack = json.loads(out_json.read_text())
    sent = attack["sent"]
    c = hub.listener.counters
    kernel = hub.listener.kernel_drops() or 0

    # no non-finite pose out; each robot's rate within 5 % while under attack (the attacker's
    # whole life, its start-up included, less a margin at each end for the sinks' polling)
    rates = {}
    for uid, sink in sinks.items():
        assert sink.poses and all(_finite(m) for _t, m in sink.poses)
        window = [t for t, m in sink.poses if m.get_type() == "ODOMETRY"
                  and t_start + 0.2 <= t <= t_end - 0.2]
        rates[uid] = len(window) / (t_end - t_start - 0.4)
    assert all(abs(r - RATE_HZ) <= 0.05 * RATE_HZ for r in rates.values()), rates
    assert hub.withheld() == 0 and hub.fusion_errors == 0

    # every hostile datagram counted by its reason
    expected: dict[str, int] = {}
    for kind, (_rate, counter, per) in attack["mix"].items():
        if counter == "bad_signature+oversize":
            expected["oversize"] = expected.get("oversize", 0) + sent[kind]
            expected["bad_signature"] = expected.get("bad_signature", 0) + 64 * sent[kind]
            assert per == 65
        else:
            expected[counter] = expected.get(counter, 0) + per * sent[kind]
    got = {k: c[k] for k in expected}
    # a truncated frame's tail bytes may hold a 0xFE and a small length: a MAVLink 1 "frame"
    # that is split out and ignored, and any junk after it one more malformed run
    embedded = got["ignored_type"] - expected["ignored_type"]
    junk_after = got["malformed"] - expected["malformed"]
    assert 0 <= junk_after <= embedded <= sent["truncated"] // 20
    expected["ignored_type"] += embedded
    expected["malformed"] += junk_after
    if kernel == 0:
        assert got == expected, (got, expected)
        assert c["accepted"] == genuine[0]
    else:  # the kernel dropped some (a loaded machine): all still accounted for
        datagrams_seen = sum(c.values()) - 64 * c["oversize"]
        datagrams_sent = sum(sent.values()) + genuine[0]
        assert datagrams_seen + kernel == datagrams_sent
    assert sum(v for k, v in c.items() if k not in ("accepted", "other")) > 10_000

    # replay of the tlog is bit-identical and complete
    record = json.loads((tmp_path / "hub.tlog.json").read_text())
    res = replay.replay(tmp_path / "hub.tlog", record)
    assert res.identical and res.stopped_at_byte is None
    assert res.observations == c["accepted"] and res.poses > 2 * RATE_HZ * ATTACK_S

    figures = {
        "attack_s": round(t_end - t_start, 2), "datagrams_sent": sent,
        "datagrams_per_s": round(sum(sent.values()) / attack["duration_s"]),
        "bytes_per_s": round(attack["bytes"] / attack["duration_s"]), "counters": dict(c),
        "kernel_drops": kernel, "rcvbuf_bytes": hub.listener.rcvbuf_bytes,
        "genuine_observations": genuine[0], "pose_rate_hz": rates,
        "replay": {"observations": res.observations, "estimates": res.outputs,
                   "pose_frames": res.poses, "identical": res.identical},
    }
    out = os.environ.get("COLLOC_RELIABILITY_JSON")
    if out:
        Path(out).write_text(json.dumps(figures, indent=1))


BLAST = r"""
import socket, sys, time
sys.path.insert(0, sys.argv[4])
from hostile_traffic import Mix
port, rate, seconds = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
blob = Mix(bytes(32), [b"x"]).frame("oversize")
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
t0, k = time.monotonic(), 0
while time.monotonic() < t0 + seconds:
    while k < int((time.monotonic() - t0) * rate) + 1:
        s.sendto(blob, ("127.0.0.1", port))
        k += 1
    time.sleep(0.002)
print(k)
"""


@pytest.mark.timeout(60)
def test_200_oversize_fake_signed_datagrams_a_second_keep_the_pose_rate(tmp_path):
    """65 kB datagrams of fake-signed frames at 200/s used to drop the stream to 0.6 Hz."""
    key = bytes(range(32))
    (tmp_path / "swarm.key").write_text(key.hex())
    (tmp_path / "swarm.key").chmod(0o600)
    ports = {"listen": _port(), "ap2": _port(), "ap3": _port()}
    (tmp_path / "swarm.toml").write_text(CONFIG.format(rate=RATE_HZ, **ports))
    hub = Hub(swarm.load(tmp_path / "swarm.toml"), key=key, out=None)
    sinks = {2: Sink(ports["ap2"]), 3: Sink(ports["ap3"])}
    for s in sinks.values():
        s.start()
    pub = ObservationPublisher([f"udpout:127.0.0.1:{ports['listen']}"], key, system_id=1)
    try:
        for _ in range(3):
            for target in (2, 3):
                pub.send(_sighting(target))
            hub.step(0.02)
        blaster = subprocess.Popen([sys.executable, "-c", BLAST, str(ports["listen"]), "200",
                                    "3", str(HERE)], stdout=subprocess.PIPE, text=True,
                                   preexec_fn=lambda: os.nice(10))
        t_start, t_next = time.monotonic(), 0.0
        while blaster.poll() is None:
            if time.monotonic() >= t_next:  # the anchor keeps seeing both robots
                t_next = time.monotonic() + 0.05
                for target in (2, 3):
                    pub.send(_sighting(target))
            hub.step()
        t_end = time.monotonic()
        sent = int(blaster.stdout.read())
        blaster.stdout.close()
        for _ in range(20):
            hub.step(0.01)
    finally:
        pub.close()
        hub.close()
        for s in sinks.values():
            s.stop()
    c = hub.listener.counters
    kernel = hub.listener.kernel_drops() or 0
    assert sent >= 500 and c["oversize"] + kernel == sent
    assert c["bad_signature"] == 64 * c["oversize"] and c["accepted"] > 100
    rates = {uid: sum(1 for t, m in sink.poses if m.get_type() == "ODOMETRY"
                      and t_start + 0.2 <= t <= t_end - 0.2) / (t_end - t_start - 0.4)
             for uid, sink in sinks.items()}
    print(f"200 oversize datagrams/s: {sent} sent, {kernel} kernel drops, pose rate {rates}")
    assert all(abs(r - RATE_HZ) <= 0.05 * RATE_HZ for r in rates.values()), rates

"""Issue 15, time, signing and the data kept: far-future signing timestamps, captured frames
after a restart, capture times far from the receive time, other systems' pose frames, a tlog
per session, a real kill -9, a corrupt byte. All over loopback UDP with the real hub."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mavhelpers import free_udp_port

from colloc.apps.hub import main as hub_main
from colloc.base.types import Observation
from colloc.fusion.engine import FusionEngine
from colloc.hub import replay, swarm
from colloc.hub.node import Hub
from colloc.mavlink import codec
from colloc.mavlink.signing import SignatureVerifier, Verdict, signing_timestamp
from colloc.mavlink.tlog import read_tlog
from colloc.transport.bus import ObservationListener, ObservationPublisher

CONFIG = """
[swarm]
listen = "udpin:127.0.0.1:{listen}"
key_file = "swarm.key"
tlog = "hub.tlog"
status_period_s = 0.0

[fusion]
reorder_lag_s = {lag}

[[unit]]
id = 2
autopilot = "udpout:127.0.0.1:{autopilot}"
rate_hz = 50.0

[[unit]]
id = 3

[[anchor]]
id = 1
x_m = 1.0
y_m = 1.0
phi_rad = 0.0
"""

TRUTH = {2: (4.0, 5.0), 3: (-2.0, 3.0)}


def now_us() -> int:
    return time.time_ns() // 1000


def sighting(target: int, t_us: int | None = None) -> Observation:
    x, y = TRUTH[target]
    dx, dy = x - 1.0, y - 1.0
    return Observation(1, target, now_us() if t_us is None else t_us, math.hypot(dx, dy),
                       math.atan2(dy, dx), 1e-4, 1e-5)


@pytest.fixture
def config(tmp_path, key):
    (tmp_path / "swarm.key").write_text(key.hex())
    (tmp_path / "swarm.key").chmod(0o600)
    ports = {"listen": free_udp_port(), "autopilot": free_udp_port()}

    def write(lag=0.0):
        path = tmp_path / "swarm.toml"
        path.write_text(CONFIG.format(lag=lag, **ports))
        return path

    return tmp_path, ports, write


def spin(hub, seconds, feed=None, period_s=0.02):
    end, t_next = time.monotonic() + seconds, 0.0
    while time.monotonic() < end:
        if feed is not None and time.monotonic() >= t_next:
            t_next = time.monotonic() + period_s
            feed()
        hub.step(max_wait_s=0.005)


def test_a_signing_timestamp_a_year_ahead_locks_nobody_out(config, key):
    tmp, ports, write = config
    hub = Hub(swarm.load(write()), key=key, out=None)
    pub = ObservationPublisher([f"udpout:127.0.0.1:{ports['listen']}"], key, system_id=1)
    attacker = ObservationPublisher([f"udpout:127.0.0.1:{ports['listen']}"], key, system_id=1)
    try:
        # a key holder's (or a broken unit's) frame, correctly signed, a year ahead
        attacker.mav.signing.timestamp = signing_timestamp() + 365 * 86400 * 100_000
        frame = codec.observation_message(attacker.mav, sighting(2))
        attacker._send_frame(bytes(frame.pack(attacker.mav)))  # no wall-clock bump
        spin(hub, 0.3)
        spin(hub, 0.5, lambda: pub.send(sighting(2)))
    finally:
        pub.close()
        attacker.close()
        hub.close()
    c = hub.listener.counters
    assert c["future_timestamp"] == 1 and c["replayed"] == 0 and c["accepted"] > 10
    assert "future_timestamp 1" in hub.bus_line()


def test_captured_frames_stay_refused_after_a_hub_restart(config, key):
    tmp, ports, write = config
    path = write()
    pub = ObservationPublisher(["udpout:127.0.0.1:9"], key, system_id=1)
    captured = [pub.encode(sighting(2)) for _ in range(40)]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    target = ("127.0.0.1", ports["listen"])
    try:
        hub = Hub(swarm.load(path), key=key, out=None)
        for f in captured:
            sock.sendto(f, target)
        spin(hub, 0.3)
        hub.close()  # saves each stream's last timestamp beside the tlog
        assert hub.listener.counters["accepted"] == 40
        state = json.loads((tmp / "hub.tlog.signing").read_text())
        assert state == {"1:1:191": pytest.approx(state["1:1:191"])} and len(state) == 1
        hub2 = Hub(swarm.load(path), key=key, out=None)
        for f in captured:  # the attacker replays what it captured
            sock.sendto(f, target)
        spin(hub2, 0.3)
        pub2 = ObservationPublisher([f"udpout:127.0.0.1:{ports['listen']}"], key, system_id=1)
        spin(hub2, 0.3, lambda: pub2.send(sighting(2)))  # the real unit goes on
        pub2.close()
        hub2.close()
    finally:
        sock.close()
        pub.close()
    assert hub2.listener.counters["replayed"] == 40 and hub2.listener.counters["accepted"] > 5
    assert hub2.tlog.path.endswith("hub-1.tlog")


def test_signing_state_is_saved_about_once_a_period(tmp_path, key):
    state = tmp_path / "s.signing"
    pub = ObservationPublisher(["udpout:127.0.0.1:9"], key, system_id=4)
    v = SignatureVerifier(key, state_path=str(state), save_period_s=0.0)
    assert v.check(pub.encode(sighting(2).__class__(4, 2, now_us(), 3.0, 0.1, 1e-4, 1e-5))) \
        is Verdict.ACCEPT
    v.maybe_save()
    assert json.loads(state.read_text())  # written without a close (a kill -9 keeps it)
    state.write_text("{not json")
    with pytest.raises(Exception, match="signing state"):
        SignatureVerifier(key, state_path=str(state))


def test_capture_time_an_hour_ahead_is_dropped_and_counted(config, key):
    """It used to hold up every later observation (robot 3 never valid again, time_usec
    3,590 s ahead) while the status line said ``fusion rejected 0``."""
    tmp, ports, write = config
    hub = Hub(swarm.load(write(lag=0.0)), key=key, out=None)
    autopilot = ObservationListener(f"udpin:127.0.0.1:{ports['autopilot']}", None)
    pub = ObservationPublisher([f"udpout:127.0.0.1:{ports['listen']}"], key, system_id=1)
    got = []
    try:
        pub.send(sighting(3, now_us() + 3600 * 10**6))
        pub.send(sighting(2, now_us() - 3600 * 10**6))
        n = [0]

        def feed():
            pub.send(sighting(2 + n[0] % 2))
            n[0] += 1

        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            spin(hub, 0.05, feed)
            autopilot.poll()
            got += autopilot.messages
        est3 = hub.engine.estimate(3, now_us())
    finally:
        pub.close()
        hub.close()
        autopilot.close()
    c = hub.listener.counters
    assert c["capture_future"] == 1 and c["capture_stale"] == 1
    assert c["accepted"] == n[0] == hub.engine.counters["accepted"] + \
        hub.engine.counters["initialised"]
    # robot 3 is tracked from the genuine sightings, nothing of it lives an hour ahead
    assert est3 is not None and est3.pose.x_m == pytest.approx(-2.0, abs=0.01)
    assert max(hub.last_fix_us.values()) < now_us() + 10**6
    odo = [m for m in got if m.get_type() == "ODOMETRY"]
    assert odo and all(abs(m.time_usec - now_us()) < 30 * 10**6 for m in odo)
    line = hub.bus_line()
    assert "capture_future 1" in line and "capture_stale 1" in line


def test_other_systems_pose_frames_stay_out_of_the_tlog_and_replay_is_identical(config, key):
    tmp, ports, write = config
    cfg = swarm.load(write())
    hub = Hub(cfg, key=key, out=None)
    pub = ObservationPublisher([f"udpout:127.0.0.1:{ports['listen']}"], key, system_id=1)
    other = ObservationPublisher([f"udpout:127.0.0.1:{ports['listen']}"], key, system_id=2)
    try:
        def feed():
            pub.send(sighting(2))
            # a signed FUSED_POSE claiming to be the hub's record, and an ODOMETRY for robot 2
            other.send_message(other.mav.colloc_fused_pose_encode(
                now_us(), now_us(), 9.0, 9.0, 0.0, [1e-4] * 6, 0.0, 0.0, 2, 0, 1))
            other.send_message(other.mav.odometry_encode(
                now_us(), 1, 12, 9.0, 9.0, 0.0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [0.0] * 21,
                [0.0] * 21, 0, 0, 100))

        spin(hub, 0.8, feed)
    finally:
        pub.close()
        other.close()
        hub.close()
    assert hub.listener.counters["ignored_type"] > 20
    record = json.loads((tmp / "hub.tlog.json").read_text())
    res = replay.replay(tmp / "hub.tlog", record)
    assert res.identical and res.poses > 20 and res.observations > 20 and res.other_frames > 0
    kinds = {(codec.decode(f).get_type(), codec.decode(f).get_srcSystem())
             for _, f in read_tlog(tmp / "hub.tlog")}
    assert ("COLLOC_FUSED_POSE", 2) not in kinds


def _run_hub_once(path, listen_port, key, seconds=0.6):
    pub = ObservationPublisher([f"udpout:127.0.0.1:{listen_port}"], key, system_id=1)
    import threading

    stop = threading.Event()

    def feed():
        while not stop.is_set():
            pub.send(sighting(2))
            time.sleep(0.02)

    t = threading.Thread(target=feed, daemon=True)
    t.start()
    try:
        assert hub_main(["--config", str(path), "--duration", str(seconds), "--quiet"]) == 0
    finally:
        stop.set()
        t.join()
        pub.close()


def test_a_hub_restarted_on_an_existing_tlog_starts_a_new_one(config, key, capsys):
    tmp, ports, write = config
    path = write()
    _run_hub_once(path, ports["listen"], key)
    _run_hub_once(path, ports["listen"], key)
    err = capsys.readouterr().err
    assert "hub.tlog exists: this session's tlog is" in err and "hub-1.tlog" in err
    for name in ("hub.tlog", "hub-1.tlog"):
        assert replay.main([str(tmp / name), "--json"]) == 0
        result = json.loads(capsys.readouterr().out)
        assert result["identical"] and result["observations"] > 5


def test_kill_9_loses_at_most_the_flush_period(tmp_path, key):
    """A real SIGKILL of a hub process: every observation it took more than the flush period
    (200 ms) before the kill is in the tlog. No pose streams: nothing written after the
    observations pushes them out of the file buffer (it used to hold up to 8 kB)."""
    (tmp_path / "swarm.key").write_text(key.hex())
    (tmp_path / "swarm.key").chmod(0o600)
    port = free_udp_port()
    path = tmp_path / "swarm.toml"
    path.write_text(CONFIG.format(lag=0.0, listen=port, autopilot=9).replace(
        'autopilot = "udpout:127.0.0.1:9"\n', ""))
    tlog = tmp_path / "hub.tlog"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "colloc.apps.hub", "--config", str(path),
                             "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env=env, cwd=str(tmp_path))
    pub = ObservationPublisher([f"udpout:127.0.0.1:{port}"], key, system_id=1)
    try:
        deadline = time.monotonic() + 60.0  # the child's imports, on a loaded machine
        while time.monotonic() < deadline and not (tmp_path / "hub.tlog.json").exists():
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.05)
        time.sleep(1.0)  # the sidecar is written just before the hub binds its socket
        sent = [sighting(2, now_us() + i) for i in range(30)]
        for obs in sent:
            pub.send(obs)
            time.sleep(0.01)
        time.sleep(1.5)  # generous: flushed every 200 ms on a quiet machine
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        pub.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    msgs = [codec.decode(f) for _, f in read_tlog(tlog)]
    logged = {m.t_capture_us for m in msgs if m.get_type() == "COLLOC_OBSERVATION"}
    assert {o.t_capture_us for o in sent} <= logged


def test_replay_of_a_corrupt_tlog_replays_what_is_valid_and_says_where_it_stopped(
        config, key, capsys):
    tmp, ports, write = config
    cfg = swarm.load(write())
    engine = FusionEngine(cfg.unit_ids, cfg.anchors, **cfg.fusion)
    hub = Hub(cfg, engine=engine, key=key, out=None)
    pub = ObservationPublisher([f"udpout:127.0.0.1:{ports['listen']}"], key, system_id=1)
    try:
        spin(hub, 0.6, lambda: pub.send(sighting(2)))
    finally:
        pub.close()
        hub.close()
    data = bytearray((tmp / "hub.tlog").read_bytes())
    middle = len(data) // 2
    offsets, i = [], 0
    for _t, f in read_tlog(tmp / "hub.tlog"):
        offsets.append(i)
        i += 8 + len(f)
    cut = next(o for o in offsets if o >= middle)
    data[cut + 8 + 10] ^= 0x55  # one bad byte inside a frame: its CRC fails
    bad = tmp / "bad.tlog"
    bad.write_bytes(bytes(data))
    (tmp / "bad.tlog.json").write_text((tmp / "hub.tlog.json").read_text())
    assert replay.main([str(bad), "--json"]) == 2
    result = json.loads(capsys.readouterr().out)
    assert result["stopped_at_byte"] == cut and result["identical"]
    assert result["bytes_not_replayed"] == len(data) - cut and result["outputs"] > 5
    assert replay.main([str(bad)]) == 2
    assert f"stopped at byte {cut}" in capsys.readouterr().out
    # a truncated tail (a hub killed mid-write) is the same case
    (tmp / "cut.tlog").write_bytes(bytes((tmp / "hub.tlog").read_bytes()[:-5]))
    (tmp / "cut.tlog.json").write_text((tmp / "hub.tlog.json").read_text())
    res = replay.replay(tmp / "cut.tlog", json.loads((tmp / "hub.tlog.json").read_text()))
    assert res.identical and res.stopped_at_byte == offsets[-1]
    assert res.bytes_not_replayed == Path(tmp / "cut.tlog").stat().st_size - offsets[-1]

"""Hostile and faulty input (issue 15): correctly signed frames with values no unit can measure,
bad swarm.toml values, non-finite poses. Every case sends the real frame over loopback UDP or
loads the real file."""

from __future__ import annotations

import io
import math
import socket
import time

import numpy as np
import pytest
from mavhelpers import free_udp_port

from colloc.apps.hub import main as hub_main
from colloc.base.errors import ConfigError
from colloc.base.types import Observation, Pose2, PoseEstimate
from colloc.fusion.engine import FusionEngine
from colloc.hub import swarm
from colloc.hub.node import Hub
from colloc.mavlink import codec, dialect
from colloc.mavlink.signing import setup_signing
from colloc.transport.bus import ObservationListener, ObservationPublisher, pack
from colloc.transport.pose_out import PoseOutConfig, PoseStreamer

CONFIG = """
[swarm]
listen = "udpin:127.0.0.1:{listen}"
key_file = "swarm.key"
tlog = "hub.tlog"
status_period_s = 0.0

[fusion]
reorder_lag_s = 0.0

[[unit]]
id = 2
autopilot = "udpout:127.0.0.1:{autopilot}"
rate_hz = 50.0
{unit_extra}

[[anchor]]
id = 1
x_m = 1.0
y_m = 1.0
phi_rad = 0.0
"""


def raw_observation_frame(mav, t_us, range_m, bearing_rad, var_r, var_b, observer=1, target=2):
    """A correctly signed COLLOC_OBSERVATION carrying any values (no publisher checks)."""
    msg = mav.colloc_observation_encode(t_us, range_m, bearing_rad, var_r, var_b, observer,
                                        target, codec.FLAGS_MEASURED)
    return pack(mav, msg)


def signed_mav(key, system_id=1):
    mav = dialect.load().MAVLink(None, srcSystem=system_id, srcComponent=191)
    setup_signing(mav, key, 1)
    return mav


def now_us() -> int:
    return time.time_ns() // 1000


BAD_VALUES = {  # (range_m, bearing_rad, var_range_m2, var_bearing_rad2) -> listener counter
    "range 0": ((0.0, 0.9, 1e-4, 1e-5), "bad_range"),
    "range 1e-30": ((1e-30, 0.9, 1e-4, 1e-5), "bad_range"),
    "range 1e30": ((1e30, 0.9, 1e-4, 1e-5), "bad_range"),
    "range -1": ((-1.0, 0.9, 1e-4, 1e-5), "bad_range"),
    "range nan": ((math.nan, 0.9, 1e-4, 1e-5), "nonfinite"),
    "range inf": ((math.inf, 0.9, 1e-4, 1e-5), "nonfinite"),
    "bearing inf": ((5.0, -math.inf, 1e-4, 1e-5), "nonfinite"),
    "bearing 1e9": ((5.0, 1e9, 1e-4, 1e-5), "bad_bearing"),
    "var_range -1": ((5.0, 0.9, -1.0, 1e-5), "bad_variance"),
    "var_bearing 0": ((5.0, 0.9, 1e-4, 0.0), "bad_variance"),
    "var_range 1e30": ((5.0, 0.9, 1e30, 1e-5), "bad_variance"),
    "var nan": ((5.0, 0.9, math.nan, 1e-5), "nonfinite"),
}


@pytest.mark.parametrize("case", sorted(BAD_VALUES))
def test_publisher_refuses_what_no_unit_can_measure(case, key, capsys):
    (rng, brg, vr, vb), reason = BAD_VALUES[case]
    port = free_udp_port()
    pub = ObservationPublisher([f"udpout:127.0.0.1:{port}"], key, system_id=1)
    try:
        try:
            obs = Observation(1, 2, now_us(), rng, brg, vr, vb)
        except ValueError:
            return  # the Observation type itself refuses it (NaN, negative variance...)
        with pytest.raises(codec.ImplausibleObservation) as info:
            pub.encode(obs)
        assert info.value.reason == reason and "refusing to send" in str(info.value)
        assert pub.send(obs) is False and pub.send(obs) is False  # a glitch never stops a unit
        assert pub.refused[reason] == 2 and pub.sent == 0
        err = capsys.readouterr().err
        assert err.count("observation not sent") == 1  # told once per reason
    finally:
        pub.close()


def _setup(tmp_path, key, unit_extra=""):
    (tmp_path / "swarm.key").write_text(key.hex())
    (tmp_path / "swarm.key").chmod(0o600)
    ports = {"listen": free_udp_port(), "autopilot": free_udp_port()}
    path = tmp_path / "swarm.toml"
    path.write_text(CONFIG.format(unit_extra=unit_extra, **ports))
    return path, ports


def _finite_pose(msg) -> bool:
    if msg.get_type() == "ODOMETRY":
        return all(math.isfinite(v) for v in (msg.x, msg.y, msg.z, *msg.q))
    if msg.get_type() == "VISION_POSITION_ESTIMATE":
        return all(math.isfinite(v) for v in (msg.x, msg.y, msg.z, msg.yaw))
    return True


def test_signed_bad_values_never_crash_the_hub_nor_reach_fusion(tmp_path, key):
    """Range 0 killed the hub in 0.3 s (ZeroDivisionError), 1e30 in 0.35 s (OverflowError)."""
    path, ports = _setup(tmp_path, key)
    cfg = swarm.load(path)
    hub = Hub(cfg, key=key, out=None)
    autopilot = ObservationListener(f"udpin:127.0.0.1:{ports['autopilot']}", None)
    mav = signed_mav(key)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    target = ("127.0.0.1", ports["listen"])
    got, sent_good = [], 0
    try:
        end = time.monotonic() + 1.2
        k = 0
        while time.monotonic() < end:
            # unit 1 (anchor at (1, 1)) sees unit 2 at (4, 5); then one of each bad value
            sock.sendto(raw_observation_frame(mav, now_us(), 5.0, math.atan2(4, 3), 1e-4, 1e-5),
                        target)
            sent_good += 1
            if k < len(BAD_VALUES) * 2:
                (rng, brg, vr, vb), _ = BAD_VALUES[sorted(BAD_VALUES)[k % len(BAD_VALUES)]]
                sock.sendto(raw_observation_frame(mav, now_us(), rng, brg, vr, vb), target)
            k += 1
            hub.step(max_wait_s=0.01)
            autopilot.poll()
            got += autopilot.messages
        hub.finish()
    finally:
        sock.close()
        hub.close()
        autopilot.poll(0.05)
        got += autopilot.messages
        autopilot.close()
    c = hub.listener.counters
    expected: dict[str, int] = {}
    for _values, reason in BAD_VALUES.values():
        expected[reason] = expected.get(reason, 0) + 2
    for reason, n in expected.items():
        assert c[reason] == n, (reason, dict(c))
    assert c["accepted"] == sent_good and hub.fusion_errors == 0
    assert sum(hub.drops().values()) == 2 * len(BAD_VALUES)
    assert hub.engine.counters["rejected_range"] == hub.engine.counters["rejected_nonfinite"] == 0
    odo = [m for m in got if m.get_type() == "ODOMETRY"]
    assert len(odo) > 20 and all(_finite_pose(m) for m in got)
    assert odo[-1].x == pytest.approx(5.0, abs=0.05) and odo[-1].y == pytest.approx(4.0, abs=0.05)
    assert "bad_range 8" in hub.bus_line()


def test_engine_entry_refuses_zero_and_huge_ranges():
    """The engine is also fed directly (units' local fusion, replay): its own entry check."""
    anchors = {1: swarm.anchor_estimate(1, 1.0, 1.0, phi_rad=0.0, sigma_xy_m=0.01,
                                        sigma_phi_rad=0.005)}
    eng = FusionEngine([1, 2], anchors)
    t = 1_000_000
    for i in range(10):
        assert eng.add_observation(Observation(1, 2, t + i * 20_000, 5.0, 0.9, 1e-4, 1e-5))
    for bad in (0.0, 1e-30, 1e30):
        assert not eng.add_observation(Observation(1, 2, t + 300_000, bad, 0.9, 1e-4, 1e-5))
        assert not eng.add_observation(Observation(2, 1, t + 300_000, bad, 0.9, 1e-4, 1e-5))
    assert not eng.add_observation(Observation(1, 2, t + 300_000, 5.0, 0.9, 1e30, 1e-5))
    assert eng.counters["rejected_range"] == 6 and eng.counters["rejected_variance"] == 1
    est = eng.estimate(2, t + 400_000)
    assert math.isfinite(est.pose.x_m) and abs(est.pose.x_m) < 10


@pytest.mark.parametrize("fusion, match", [
    ("jump_count = 0", "jump_count must be an integer >= 1"),
    ("confirm_count = 1.5", "confirm_count must be an integer >= 1"),
    ("reorder_lag_s = true", "reorder_lag_s must be a finite number"),
    ('gate = "big"', "gate must be a finite number"),
])
def test_bad_fusion_options_name_the_file(tmp_path, fusion, match):
    path = tmp_path / "swarm.toml"
    path.write_text(f"[fusion]\n{fusion}\n[[unit]]\nid = 2\n[[anchor]]\nid = 1\nx_m = 0.0\n"
                    f"y_m = 0.0\nphi_rad = 0.0\n")
    with pytest.raises(ConfigError, match=match) as info:
        swarm.load(path)
    assert str(path) in str(info.value) and "[fusion]" in str(info.value)


ANCHOR = "[[anchor]]\nid = 1\nx_m = 0.0\ny_m = 0.0\nphi_rad = 0.0\n"


@pytest.mark.parametrize("text, match", [
    ("[[unit]]\nid = 2\nmount_offset_m = [nan, 0, 0]\n" + ANCHOR, "mount_offset_m"),
    ("[[unit]]\nid = 2\nmount_offset_m = 0.1\n" + ANCHOR, "mount_offset_m"),
    ('[[unit]]\nid = 2\nmount_offset_m = ["a", 0, 0]\n' + ANCHOR, "mount_offset_m"),
    ("[[unit]]\nid = 2\nautopilot = 14551\n" + ANCHOR, "autopilot"),
    ('[[unit]]\nid = 2\nautopilot = "tcp:1.2.3.4:5"\n' + ANCHOR, "autopilot"),
    ("[[unit]]\nid = 2\nrate_hz = 1e9\n" + ANCHOR, "rate_hz"),
    ("[swarm]\nlisten = 14660\n[[unit]]\nid = 2\n" + ANCHOR, "listen"),
    ('[swarm]\nlisten = "udpin:10.255.254.253:14660"\n[[unit]]\nid = 2\n' + ANCHOR,
     "not an address of this host"),
    ('[swarm]\nlisten = "udpout:127.0.0.1:14660"\n[[unit]]\nid = 2\n' + ANCHOR, "listen"),
    ("[swarm]\nkey_file = 3\n[[unit]]\nid = 2\n" + ANCHOR, "key_file"),
    ("[swarm]\ntlog = false\n[[unit]]\nid = 2\n" + ANCHOR, "tlog"),
    ('[swarm]\ntlog = "nowhere/hub.tlog"\n[[unit]]\nid = 2\n' + ANCHOR, "does not exist"),
    ('[swarm]\ntlog = "."\n[[unit]]\nid = 2\n' + ANCHOR, "is a directory"),
    ("[swarm]\nstatus_period_s = -1\n[[unit]]\nid = 2\n" + ANCHOR, "status_period_s"),
    ("[[unit]]\nid = 2\n" + ANCHOR + ANCHOR.replace("x_m = 0.0", "x_m = 5.0"), "appears twice"),
    ("[[unit]]\nid = 2\n", "no \\[\\[anchor\\]\\]"),
    ("[[unit]]\nid = true\n" + ANCHOR, "id must be an integer"),
])
def test_bad_swarm_values_are_one_line_errors_naming_file_and_key(tmp_path, capsys, text, match):
    path = tmp_path / "swarm.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match) as info:
        swarm.load(path)
    assert str(path) in str(info.value)
    assert hub_main(["--config", str(path), "--duration", "0", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "ConfigError" in err and str(path) in err and "Traceback" not in err


class _Sink:
    def __init__(self):
        self.frames = []

    def write(self, frame: bytes) -> bool:
        self.frames.append(frame)
        return True

    def close(self) -> None:
        pass


@pytest.mark.parametrize("pose", [Pose2(math.nan, 1.0, 0.0), Pose2(1e30, 1.0, 0.0),
                                  Pose2(1.0, 1.0, math.inf)])
def test_pose_streamer_withholds_a_non_finite_pose(pose, udp_port):
    """The last guard: whatever fusion gives, no NaN or absurd value reaches an autopilot."""
    autopilot = ObservationListener(f"udpin:127.0.0.1:{udp_port}", None)
    good = PoseEstimate(2, now_us(), Pose2(1.0, 2.0, 0.1), np.diag([1e-4, 1e-4, 1e-4]))
    bad = PoseEstimate(2, now_us(), pose, np.diag([1e-4, 1e-4, 1e-4]))
    calls = []

    def source(t_us):  # the first call is the heartbeat's, the second the first pose's
        calls.append(t_us)
        return bad if len(calls) == 2 else good

    both = ("odometry", "vision_position_estimate")
    streamer = PoseStreamer(f"udpout:127.0.0.1:{udp_port}", 2,
                            PoseOutConfig(rate_hz=100.0, messages=both), source=source)
    try:
        t = 0.0
        for _ in range(3):
            streamer.run_pending(t)
            t += 0.011
        deadline = time.monotonic() + 2.0
        got = []
        while time.monotonic() < deadline and len(
                [m for m in got if m.get_type() == "ODOMETRY"]) < 2:
            autopilot.poll(0.05)
            got += autopilot.messages
    finally:
        streamer.close()
        autopilot.close()
    odo = [m for m in got if m.get_type() == "ODOMETRY"]
    assert len(odo) == 2 and all(_finite_pose(m) for m in got)
    assert streamer.withheld == 1 and streamer.sent["odometry"] == 2


def test_nan_mount_offset_given_in_code_is_withheld_not_sent():
    """A caller bypassing swarm.toml (the check there is the first line) still sends no NaN."""
    sink = _Sink()
    streamer = PoseStreamer("", 2, PoseOutConfig(mount_offset_m=(math.nan, 0.0, 0.0)), link=sink,
                            source=lambda t_us: PoseEstimate(2, t_us, Pose2(1.0, 2.0, 0.1),
                                                             np.diag([1e-4, 1e-4, 1e-4])))
    streamer.run_pending(0.0)
    assert streamer.withheld == 1 and streamer.sent["odometry"] == 0
    assert all(codec.decode(f).get_type() == "HEARTBEAT" for f in sink.frames)


def test_fusion_error_is_counted_and_the_hub_keeps_streaming(tmp_path, key):
    """Were a numerical corner inside fusion to raise, the pose streams go on."""
    path, ports = _setup(tmp_path, key)
    cfg = swarm.load(path)

    class Fragile(FusionEngine):
        def add_observation(self, obs):
            if obs.range_m > 6.0:
                raise ZeroDivisionError("float division by zero")
            return super().add_observation(obs)

    hub = Hub(cfg, engine=Fragile(cfg.unit_ids, cfg.anchors, **cfg.fusion), key=key,
              out=io.StringIO())
    pub = ObservationPublisher([f"udpout:127.0.0.1:{ports['listen']}"], key, system_id=1)
    try:
        for rng in (5.0, 7.0, 5.0):
            pub.send(Observation(1, 2, now_us(), rng, 0.9, 1e-4, 1e-5))
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            hub.step(0.01)
    finally:
        pub.close()
        hub.close()
    assert hub.fusion_errors == 1 and hub.drops()["fusion_errors"] == 1
    assert hub.streamers[2].sent["odometry"] > 5


def _fuzz_value(rng, ftype: str, now: int):
    if ftype == "float":
        pool = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e-45, 1e30, -1e30, -1.0, 3.0e38]
        return pool[rng.integers(len(pool))] if rng.random() < 0.5 else float(
            rng.normal(0.0, 10.0))
    if ftype == "uint64_t":
        return int([0, 1, now, now + 3600 * 10**6, now - 10**6, 2**64 - 1][rng.integers(6)])
    bits = {"uint8_t": 8, "uint32_t": 32}[ftype]
    return int(rng.integers(0, 2**bits))


def test_fuzzed_frames_of_every_accepted_type_never_crash_the_hub(tmp_path, key):
    """Correctly signed COLLOC_OBSERVATION / ODOMETRY / UNIT_STATUS with random field values
    (NaN, inf, 0, huge, wrong ids, any time) from every unit id: nothing escapes, nothing
    non-finite is sent, every frame is counted once."""
    path, ports = _setup(tmp_path, key)
    hub = Hub(swarm.load(path), key=key, out=io.StringIO())
    autopilot = ObservationListener(f"udpin:127.0.0.1:{ports['autopilot']}", None)
    mod = dialect.load()
    kinds = [mod.MAVLink_colloc_observation_message, mod.MAVLink_colloc_odometry_message,
             mod.MAVLink_colloc_unit_status_message]
    mavs = {sysid: signed_mav(key, sysid) for sysid in (1, 2, 3, 200)}
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = np.random.default_rng(15)
    got, n = [], 0
    try:
        for _ in range(40):
            for _ in range(50):
                mav = mavs[int(rng.choice(list(mavs)))]
                cls = kinds[rng.integers(len(kinds))]
                values = [_fuzz_value(rng, t, now_us()) for t in cls.fieldtypes]
                if rng.random() < 0.5:  # often claim to be the sender: the value checks run
                    for name in ("observer", "unit_id"):
                        if name in cls.fieldnames:
                            values[cls.fieldnames.index(name)] = mav.srcSystem
                sock.sendto(pack(mav, cls(*values)), ("127.0.0.1", ports["listen"]))
                n += 1
            # and genuine sightings, so there is a pose to corrupt
            sock.sendto(raw_observation_frame(mavs[1], now_us(), 5.0, math.atan2(4, 3), 1e-4,
                                              1e-5), ("127.0.0.1", ports["listen"]))
            n += 1
            hub.step(0.01)
            hub.print_status(time.monotonic())
            autopilot.poll()
            got += autopilot.messages
        hub.finish()
    finally:
        sock.close()
        hub.close()
        autopilot.close()
    assert sum(hub.listener.counters.values()) == n
    assert hub.listener.counters["accepted"] >= 40 and hub.fusion_errors == 0
    assert got and all(_finite_pose(m) for m in got)

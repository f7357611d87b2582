"""The hub over real loopback UDP: fuse, stream, status, tlog, and bit-for-bit replay."""

from __future__ import annotations

import io
import json
import math
import shutil
import time

import numpy as np
import pytest
from mavhelpers import StandInEngine, free_udp_port

from colloc.apps.hub import main as hub_main
from colloc.base.errors import ConfigError
from colloc.base.types import Observation, TrackState
from colloc.hub import replay, swarm
from colloc.hub.node import Hub
from colloc.mavlink import codec
from colloc.mavlink.tlog import read_tlog
from colloc.transport.bus import ObservationListener, ObservationPublisher, UnitStatus

CONFIG = """
[swarm]
listen = "udpin:127.0.0.1:{listen}"
key_file = "swarm.key"
tlog = "hub.tlog"
status_period_s = 0.2

[fusion]
{fusion}

[[unit]]
id = 2
autopilot = "udpout:127.0.0.1:{autopilot}"
rate_hz = 40.0
messages = ["odometry", "vision_position_estimate"]
mount_offset_m = [0.0, 0.0, 0.2]
mount_yaw_rad = 0.3
z_m = 0.1

[[anchor]]
id = 1
x_m = 1.0
y_m = 1.0
phi_rad = 0.0
"""


@pytest.fixture
def setup(tmp_path, key):
    (tmp_path / "swarm.key").write_text(key.hex())
    (tmp_path / "swarm.key").chmod(0o600)
    ports = {"listen": free_udp_port(), "autopilot": free_udp_port()}

    def write(fusion=""):
        path = tmp_path / "swarm.toml"
        path.write_text(CONFIG.format(fusion=fusion, **ports))
        return path

    return tmp_path, ports, write


def run_hub(hub, pub, autopilot, seconds, obs_period_s=0.02, target_xy=(4.0, 5.0)):
    """Unit 1 (anchor at (1, 1), facing east) sees unit 2 at target_xy; collect pose frames."""
    got, t_next, end = [], 0.0, time.monotonic() + seconds
    while time.monotonic() < end:
        now = time.monotonic()
        if now >= t_next:
            t_next = now + obs_period_s
            dx, dy = target_xy[0] - 1.0, target_xy[1] - 1.0
            pub.send(Observation(1, 2, time.time_ns() // 1000, math.hypot(dx, dy),
                                 math.atan2(dy, dx), 1e-4, 1e-5))
        hub.step(max_wait_s=0.005)
        assert autopilot.poll() == []  # the autopilot link carries no observations
        got += autopilot.messages
    return got


def test_swarm_config_loads_and_rejects_bad_tables(setup):
    tmp, ports, write = setup
    cfg = swarm.load(write())
    assert cfg.unit_ids == [1, 2]
    assert cfg.units[0].messages == ("odometry", "vision_position_estimate")
    assert cfg.anchors[1].pose.x_m == 1.0
    assert cfg.units[0].mount_yaw_rad == 0.3
    assert cfg.key_file == str(tmp / "swarm.key")
    for bad in ({"unit": [{"id": 300}]}, {"unit": [{"id": 2, "messages": ["attitude"]}]},
                {"unit": [{"id": 2}, {"id": 2}]}, {"anchor": [{"id": 1, "x_m": "a"}]},
                {"unit": [{"id": 2, "rate_hz": 0}]}, {"unit": [{"id": 2, "mount_yaw_rad": "x"}]},
                {"unit": [{"id": 2, "mount_yaw": 0.1}]}):
        with pytest.raises(ConfigError):
            swarm.from_dict(bad)
    with pytest.raises(ConfigError):
        swarm.load(tmp / "missing.toml")


def test_hub_fuses_streams_logs_and_replays_bit_for_bit(setup, key):
    tmp, ports, write = setup
    cfg = swarm.load(write())
    out = io.StringIO()
    hub = Hub(cfg, engine=StandInEngine(cfg.unit_ids, cfg.anchors), key=key, out=out)
    autopilot = ObservationListener(f"udpin:127.0.0.1:{ports['autopilot']}", None)
    pub = ObservationPublisher([f"udpout:127.0.0.1:{ports['listen']}"], key, system_id=1)
    forger = ObservationPublisher([f"udpout:127.0.0.1:{ports['listen']}"], None, system_id=1)
    forger.send(Observation(1, 2, 1, 1.0, 0.0, 1e-4, 1e-5))  # unsigned: counted, never fused
    pub.send_status(UnitStatus(state=TrackState.TRACK, frame_rate_hz=29.0, lidar_faults=3))
    try:
        msgs = run_hub(hub, pub, autopilot, 1.0)
    finally:
        hub.close()
        pub.close()
        forger.close()
        autopilot.close()
    odo = [m for m in msgs if m.get_type() == "ODOMETRY"]
    vpe = [m for m in msgs if m.get_type() == "VISION_POSITION_ESTIMATE"]
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT"]
    assert len(odo) >= 20 and len(vpe) >= 20 and hb
    assert all(m.get_srcSystem() == 2 for m in odo + hb)
    # truth (4, 5) ENU -> north 5, east 4; down = -z_m
    assert odo[-1].x == pytest.approx(5.0, abs=1e-5) and odo[-1].y == pytest.approx(4.0, abs=1e-5)
    assert odo[-1].z == pytest.approx(-0.1)
    assert hub.listener.counters["unsigned"] == 1
    assert hub.engine.counters["accepted"] == hub.listener.counters["accepted"] > 20
    text = out.getvalue()
    assert "unit   2" in text and "last fix" in text and "sigma" in text and "unsigned 1" in text
    assert "\x1b[" not in text  # not a tty: plain lines
    assert "[track 29.0 fps faults lidar 3" in text  # the unit's own COLLOC_UNIT_STATUS
    assert hub.unit_status[1].state is TrackState.TRACK
    assert "pose out" in text

    # the tlog: observations in, poses out, fused-pose records; pymavlink-format records
    kinds = {codec.decode(f).get_type() for _, f in read_tlog(tmp / "hub.tlog")}
    assert {"COLLOC_OBSERVATION", "COLLOC_FUSED_POSE", "ODOMETRY", "HEARTBEAT"} <= kinds
    record = json.loads((tmp / "hub.tlog.json").read_text())
    res = replay.replay(tmp / "hub.tlog", record, engine_factory=StandInEngine)
    assert res.identical and res.outputs >= 40 and res.observations > 20
    # every ODOMETRY / VISION_POSITION_ESTIMATE sent was rebuilt field for field
    assert res.poses >= len(odo) + len(vpe)  # the receiver may miss the last few
    assert res.poses >= 40 and res.pose_mismatches == 0

    # streams rebuilt with another height differ: the pose frames are really compared
    other = json.loads(json.dumps(record))
    other["streams"]["2"]["z_m"] = 0.5
    res_z = replay.replay(tmp / "hub.tlog", other, engine_factory=StandInEngine)
    assert res_z.mismatches == 0 and res_z.pose_mismatches == res_z.poses > 0
    other = json.loads(json.dumps(record))  # ... and so with another mount yaw
    other["streams"]["2"]["mount_yaw_rad"] = 0.0
    res_yaw = replay.replay(tmp / "hub.tlog", other, engine_factory=StandInEngine)
    assert res_yaw.mismatches == 0 and res_yaw.pose_mismatches == res_yaw.poses > 0

    # a replay against a different engine, or a tampered log, is caught
    class Shifted(StandInEngine):
        def add_observation(self, obs):
            return super().add_observation(
                Observation(obs.observer_id, obs.target_id, obs.t_capture_us,
                            obs.range_m + 1e-9, obs.bearing_rad, obs.var_range_m2,
                            obs.var_bearing_rad2))

    res2 = replay.replay(tmp / "hub.tlog", record, engine_factory=Shifted)
    assert not res2.identical and res2.mismatches > 0 and res2.first_mismatch


def test_hub_main_with_the_real_engine_then_colloc_replay_json(setup, key, capsys):
    tmp, ports, write = setup
    path = write()
    pub = ObservationPublisher([f"udpout:127.0.0.1:{ports['listen']}"], key, system_id=1)
    import threading

    stop = threading.Event()

    def feed():
        rng = np.random.default_rng(1)
        while not stop.is_set():
            dx, dy = 3.0, 4.0
            pub.send(Observation(1, 2, time.time_ns() // 1000,
                                 math.hypot(dx, dy) + 0.01 * rng.standard_normal(),
                                 math.atan2(dy, dx) + 0.003 * rng.standard_normal(),
                                 1e-4, 1e-5))
            time.sleep(0.02)

    t = threading.Thread(target=feed, daemon=True)
    t.start()
    try:
        assert hub_main(["--config", str(path), "--duration", "1.0", "--quiet"]) == 0
    finally:
        stop.set()
        t.join()
        pub.close()
    capsys.readouterr()
    assert replay.main([str(tmp / "hub.tlog"), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["identical"] and result["observations"] > 10 and result["outputs"] > 10
    # without the sidecar, --config rebuilds the same engine
    shutil.move(tmp / "hub.tlog.json", tmp / "elsewhere.json")
    with pytest.raises(ConfigError):
        replay.main([str(tmp / "hub.tlog")])
    assert replay.main([str(tmp / "hub.tlog"), "--config", str(path)]) == 0
    assert "bit-identical" in capsys.readouterr().out


def test_hub_config_errors_are_one_line_and_exit_1(tmp_path, capsys):
    with pytest.raises(SystemExit):  # --config is required
        hub_main(["--listen", "udpin:127.0.0.1:0", "--duration", "0"])
    empty = tmp_path / "swarm.toml"
    empty.write_text("[swarm]\n")
    assert hub_main(["--config", str(empty), "--duration", "0"]) == 1
    err = capsys.readouterr().err
    assert "ConfigError: no units" in err and "Traceback" not in err
    assert hub_main(["--config", str(tmp_path / "missing.toml")]) == 1


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_status_redraws_in_place_on_a_tty(setup, key):
    tmp, ports, write = setup
    cfg = swarm.load(write())
    out = _Tty()
    hub = Hub(cfg, engine=StandInEngine(cfg.unit_ids, cfg.anchors), key=key, out=out,
              tlog_path=str(tmp / "tty.tlog"))
    try:
        hub.print_status(time.monotonic())
        hub.print_status(time.monotonic())
    finally:
        hub.close()
    text = out.getvalue()
    n = len(cfg.unit_ids) + 1
    assert text.count(f"\x1b[{n}F\x1b[J") == 1  # second refresh moves up over the first
    assert "unit   1" in text and "anchor" in text and "never" in text


def test_colloc_cli_dispatches_replay(setup, key, capsys):
    from colloc.apps.cli import main as colloc_main

    tmp, ports, write = setup
    cfg = swarm.load(write())
    hub = Hub(cfg, engine=StandInEngine(cfg.unit_ids, cfg.anchors), key=key, out=None)
    hub.estimate(2, 5)  # one recorded output (no estimate yet)
    hub.close()
    # the real engine also has no estimate of unit 2 before any observation
    assert colloc_main(["replay", str(tmp / "hub.tlog"), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["outputs"] == 1 and result["identical"]


def test_state_names_come_from_the_track_state_enum():
    from colloc.hub.node import state_name

    assert [state_name(s) for s in TrackState] == ["idle", "search", "track", "lost", "FAULT"]

"""sim_out (one system id per simulated robot, on simulation time) and the tlog format."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from colloc.base.errors import PacketError
from colloc.base.types import Pose2, PoseEstimate
from colloc.mavlink import codec, dialect
from colloc.mavlink.tlog import TlogWriter, read_tlog
from colloc.transport.pose_out import PoseOutConfig
from colloc.transport.sim_out import open_sim_out


def test_sim_out_streams_each_robot_on_sim_time(udp_port, tmp_path):
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", udp_port))
    rx.setblocking(False)
    tlog = TlogWriter(tmp_path / "sim.tlog")
    out = open_sim_out(f"udpout:127.0.0.1:{udp_port}", [2, 3], PoseOutConfig(rate_hz=20.0),
                       tlog=tlog)
    frames = []
    try:
        # 2 simulated seconds in 10 ms steps, as fast as the loop goes
        for k in range(200):
            t_us = 10_000 * k
            ests = {u: PoseEstimate(u, t_us, Pose2(float(u), 0.5 * t_us * 1e-6, 0.0),
                                    np.eye(3) * 1e-3) for u in (2, 3)}
            out.step(t_us, ests)
            while True:
                try:
                    frames.append(rx.recv(4096))
                except BlockingIOError:
                    break
        time.sleep(0.05)
        while True:
            try:
                frames.append(rx.recv(4096))
            except BlockingIOError:
                break
    finally:
        out.close()
        tlog.close()
        rx.close()
    msgs = [codec.decode(f) for f in frames]
    for uid in (2, 3):
        odo = [m for m in msgs if m.get_type() == "ODOMETRY" and m.get_srcSystem() == uid]
        hb = [m for m in msgs if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == uid]
        assert len(odo) == 40  # 20 Hz x 2 simulated seconds
        assert len(hb) == 2
        assert odo[-1].y == pytest.approx(float(uid))  # east = x
        assert odo[10].time_usec == 500_000  # stamped with simulation time
    logged = list(read_tlog(tmp_path / "sim.tlog"))
    assert len(logged) == len(frames)


def test_tlog_round_trip_and_corruption(tmp_path):
    mod = dialect.load()
    mav = mod.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = bytes(mav.heartbeat_encode(18, 8, 0, 0, 4).pack(mav))
    path = tmp_path / "x.tlog"
    with TlogWriter(path) as w:
        w.write(hb, t_us=123)
        w.write(hb, t_us=456)
    assert list(read_tlog(path)) == [(123, hb), (456, hb)]
    data = path.read_bytes()
    (tmp_path / "trunc.tlog").write_bytes(data[:-3])
    with pytest.raises(PacketError, match="truncated"):
        list(read_tlog(tmp_path / "trunc.tlog"))
    (tmp_path / "junk.tlog").write_bytes(data[:8] + b"\x00" * 20)
    with pytest.raises(PacketError, match="magic"):
        list(read_tlog(tmp_path / "junk.tlog"))


def test_pymavlink_reads_our_tlog(tmp_path):
    from pymavlink import mavutil

    mod = dialect.load()
    mav = mod.MAVLink(None, srcSystem=9, srcComponent=191)
    path = tmp_path / "y.tlog"
    with TlogWriter(path) as w:
        for _ in range(3):
            w.write(bytes(mav.heartbeat_encode(18, 8, 0, 0, 4).pack(mav)))
    conn = mavutil.mavlink_connection(str(path), dialect="common")
    got = list(iter(lambda: conn.recv_match(type="HEARTBEAT"), None))
    assert len(got) == 3 and all(m.get_srcSystem() == 9 for m in got)
    assert got[0]._timestamp == pytest.approx(time.time(), abs=60)


def test_stale_generated_dialect_is_regenerated(tmp_path, monkeypatch):
    gen = tmp_path / "gen"
    dialect.generate_python(gen)
    (gen / "_digest.py").write_text('DIGEST = "stale"\n')
    assert not dialect._is_fresh(gen)
    dialect.generate_python(gen)
    assert dialect._is_fresh(gen)

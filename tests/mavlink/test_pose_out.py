"""PoseStreamer: frames, covariance, schedule, and a real pymavlink receiver with signing."""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest
from pymavlink import mavutil

from colloc.base.errors import ConfigError
from colloc.base.types import Pose2, PoseEstimate
from colloc.transport import pose_out
from colloc.transport.pose_out import PoseOutConfig, PoseStreamer, enu_to_ned

BOTH = ("odometry", "vision_position_estimate")


class ListLink:
    def __init__(self):
        self.frames: list[bytes] = []

    def write(self, frame):
        self.frames.append(frame)
        return True

    def close(self):
        pass


def decode_all(frames):
    from colloc.mavlink import codec

    return [codec.decode(f) for f in frames]


def est(x=1.0, y=2.0, phi=0.3, t_us=1_000_000, cov=None, valid=True, reset=0, vel=(0.0, 0.0)):
    cov = np.diag([0.01, 0.04, 0.0025]) if cov is None else cov
    return PoseEstimate(2, t_us, Pose2(x, y, phi), cov, vel, reset, valid)


@pytest.mark.parametrize(
    ("phi", "yaw"),
    [(0.0, math.pi / 2), (math.pi / 2, 0.0), (math.pi, -math.pi / 2), (-math.pi / 2, math.pi),
     (3 * math.pi / 4, -math.pi / 4), (-3 * math.pi / 4, -3 * math.pi / 4)],
)
def test_enu_to_ned_heading(phi, yaw):
    n, e, d, y = enu_to_ned(3.0, 4.0, 0.5, phi_rad=phi)
    assert (n, e, d) == (4.0, 3.0, -0.5)
    assert -math.pi < y <= math.pi
    assert math.isclose(math.remainder(y - yaw, 2 * math.pi), 0.0, abs_tol=1e-12)


def test_enu_to_ned_facing_east_is_yaw_90_deg_clockwise_from_north():
    # phi = 0 faces +x = east; NED yaw is clockwise from north: +90 deg
    assert enu_to_ned(0, 0, 0, phi_rad=0.0)[3] == pytest.approx(math.pi / 2)
    # facing north-west (phi = 135 deg) is yaw -45 deg
    assert enu_to_ned(0, 0, 0, phi_rad=3 * math.pi / 4)[3] == pytest.approx(-math.pi / 4)


def test_covariance_is_permuted_and_heading_sign_flipped():
    c = np.array([[0.01, 0.002, 0.001], [0.002, 0.04, -0.003], [0.001, -0.003, 0.0025]])
    ned = pose_out.planar_cov_to_ned(c)
    assert ned[0, 0] == 0.04 and ned[1, 1] == 0.01 and ned[2, 2] == 0.0025
    assert ned[0, 1] == 0.002
    assert ned[0, 2] == pytest.approx(0.003)  # cov(north, yaw) = -cov(y, phi)
    assert ned[1, 2] == pytest.approx(-0.001)


def test_odometry_fields_position_quaternion_and_21_float_covariance():
    link = ListLink()
    s = PoseStreamer("", 2, PoseOutConfig(z_m=0.2, messages=BOTH), link=link)
    msgs = s.build_messages(est())
    odo, vpe = msgs
    assert odo.get_type() == "ODOMETRY" and vpe.get_type() == "VISION_POSITION_ESTIMATE"
    assert (odo.x, odo.y, odo.z) == (2.0, 1.0, pytest.approx(-0.2))
    assert odo.frame_id == pose_out.MAV_FRAME_LOCAL_NED
    assert odo.child_frame_id == pose_out.MAV_FRAME_BODY_FRD
    yaw = math.pi / 2 - 0.3
    assert odo.q[0] == pytest.approx(math.cos(yaw / 2)) and odo.q[3] == pytest.approx(
        math.sin(yaw / 2))
    cov = odo.pose_covariance
    assert len(cov) == 21
    # upper triangle row-major: [0]=xx (north) [6]=yy (east) [11]=zz [15]=roll [18]=pitch [20]=yaw
    assert cov[0] == pytest.approx(0.04) and cov[6] == pytest.approx(0.01)
    assert cov[20] == pytest.approx(0.0025)
    assert cov[11] == pytest.approx(1e-4) and cov[15] == cov[18] == pytest.approx(1e-4)
    assert max(cov) < 1.0  # no 9999 sentinels
    assert odo.time_usec == 1_000_000 and vpe.usec == 1_000_000
    assert vpe.yaw == pytest.approx(yaw)
    assert odo.estimator_type == pose_out.MAV_ESTIMATOR_TYPE_VISION
    assert 1 <= odo.quality <= 100


def test_unknown_covariance_is_nan_in_first_element_only():
    s = PoseStreamer("", 2, link=ListLink())
    cov = np.full((3, 3), np.nan)
    (odo,) = s.build_messages(est(cov=cov))
    assert math.isnan(odo.pose_covariance[0])
    assert not any(math.isnan(v) for v in odo.pose_covariance[1:])


def test_mount_offset_moves_the_reported_point_back_along_the_heading():
    s = PoseStreamer("", 2, PoseOutConfig(mount_offset_m=(0.5, 0.0, 0.3)), link=ListLink())
    # sensor at (1, 2) facing north (phi = 90 deg); robot centre is 0.5 m south of it
    (odo,) = s.build_messages(est(x=1.0, y=2.0, phi=math.pi / 2))
    assert odo.x == pytest.approx(1.5) and odo.y == pytest.approx(1.0)
    # heading uncertainty now moves the reported point: east variance grows
    assert odo.pose_covariance[6] > 0.01


def test_mount_yaw_turns_the_sensor_heading_into_the_robot_heading():
    # the sensor's zero direction points 0.4 rad left of the robot's forward axis
    s = PoseStreamer("", 2, PoseOutConfig(mount_offset_m=(0.5, 0.0, 0.3), mount_yaw_rad=0.4),
                     link=ListLink())
    (odo,) = s.build_messages(est(x=1.0, y=2.0, phi=math.pi / 2 + 0.4))
    w, qx, qy, qz = odo.q
    yaw_ned = math.atan2(2 * (w * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    assert yaw_ned == pytest.approx(0.0, abs=1e-6)  # the robot faces north
    # the lever arm is along the robot's forward axis, not the sensor's zero direction
    assert odo.x == pytest.approx(1.5) and odo.y == pytest.approx(1.0)
    with pytest.raises(ConfigError, match="mount_yaw_rad"):
        PoseStreamer("", 2, PoseOutConfig(mount_yaw_rad=math.nan), link=ListLink())


def test_quality_minus_one_when_lost_and_no_vision_estimate():
    s = PoseStreamer("", 2, PoseOutConfig(messages=BOTH), link=ListLink())
    msgs = s.build_messages(est(valid=False))
    assert [m.get_type() for m in msgs] == ["ODOMETRY"]
    assert msgs[0].quality == -1


def test_reset_counter_bumps_on_jumps_and_follows_the_engine():
    s = PoseStreamer("", 2, PoseOutConfig(jump_m=0.5), link=ListLink())
    r0 = s.build_messages(est(x=1.0))[0].reset_counter
    r1 = s.build_messages(est(x=1.1))[0].reset_counter
    r2 = s.build_messages(est(x=3.0))[0].reset_counter  # 1.9 m jump
    r3 = s.build_messages(est(x=3.0, reset=1))[0].reset_counter  # the engine reset
    assert r0 == r1 and r2 == r1 + 1 and r3 == r2 + 1


def test_deadline_schedule_has_no_drift_and_heartbeat_is_1hz():
    link = ListLink()
    s = PoseStreamer("", 2, PoseOutConfig(rate_hz=30.0), link=link, source=lambda t: est(t_us=t),
                     clock_us=lambda: 5)
    t0 = 100.0
    now, sends = t0, 0
    # wake up late by a varying amount each time: the schedule stays on t0 + k / 30
    rng = np.random.default_rng(0)
    while now < t0 + 10.0:
        sends += s.run_pending(now)
        now = s.next_deadline() + rng.uniform(0.0, 0.01)
    assert sends == 300
    assert s.sent["heartbeat"] == 10
    assert s.missed_deadlines == 0


def test_late_wakeup_skips_missed_deadlines_instead_of_bursting():
    s = PoseStreamer("", 2, PoseOutConfig(rate_hz=10.0), link=ListLink(),
                     source=lambda t: est(t_us=t))
    assert s.run_pending(0.0) == 1
    assert s.run_pending(1.0) == 1  # a second late: one send, nine deadlines counted missed
    assert s.missed_deadlines == 9
    assert s.next_deadline() == pytest.approx(1.1)  # next pose; heartbeat again at 2.0


def test_no_estimate_yet_sends_heartbeat_only():
    link = ListLink()
    s = PoseStreamer("", 2, link=link, source=lambda t: None)
    assert s.run_pending(0.0) == 0
    (hb,) = decode_all(link.frames)
    assert hb.get_type() == "HEARTBEAT" and hb.type == pose_out.MAV_TYPE_ONBOARD_CONTROLLER
    assert hb.get_srcComponent() == pose_out.COMPONENT_ID and hb.system_status == 3


def test_update_extrapolates_between_fixes_at_constant_velocity():
    link = ListLink()
    t = [2_000_000]
    s = PoseStreamer("", 2, link=link, clock_us=lambda: t[0])
    s.update(est(x=1.0, y=0.0, t_us=1_000_000, vel=(0.5, 0.0)))
    s.run_pending(0.0)
    odo = [m for m in decode_all(link.frames) if m.get_type() == "ODOMETRY"][0]
    assert odo.time_usec == 2_000_000 and odo.y == pytest.approx(1.5)  # east = x + v dt


@pytest.mark.parametrize("kw", [{"rate_hz": 0}, {"messages": ("attitude",)}, {"messages": ()},
                                {"frame": "enu"}, {"mount_offset_m": (1, 2)}])
def test_bad_configuration_raises(kw):
    with pytest.raises(ConfigError):
        PoseStreamer("", 2, PoseOutConfig(**kw), link=ListLink())


def test_bad_url_raises():
    with pytest.raises(ConfigError):
        PoseStreamer("tcp:nowhere", 2)


def _receiver(port, key=None):
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="common")
    if key is not None:
        conn.setup_signing(key, sign_outgoing=False)
    return conn


def _collect(conn, seconds):
    got, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        m = conn.recv_match(blocking=True, timeout=0.05)
        if m is not None and m.get_type() != "BAD_DATA":
            got.append(m)
    return got


def test_pymavlink_receiver_with_signing_gets_stream_and_wrong_key_sees_nothing(
        udp_port, key, other_key):
    from mavhelpers import free_udp_port

    port2 = free_udp_port()
    good, bad = _receiver(udp_port, key), _receiver(port2, other_key)
    streams = [PoseStreamer(f"udpout:127.0.0.1:{p}", 2, PoseOutConfig(rate_hz=50.0), key=key,
                            source=lambda t: est(t_us=t)) for p in (udp_port, port2)]
    try:
        for s in streams:
            s.start()
        got_good = _collect(good, 0.6)
        got_bad = _collect(bad, 0.3)
    finally:
        for s in streams:
            s.close()
    types = {m.get_type() for m in got_good}
    assert {"HEARTBEAT", "ODOMETRY"} <= types
    odo = [m for m in got_good if m.get_type() == "ODOMETRY"]
    assert len(odo) >= 15
    assert all(m.get_signed() for m in got_good)
    assert odo[-1].x == pytest.approx(2.0) and odo[-1].y == pytest.approx(1.0)
    assert got_bad == []
    assert bad.mav.signing.badsig_count > 0


def test_serial_autopilot_link_on_a_pty():
    import pty
    import select
    import tty

    from colloc.mavlink import codec

    master, slave = pty.openpty()
    tty.setraw(slave)
    tty.setraw(master)
    name = os.ttyname(slave)
    s = PoseStreamer(f"serial:{name}:921600", 2, PoseOutConfig(rate_hz=10.0),
                     source=lambda t: est(t_us=t))
    try:
        s.run_pending(0.0)
        s.run_pending(0.1)
        data = b""
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            if select.select([master], [], [], 0.05)[0]:
                data += os.read(master, 4096)
            frames, junk = codec.split_frames(data)
            if len(frames) >= 3:
                break
    finally:
        s.close()
        os.close(master)
        os.close(slave)
    assert junk == 0
    types = [codec.decode(f).get_type() for f in frames]
    assert types == ["HEARTBEAT", "ODOMETRY", "ODOMETRY"]


# -- autopilot profiles (issue 14) -----------------------------------------------------------
def test_ardupilot_profile_sends_what_handle_odometry_accepts():
    # GCS_MAVLINK::handle_odometry returns unless frame_id LOCAL_FRD and child BODY_FRD
    s = PoseStreamer("", 2, PoseOutConfig(autopilot_type="ardupilot"), link=ListLink())
    (odo,) = s.build_messages(est(vel=(0.3, 0.4)))
    assert (odo.frame_id, odo.child_frame_id) == (20, 12)
    assert (odo.x, odo.y) == (2.0, 1.0)
    # velocity off by default: NaN, which EKF3's writeExtNavVelData drops
    assert all(math.isnan(v) for v in (odo.vx, odo.vy, odo.vz))
    assert 2 <= odo.quality <= 100
    assert not any(math.isnan(v) for v in odo.q)
    s2 = PoseStreamer("", 2, PoseOutConfig(autopilot_type="ardupilot", send_velocity=True),
                      link=ListLink())
    (odo2,) = s2.build_messages(est(vel=(0.3, 0.4), phi=0.0))
    assert odo2.vx == pytest.approx(0.3) and odo2.vy == pytest.approx(-0.4)


def test_profiles_choose_and_limit_frames():
    assert PoseStreamer("", 2, link=ListLink()).frame_id == pose_out.MAV_FRAME_LOCAL_NED
    assert PoseStreamer("", 2, PoseOutConfig(autopilot_type="px4"), link=ListLink()).frame_id == 20
    px4_ned = PoseStreamer("", 2, PoseOutConfig(autopilot_type="px4", frame="local_ned"),
                           link=ListLink())
    assert px4_ned.frame_id == 1
    with pytest.raises(ConfigError, match="ardupilot.*local_frd"):
        PoseStreamer("", 2, PoseOutConfig(autopilot_type="ardupilot", frame="local_ned"),
                     link=ListLink())
    with pytest.raises(ConfigError, match="autopilot_type"):
        PoseStreamer("", 2, PoseOutConfig(autopilot_type="inav"), link=ListLink())
    with pytest.raises(ConfigError, match="origin_lla"):
        PoseStreamer("", 2, PoseOutConfig(autopilot_type="ardupilot", origin_lla=(0, 0, 5)),
                     link=ListLink())


@pytest.mark.parametrize("kind", ["ardupilot", "px4"])
def test_unknown_heading_goes_out_as_nan_and_keeps_position(kind):
    s = PoseStreamer("", 2, PoseOutConfig(autopilot_type=kind, messages=BOTH), link=ListLink())
    unknown = np.diag([0.01, 0.01, math.pi**2])  # the engine's placeholder heading
    odo, vpe = s.build_messages(est(phi=0.0, cov=unknown))
    assert all(math.isnan(v) for v in odo.q) and math.isnan(vpe.yaw)
    assert (odo.x, odo.y) == (2.0, 1.0) and odo.quality >= 2
    # generic keeps the old placeholder (compatible)
    g = PoseStreamer("", 2, link=ListLink())
    (godo,) = g.build_messages(est(phi=0.0, cov=unknown))
    assert not any(math.isnan(v) for v in godo.q)


def test_coasting_quality_one_then_minus_one_and_only_after_a_valid_estimate():
    s = PoseStreamer("", 2, PoseOutConfig(autopilot_type="ardupilot", messages=BOTH,
                                          coast_max_sigma_m=1.0), link=ListLink())
    # withdrawn before it was ever valid (an unconfirmed track): nothing usable
    msgs = s.build_messages(est(valid=False))
    assert [m.get_type() for m in msgs] == ["ODOMETRY"] and msgs[0].quality == -1
    assert s.build_messages(est())[0].quality >= 2
    coasted = s.build_messages(est(valid=False, cov=np.diag([0.09, 0.09, 0.01])))
    assert [m.quality for m in coasted[:1]] == [1] and len(coasted) == 2  # VPE still sent
    lost = s.build_messages(est(valid=False, cov=np.diag([4.0, 4.0, 0.01])))
    assert lost[0].quality == -1 and len(lost) == 1
    # once lost, coasting needs a valid estimate again
    assert s.build_messages(est(valid=False, cov=np.diag([0.09, 0.09, 0.01])))[0].quality == -1
    # a reset (re-initialised track) does not inherit the old track's validity
    s.build_messages(est())
    assert s.build_messages(est(valid=False, reset=1))[0].quality == -1


def test_generic_quality_is_unchanged():
    s = PoseStreamer("", 2, link=ListLink())
    assert s.build_messages(est())[0].quality == pose_out.quality_from_sigma(
        math.sqrt(0.025), 0.5)
    assert s.build_messages(est(valid=False, cov=np.diag([0.09, 0.09, 0.01])))[0].quality == -1


def test_timesync_answers_requests_and_estimates_the_offset():
    from colloc.transport.timesync import TimeSync

    ts = TimeSync()
    assert ts.handle(0, 123, now_ns=5_000) == (5_000, 123)  # a request: answered at once
    assert ts.offset_ns is None
    offset = 7_000_000_000  # the autopilot's clock is 7 s ahead
    rtts = [4_000_000, 1_000_000, 9_000_000, 2_000_000]
    t = 1_000_000_000
    for k, rtt in enumerate(rtts):
        ts1 = ts.request(t)
        # asymmetric legs on the slow samples: the fastest round trip is the one trusted
        there = rtt // 2 if rtt < 3_000_000 else rtt // 4
        assert ts.handle(ts1 + there + offset, ts1, now_ns=ts1 + rtt) is None
        t += 100_000_000 * (k + 1)
    assert ts.converged and ts.offset_ns == offset and ts.rtt_ns == 1_000_000
    assert ts.to_autopilot_us(10) == 10 + offset // 1000
    assert ts.handle(99, 424242, now_ns=t) is None and ts.rejected == 1  # not our request


def test_streamer_talks_timesync_and_sets_the_origin_with_a_udp_autopilot(udp_port):
    """A stand-in autopilot on a real UDP socket (pymavlink): HEARTBEAT, answers our TIMESYNC
    with its boot clock, asks its own, and reports GPS_GLOBAL_ORIGIN once it gets one."""
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{udp_port}", dialect="common",
                                      source_system=1, source_component=1)
    boot = time.monotonic_ns()
    clock = {"us": 1_700_000_000_000_000}
    s = PoseStreamer(f"udpout:127.0.0.1:{udp_port}", 2,
                     PoseOutConfig(autopilot_type="ardupilot",
                                   origin_lla=(-35.363262, 149.165237, 584.0)),
                     clock_us=lambda: clock["us"], source=lambda t: est(t_us=t))
    got = {"origin": None, "answers": 0, "odometry": []}
    try:
        t_end = time.monotonic() + 20.0
        now = 0.0
        while time.monotonic() < t_end and not (
                got["origin"] and s.timesync.converged and got["answers"] and
                got["odometry"] and got["odometry"][-1] < 10**15):
            now += 0.02
            clock["us"] += 20_000
            s.run_pending(now)
            time.sleep(0.002)
            while (m := conn.recv_match(blocking=False)) is not None:
                ap_ns = time.monotonic_ns() - boot + 1  # the autopilot's clock: since its boot
                kind = m.get_type()
                if kind == "HEARTBEAT":
                    conn.mav.heartbeat_send(10, 3, 0, 0, 3)  # GROUND_ROVER, ARDUPILOTMEGA
                    conn.mav.timesync_send(0, ap_ns)
                elif kind == "TIMESYNC" and m.tc1 == 0:
                    conn.mav.timesync_send(ap_ns, m.ts1)
                elif kind == "TIMESYNC":
                    got["answers"] += 1
                elif kind == "SET_GPS_GLOBAL_ORIGIN":
                    got["origin"] = (m.latitude, m.longitude, m.altitude)
                    conn.mav.gps_global_origin_send(m.latitude, m.longitude, m.altitude, 0)
                elif kind == "ODOMETRY":
                    got["odometry"].append(m.time_usec)
        assert got["origin"] == (-353632620, 1491652370, 584000)
        assert s.autopilot_origin == pytest.approx((-35.363262, 149.165237, 584.0))
        assert s.autopilot_sysid == 1 and got["answers"] >= 1
        assert s.timesync.converged, (s.timesync.replies, s.timesync.rejected, s.received)
        # time_usec moved into the autopilot's boot-time base (small), from UNIX-like before
        assert got["odometry"][0] > 10**15 and got["odometry"][-1] < 10**15
        n_origin = s.sent["set_gps_global_origin"]
        for _ in range(100):  # the origin is known now: no more SET_GPS_GLOBAL_ORIGIN
            now += 0.05
            s.run_pending(now)
        assert s.sent["set_gps_global_origin"] == n_origin
    finally:
        s.close()
        conn.close()


def test_swarm_toml_autopilot_type_and_origin(tmp_path):
    from colloc.hub import swarm

    base = {"anchor": [{"id": 1, "x_m": 0.0, "y_m": 0.0, "phi_rad": 0.0}]}
    cfg = swarm.from_dict({**base, "unit": [{"id": 2, "autopilot_type": "ardupilot",
                                             "origin_lla": [-35.36, 149.16, 584]}]})
    assert cfg.units[0].autopilot_type == "ardupilot"
    assert cfg.units[0].origin_lla == (-35.36, 149.16, 584.0)
    assert swarm.from_dict({**base, "unit": [{"id": 2}]}).units[0].autopilot_type == "generic"
    with pytest.raises(ConfigError, match=r"unit\[0\]: autopilot_type"):
        swarm.from_dict({**base, "unit": [{"id": 2, "autopilot_type": "APM"}]})
    with pytest.raises(ConfigError, match="origin_lla"):
        swarm.from_dict({**base, "unit": [{"id": 2, "origin_lla": [1.0, 2.0]}]})


def test_unit_toml_autopilot_type(tmp_path):
    import tomllib
    from pathlib import Path

    from colloc.unit import config as unit_config

    example = Path(__file__).resolve().parents[2] / "docs" / "unit.example.toml"
    data = tomllib.loads(example.read_text())
    data["mavlink"] = {"autopilot_type": "px4", "origin_lla": [47.4, 8.5, 400.0]}
    cfg = unit_config.from_dict(data, tmp_path / "unit.toml")
    assert cfg.mavlink.autopilot_type == "px4" and cfg.mavlink.origin_lla == (47.4, 8.5, 400.0)
    assert unit_config.from_dict({**data, "mavlink": {}}, tmp_path / "u.toml").mavlink \
        .autopilot_type == "generic"
    with pytest.raises(ConfigError, match=r"\[mavlink\] autopilot_type"):
        unit_config.from_dict({**data, "mavlink": {"autopilot_type": "apm"}},
                              tmp_path / "unit.toml")
    with pytest.raises(ConfigError, match=r"\[mavlink\] origin_lla"):
        unit_config.from_dict({**data, "mavlink": {"origin_lla": [0, 0, 1]}},
                              tmp_path / "unit.toml")


def test_sim_out_realtime_waits_for_the_wall_clock_and_fast_does_not(udp_port):
    from colloc.transport.sim_out import open_sim_out

    wall = {"t": 100.0}
    slept = []

    def sleep(dt):
        slept.append(dt)
        wall["t"] += dt

    e = {2: PoseEstimate(2, 0, Pose2(0.0, 0.0, 0.0), np.eye(3) * 1e-3)}
    paced = open_sim_out(f"udpout:127.0.0.1:{udp_port}", [2], realtime=True, sleep=sleep,
                         monotonic=lambda: wall["t"])
    fast = open_sim_out(f"udpout:127.0.0.1:{udp_port}", [2], sleep=sleep,
                        monotonic=lambda: wall["t"])
    try:
        for k in range(100):  # 10 simulated seconds in 0.1 s steps, computed "instantly"
            paced.step(100_000 * k, e)
        assert wall["t"] == pytest.approx(100.0 + 9.9) and len(slept) == 99
        wall["t"] += 5.0  # the simulation falls 5 s behind: it is not slowed further
        paced.step(100_000 * 100, e)
        assert paced.behind_s == pytest.approx(4.9)
        slept.clear()
        for k in range(100):
            fast.step(100_000 * k, e)
        assert slept == []
    finally:
        paced.close()
        fast.close()


def test_hub_with_the_ardupilot_profile_streams_its_frames_and_replays_them(tmp_path):
    """swarm.toml autopilot_type = "ardupilot" -> the hub's streamer (LOCAL_FRD, TIMESYNC with
    a stand-in autopilot, time_usec in its clock) -> tlog -> replay rebuilds every frame."""
    import io
    import json

    from mavhelpers import StandInEngine, free_udp_port

    from colloc.base.types import Observation
    from colloc.hub import replay, swarm
    from colloc.hub.node import Hub
    from colloc.transport.bus import ObservationPublisher

    listen, ap_port = free_udp_port(), free_udp_port()
    (tmp_path / "swarm.toml").write_text(f"""
[swarm]
listen = "udpin:127.0.0.1:{listen}"
tlog = "hub.tlog"
[[unit]]
id = 2
autopilot = "udpout:127.0.0.1:{ap_port}"
autopilot_type = "ardupilot"
origin_lla = [47.397742, 8.545594, 488.0]
[[anchor]]
id = 1
x_m = 1.0
y_m = 1.0
phi_rad = 0.0
""")
    cfg = swarm.load(tmp_path / "swarm.toml")
    hub = Hub(cfg, engine=StandInEngine(cfg.unit_ids, cfg.anchors), out=io.StringIO())
    ap = mavutil.mavlink_connection(f"udpin:127.0.0.1:{ap_port}", dialect="common",
                                    source_system=1, source_component=1)
    pub = ObservationPublisher([f"udpout:127.0.0.1:{listen}"], None, system_id=1)
    boot = time.monotonic_ns()
    odo, origin = [], None
    try:
        end = time.monotonic() + 2.5
        t_obs = 0.0
        while time.monotonic() < end:
            if time.monotonic() >= t_obs:
                t_obs = time.monotonic() + 0.02
                pub.send(Observation(1, 2, time.time_ns() // 1000, 5.0, 0.6435, 1e-4, 1e-5))
            hub.step(max_wait_s=0.005)
            while (m := ap.recv_match(blocking=False)) is not None:
                ap_ns = time.monotonic_ns() - boot + 1
                if m.get_type() == "HEARTBEAT":
                    ap.mav.heartbeat_send(10, 3, 0, 0, 3)
                elif m.get_type() == "TIMESYNC" and m.tc1 == 0:
                    ap.mav.timesync_send(ap_ns, m.ts1)
                elif m.get_type() == "SET_GPS_GLOBAL_ORIGIN":
                    origin = (m.latitude, m.longitude)
                elif m.get_type() == "ODOMETRY":
                    odo.append(m)
    finally:
        hub.close()
        pub.close()
        ap.close()
    assert origin == (473977420, 85455940)
    assert odo and all((m.frame_id, m.child_frame_id) == (20, 12) for m in odo)
    assert odo[0].time_usec > 10**15 > odo[-1].time_usec  # UNIX first, then ArduPilot's clock
    record = json.loads((tmp_path / "hub.tlog.json").read_text())
    assert record["streams"]["2"]["autopilot_type"] == "ardupilot"
    res = replay.replay(tmp_path / "hub.tlog", record, engine_factory=StandInEngine)
    assert res.poses >= len(odo) and res.pose_mismatches == 0, res.first_mismatch
    record["streams"]["2"]["autopilot_type"] = "generic"  # the frames really are compared
    res_g = replay.replay(tmp_path / "hub.tlog", record, engine_factory=StandInEngine)
    assert res_g.pose_mismatches == res_g.poses > 0

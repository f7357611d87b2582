"""PoseStreamer: frames, covariance, schedule, and a real pymavlink receiver with signing."""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest
from pymavlink import mavutil

from colloc.errors import ConfigError
from colloc.mavlink import pose_out
from colloc.mavlink.pose_out import PoseStreamer, enu_to_ned
from colloc.types import Pose2, PoseEstimate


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
    n, e, d, y = enu_to_ned(3.0, 4.0, 0.5, phi)
    assert (n, e, d) == (4.0, 3.0, -0.5)
    assert -math.pi < y <= math.pi
    assert math.isclose(math.remainder(y - yaw, 2 * math.pi), 0.0, abs_tol=1e-12)


def test_enu_to_ned_facing_east_is_yaw_90_deg_clockwise_from_north():
    # phi = 0 faces +x = east; NED yaw is clockwise from north: +90 deg
    assert enu_to_ned(0, 0, 0, 0.0)[3] == pytest.approx(math.pi / 2)
    # facing north-west (phi = 135 deg) is yaw -45 deg
    assert enu_to_ned(0, 0, 0, 3 * math.pi / 4)[3] == pytest.approx(-math.pi / 4)


def test_covariance_is_permuted_and_heading_sign_flipped():
    c = np.array([[0.01, 0.002, 0.001], [0.002, 0.04, -0.003], [0.001, -0.003, 0.0025]])
    ned = pose_out.planar_cov_to_ned(c)
    assert ned[0, 0] == 0.04 and ned[1, 1] == 0.01 and ned[2, 2] == 0.0025
    assert ned[0, 1] == 0.002
    assert ned[0, 2] == pytest.approx(0.003)  # cov(north, yaw) = -cov(y, phi)
    assert ned[1, 2] == pytest.approx(-0.001)


def test_odometry_fields_position_quaternion_and_21_float_covariance():
    link = ListLink()
    s = PoseStreamer("", 2, link=link, z_m=0.2, messages=("odometry", "vision_position_estimate"))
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
    s = PoseStreamer("", 2, link=ListLink(), mount_offset_m=(0.5, 0.0, 0.3))
    # sensor at (1, 2) facing north (phi = 90 deg); robot centre is 0.5 m south of it
    (odo,) = s.build_messages(est(x=1.0, y=2.0, phi=math.pi / 2))
    assert odo.x == pytest.approx(1.5) and odo.y == pytest.approx(1.0)
    # heading uncertainty now moves the reported point: east variance grows
    assert odo.pose_covariance[6] > 0.01


def test_mount_yaw_turns_the_sensor_heading_into_the_robot_heading():
    # the sensor's zero direction points 0.4 rad left of the robot's forward axis
    s = PoseStreamer("", 2, link=ListLink(), mount_offset_m=(0.5, 0.0, 0.3), mount_yaw_rad=0.4)
    (odo,) = s.build_messages(est(x=1.0, y=2.0, phi=math.pi / 2 + 0.4))
    w, qx, qy, qz = odo.q
    yaw_ned = math.atan2(2 * (w * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    assert yaw_ned == pytest.approx(0.0, abs=1e-6)  # the robot faces north
    # the lever arm is along the robot's forward axis, not the sensor's zero direction
    assert odo.x == pytest.approx(1.5) and odo.y == pytest.approx(1.0)
    with pytest.raises(ConfigError, match="mount_yaw_rad"):
        PoseStreamer("", 2, link=ListLink(), mount_yaw_rad=math.nan)


def test_quality_minus_one_when_lost_and_no_vision_estimate():
    s = PoseStreamer("", 2, link=ListLink(), messages=("odometry", "vision_position_estimate"))
    msgs = s.build_messages(est(valid=False))
    assert [m.get_type() for m in msgs] == ["ODOMETRY"]
    assert msgs[0].quality == -1


def test_reset_counter_bumps_on_jumps_and_follows_the_engine():
    s = PoseStreamer("", 2, link=ListLink(), jump_m=0.5)
    r0 = s.build_messages(est(x=1.0))[0].reset_counter
    r1 = s.build_messages(est(x=1.1))[0].reset_counter
    r2 = s.build_messages(est(x=3.0))[0].reset_counter  # 1.9 m jump
    r3 = s.build_messages(est(x=3.0, reset=1))[0].reset_counter  # the engine reset
    assert r0 == r1 and r2 == r1 + 1 and r3 == r2 + 1


def test_deadline_schedule_has_no_drift_and_heartbeat_is_1hz():
    link = ListLink()
    s = PoseStreamer("", 2, link=link, rate_hz=30.0, source=lambda t: est(t_us=t),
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
    s = PoseStreamer("", 2, link=ListLink(), rate_hz=10.0, source=lambda t: est(t_us=t))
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
        PoseStreamer("", 2, link=ListLink(), **kw)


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
    streams = [PoseStreamer(f"udpout:127.0.0.1:{p}", 2, rate_hz=50.0, key=key,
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
    s = PoseStreamer(f"serial:{name}:921600", 2, rate_hz=10.0, source=lambda t: est(t_us=t))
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

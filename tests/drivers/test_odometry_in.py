"""Wheel odometry in: MAVLink ODOMETRY from a real pymavlink sender over UDP (the robot base's
driver, as mavros' odometry plugin sends it), signed and not, good and bad."""

from __future__ import annotations

import math
import socket
import time

import pytest

from colloc.base.errors import ConfigError
from colloc.transport.odometry_in import MavlinkWheelOdometry

KEY = bytes(range(32))
FRD, LOCAL_NED = 12, 1


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def base(monkeypatch):
    """A pymavlink link posing as the robot base's driver (system 7, component 191)."""
    monkeypatch.setenv("MAVLINK20", "1")  # ODOMETRY (id 331) and signatures need MAVLink 2
    from pymavlink import mavutil

    port = _port()
    links = []

    def connect(system=7, component=191, key=None):
        link = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", dialect="common",
                                          source_system=system, source_component=component)
        if key is not None:
            link.setup_signing(key, sign_outgoing=True)
        links.append(link)
        return link

    yield port, connect
    for link in links:
        link.close()


def send(link, vx, yawspeed, child=FRD):
    nan21 = [math.nan] + [0.0] * 20
    link.mav.odometry_send(int(time.time() * 1e6), LOCAL_NED, child, 0.0, 0.0, 0.0,
                           [1.0, 0.0, 0.0, 0.0], vx, 0.0, 0.0, 0.0, 0.0, yawspeed, nan21,
                           nan21, 0, 0, 0)


def poll_until(odo, done, timeout_s=2.0):
    end = time.monotonic() + timeout_s
    sample = None
    while time.monotonic() < end:
        sample = odo.poll()
        if done(sample):
            return sample
        time.sleep(0.01)
    return sample


def test_forward_speed_and_counter_clockwise_yaw_rate(base):
    port, connect = base
    odo = MavlinkWheelOdometry(f"udpin:127.0.0.1:{port}", 7)
    try:
        link = connect()
        send(link, 0.4, -0.25)  # FRD: a negative yaw rate turns left (counter-clockwise)
        t0 = odo._clock_us()
        sample = poll_until(odo, lambda s: s is not None)
        assert sample is not None
        t_us, v, omega = sample
        assert v == pytest.approx(0.4) and omega == pytest.approx(0.25)
        assert abs(t_us - t0) < 2_000_000  # stamped on the unit's clock at arrival
        assert odo.counters["accepted"] == 1
    finally:
        odo.close()


def test_wrong_sources_frames_and_nan_are_counted_not_used(base):
    port, connect = base
    odo = MavlinkWheelOdometry(f"udpin:127.0.0.1:{port}", 7, component_id=191)
    try:
        send(connect(system=1), 9.0, 0.0)  # the autopilot's own estimate: never fed back
        send(connect(component=1), 9.0, 0.0)
        good = connect()
        send(good, 9.0, 0.0, child=LOCAL_NED)  # a world-frame velocity, not the body twist
        send(good, math.nan, 0.0)
        poll_until(odo, lambda s: sum(odo.counters.values()) >= 4)
        assert odo.poll() is None
        assert odo.counters == {"accepted": 0, "wrong_source": 2, "not_body_frame": 1,
                                "nonfinite": 1, "stale": 0}
    finally:
        odo.close()


def test_signed_input_rejects_unsigned_and_forged(base):
    port, connect = base
    odo = MavlinkWheelOdometry(f"udpin:127.0.0.1:{port}", 7, key=KEY)
    try:
        send(connect(), 5.0, 0.0)  # unsigned
        send(connect(key=bytes(32)), 5.0, 0.0)  # another key
        send(connect(key=KEY), 0.2, 0.1)
        sample = poll_until(odo, lambda s: s is not None)
        assert sample is not None and sample[1] == pytest.approx(0.2)
        assert odo.link_counters["unsigned"] == 1 and odo.link_counters["bad_signature"] == 1
        assert odo.counters["accepted"] == 1
    finally:
        odo.close()


def test_a_quiet_base_goes_stale_once_then_recovers(base):
    port, connect = base
    now = [0]
    odo = MavlinkWheelOdometry(f"udpin:127.0.0.1:{port}", 7, max_age_s=0.5,
                               clock_us=lambda: now[0])
    try:
        link = connect()
        send(link, 0.3, 0.0)
        assert poll_until(odo, lambda s: s is not None) is not None
        now[0] += 600_000  # nothing for 0.6 s
        assert odo.poll() is None and odo.poll() is None
        assert odo.counters["stale"] == 1
        send(link, 0.1, 0.0)
        sample = poll_until(odo, lambda s: s is not None)
        assert sample == (now[0], pytest.approx(0.1), pytest.approx(0.0))
    finally:
        odo.close()


def test_bad_arguments():
    with pytest.raises(ConfigError):
        MavlinkWheelOdometry("udpin:127.0.0.1:0", 0)
    with pytest.raises(ConfigError):
        MavlinkWheelOdometry("udpin:127.0.0.1:0", 7, max_age_s=0.0)
    with pytest.raises(ConfigError):
        MavlinkWheelOdometry("serial:/dev/ttyTHS1:921600", 7)

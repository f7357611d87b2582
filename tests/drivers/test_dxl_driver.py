"""Our driver against the XL430 emulator over a real pseudo-terminal and pyserial."""

import math
import time

import pytest

from colloc.base.errors import BusError, ConfigError, DeviceTimeout, PacketError, ServoError
from colloc.drivers.dxl_control_table import HardwareError, OperatingMode
from colloc.drivers.dxl_protocol import ErrorCode
from colloc.drivers.dynamixel import Dynamixel, DynamixelPanServo, PanServoSetup
from colloc.drivers.emulate import XL430Emulator
from colloc.drivers.interfaces import PanServo

# generous latency: eight engineers share two cores, and a late reply must not fail a test
LATENCY_S = 0.5


@pytest.fixture
def emu():
    with XL430Emulator([1, 2], 57600, reboot_time_s=0.05) as emulator:
        yield emulator


@pytest.fixture
def bus(emu):
    with Dynamixel.open(emu.port_path, 57600, latency_s=LATENCY_S) as b:
        yield b


def test_ping_model_and_defaults(bus):
    info = bus.ping(1)
    assert (info.dxl_id, info.model_number) == (1, 1060)
    assert bus.model_number(2) == 1060
    assert bus.operating_mode(1) == OperatingMode.POSITION
    assert bus.present_position(1) == 2048
    assert bus.present_position_rad(1) == pytest.approx(math.pi)
    assert not bus.torque_enabled(1) and not bus.is_moving(1)
    assert bus.hardware_error_status(1) == HardwareError.NONE


def test_change_id_answers_from_the_new_id(bus):
    info = bus.change_id(1, 7)
    assert (info.dxl_id, info.model_number) == (7, 1060)
    assert bus.read_field(7, "id") == 7
    with pytest.raises(DeviceTimeout):
        bus.ping(1)  # the old id is gone
    with pytest.raises(ConfigError, match="already taken"):
        bus.change_id(7, 2)  # servo 2 is on the bus
    with pytest.raises(ConfigError):
        bus.change_id(7, 253)
    assert bus.ping(2).dxl_id == 2 and bus.ping(7).dxl_id == 7


def test_goal_profile_and_motion(bus, emu):
    bus.set_torque(1, True)
    assert bus.torque_enabled(1)
    bus.set_profile_velocity(1, 150)
    assert bus.profile_velocity(1) == 150
    t0 = time.monotonic()
    bus.set_goal_position(1, 3048)
    assert bus.goal_position(1) == 3048
    assert bus.is_moving(1)
    time.sleep(0.2)
    start, counts = bus.present_position(1), 0
    dt = time.monotonic() - t0
    speed = 150 * 0.229 / 60 * 4096  # counts per second
    # moved at the profile velocity (bounds widened for the read's own time on the wire)
    assert 2048 + 0.5 * speed * 0.2 < start <= min(3048, 2048 + speed * dt + 5)
    deadline = time.monotonic() + 5.0
    while bus.is_moving(1) and time.monotonic() < deadline:
        time.sleep(0.05)
    counts = bus.present_position(1)
    assert counts == 3048 and not bus.is_moving(1)
    bus.set_goal_position_rad(1, math.pi / 2)
    assert bus.goal_position(1) == 1024


def test_operating_mode_switch_turns_torque_off_first(bus):
    bus.set_torque(1, True)
    with pytest.raises(ServoError) as info:
        bus.write_field(1, "operating_mode", 4)  # the raw write hits the ROM lock
    assert info.value.error is ErrorCode.ACCESS and not info.value.hardware_alert
    bus.set_operating_mode(1, OperatingMode.EXTENDED_POSITION)
    assert bus.operating_mode(1) == OperatingMode.EXTENDED_POSITION
    bus.set_torque(1, True)
    bus.set_profile_velocity(1, 0)  # as fast as the Velocity Limit allows
    bus.set_goal_position(1, -2000)  # multi-turn
    deadline = time.monotonic() + 10.0
    while bus.is_moving(1) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert bus.present_position(1) == -2000


def test_sync_read_and_write_several_ids(bus):
    bus.sync_write_field("torque_enable", {1: 1, 2: 1})
    bus.sync_write_field("profile_velocity", {1: 0, 2: 0})
    bus.sync_set_goal_positions({1: 1000, 2: 3000})
    assert bus.sync_read_field([1, 2], "goal_position") == {1: 1000, 2: 3000}
    deadline = time.monotonic() + 5.0
    while any(bus.sync_read_field([1, 2], "moving").values()) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert bus.sync_present_positions([2, 1]) == {1: 1000, 2: 3000}
    raw = bus.sync_read([1, 2], 0, 3)
    assert raw[1][:2] == raw[2][:2] == (1060).to_bytes(2, "little")


def test_field_guards(bus):
    with pytest.raises(ConfigError):
        bus.write_field(1, "present_position", 0)
    with pytest.raises(ConfigError):
        bus.write_field(1, "torque_enable", 3)
    with pytest.raises(ConfigError):
        bus.sync_write(116, {1: b"\x00" * 4, 2: b"\x00" * 2})
    with pytest.raises(ConfigError):
        bus.set_profile_velocity_rad_s(1, -1.0)


def test_dropped_replies_time_out_after_retries(emu):
    with Dynamixel.open(emu.port_path, 57600, latency_s=0.05, retries=2) as bus:
        emu.inject(1, drop_replies=3)
        with pytest.raises(DeviceTimeout):
            bus.ping(1)
        assert bus.counters["retries"] == 2 and emu.counters["dropped"] == 3
        emu.inject(1, drop_replies=2)  # two lost, the third try gets through
        assert bus.ping(1).model_number == 1060
        assert bus.counters["retries"] == 4


def test_corrupt_crc_raises_packet_error(emu, bus):
    emu.inject(1, corrupt_crc=3)
    with pytest.raises(PacketError):
        bus.present_position(1)
    assert bus.counters["corrupt"] == 3
    emu.inject(1, corrupt_crc=1)
    assert bus.present_position(1) == 2048  # one bad reply is absorbed by a retry


def test_error_byte_raises_servo_error(emu, bus):
    emu.inject(2, error_replies=1, error_code=ErrorCode.RESULT_FAIL)
    with pytest.raises(ServoError) as info:
        bus.set_goal_position(2, 100)
    assert info.value.error is ErrorCode.RESULT_FAIL
    assert bus.counters["retries"] == 0  # a status error is an answer, not a transport fault


def test_hardware_alert_then_reboot(emu, bus):
    bus.set_torque(1, True)
    emu.servo(1).set_hardware_error(HardwareError.OVERHEATING | HardwareError.OVERLOAD)
    with pytest.raises(ServoError) as info:
        bus.present_position(1)
    assert info.value.hardware_alert
    assert bus.hardware_error_status(1) == HardwareError.OVERHEATING | HardwareError.OVERLOAD
    bus.reboot(1)  # waits out the emulated boot time by pinging
    assert bus.hardware_error_status(1) == HardwareError.NONE
    assert not bus.torque_enabled(1)


def test_pan_servo_position_mode(emu, bus):
    servo = DynamixelPanServo(bus, 1, zero_offset_counts=2048, direction=-1)
    assert isinstance(servo, PanServo)
    servo.start(PanServoSetup(profile_velocity_rad_s=5.0))
    angle, t_us = servo.present_angle()
    assert angle == pytest.approx(0.0) and t_us > 0
    servo.set_goal_angle(math.pi / 2)  # CCW is negative counts with direction -1
    assert bus.goal_position(1) == 1024
    deadline = time.monotonic() + 5.0
    while servo.is_moving() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert servo.present_angle()[0] == pytest.approx(math.pi / 2)
    servo.set_goal_angle(math.pi)  # exactly opposite the zero: count 0, never below
    assert bus.goal_position(1) == 0
    servo.set_goal_angle(-3 * math.pi / 2)  # wraps to +pi/2
    assert bus.goal_position(1) == 1024


def test_pan_servo_extended_mode_turns_the_short_way(emu, bus):
    servo = DynamixelPanServo(bus, 2, zero_offset_counts=0)
    servo.start(PanServoSetup(mode=OperatingMode.EXTENDED_POSITION, profile_velocity_rad_s=6.0))
    assert servo.mode == OperatingMode.EXTENDED_POSITION
    # at count 2048 (angle pi); going to -pi + 0.1 rad is a short step forward, not a full turn
    goal = servo.goal_counts(-math.pi + 0.1)
    assert goal == 2048 + round(0.1 / (2 * math.pi) * 4096)
    servo.set_goal_angle(-math.pi + 0.1)
    deadline = time.monotonic() + 5.0
    while servo.is_moving() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert bus.present_position(2) == goal
    assert servo.present_angle()[0] == pytest.approx(-math.pi + 0.1, abs=2e-3)
    assert servo.goal_counts(0.0, present_counts=4096 * 5 + 10) == 4096 * 5


def test_pan_servo_refuses_wrong_model_or_mode(bus):
    with pytest.raises(ConfigError, match="model"):
        DynamixelPanServo(bus, 1).start(PanServoSetup(expect_model=1030))
    bus.set_operating_mode(1, OperatingMode.VELOCITY)
    with pytest.raises(ConfigError, match="VELOCITY"):
        DynamixelPanServo(bus, 1).start()
    with pytest.raises(ConfigError):
        DynamixelPanServo(bus, 1, direction=2)
    with pytest.raises(ConfigError):
        DynamixelPanServo(bus, 1).goal_counts(float("nan"))


def test_pan_servo_open_and_close(emu):
    servo = DynamixelPanServo.open(emu.port_path, 57600, dxl_id=1,
                                   bus_kwargs={"latency_s": LATENCY_S})
    assert emu.servo(1).table[64] == 1
    servo.close()
    assert emu.servo(1).table[64] == 0
    # the unit runtime's spelling (colloc/unit/runtime.py): servo_id=
    servo = DynamixelPanServo.open(emu.port_path, baud=57600, servo_id=2,
                                   bus_kwargs={"latency_s": LATENCY_S})
    assert servo.dxl_id == 2 and emu.servo(2).table[64] == 1
    servo.close()


def test_open_bad_path_is_a_config_error():
    with pytest.raises(ConfigError):
        Dynamixel.open("/dev/does-not-exist-colloc")


def test_vanished_port_is_a_bus_error():
    emu = XL430Emulator([1]).start()
    bus = Dynamixel.open(emu.port_path, 57600, latency_s=0.1, retries=1)
    try:
        assert bus.ping(1).model_number == 1060
        emu.stop()  # the pty goes away under the open port, as an unplugged adapter does
        with pytest.raises((BusError, DeviceTimeout)):
            bus.ping(1)
        assert bus.counters["bus_errors"] + bus.counters["timeouts"] >= 1
    finally:
        bus.close()


def test_deadline_follows_baud_and_packet_length():
    class Port:  # never touched: deadline_s is arithmetic on the bus settings
        def close(self):
            pass

    slow = Dynamixel(Port(), 57600, latency_s=0.0, return_delay_s=0.0)
    fast = Dynamixel(Port(), 1_000_000, latency_s=0.0, return_delay_s=0.0)
    # a Present Position read: 14 bytes out, 15 back, 10 bits a byte
    assert slow.deadline_s(14, 15) == pytest.approx(29 * 10 / 57600)
    assert fast.deadline_s(14, 15) == pytest.approx(29 * 10 / 1e6)
    # a sync read of two servos waits for both replies and both return delays
    bus = Dynamixel(Port(), 57600, latency_s=0.034, return_delay_s=0.0005)
    assert bus.deadline_s(16, 15, replies=2) == pytest.approx(46 * 10 / 57600 + 0.001 + 0.034)
    with pytest.raises(ConfigError):
        Dynamixel(Port(), 0)

"""A real XL430-W250-T on a U2D2 / TTL adapter. Skipped unless COLLOC_HARDWARE=1.

    COLLOC_HARDWARE=1 COLLOC_DXL_PORT=/dev/ttyUSB0 [COLLOC_DXL_BAUD=57600] [COLLOC_DXL_ID=1] \\
        python3 -m pytest tests/drivers/test_dxl_hardware.py -m hardware -v

The servo turns by about 18 degrees and back: keep the horn free.
"""

import os
import time

import pytest

from colloc.drivers.dxl_control_table import MODEL_NUMBER_XL430_W250, OperatingMode
from colloc.drivers.dynamixel import Dynamixel, DynamixelPanServo

pytestmark = pytest.mark.hardware

STEP_COUNTS = 200  # ~17.6 degrees


@pytest.fixture(scope="module")
def bus():
    path = os.environ.get("COLLOC_DXL_PORT")
    if not path:
        pytest.skip("set COLLOC_DXL_PORT to the servo's serial port")
    baud = int(os.environ.get("COLLOC_DXL_BAUD", "57600"))
    with Dynamixel.open(path, baud) as b:
        yield b


@pytest.fixture(scope="module")
def dxl_id():
    return int(os.environ.get("COLLOC_DXL_ID", "1"))


def _wait_still(bus, dxl_id, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while bus.is_moving(dxl_id):
        assert time.monotonic() < deadline, "servo still moving after the timeout"
        time.sleep(0.02)


def test_ping_reports_an_xl430(bus, dxl_id):
    info = bus.ping(dxl_id)
    assert info.model_number == MODEL_NUMBER_XL430_W250
    assert bus.hardware_error_status(dxl_id) == 0


def test_step_and_back_at_profile_velocity(bus, dxl_id):
    assert bus.operating_mode(dxl_id) in (OperatingMode.POSITION, OperatingMode.EXTENDED_POSITION)
    bus.set_torque(dxl_id, True)
    try:
        bus.set_profile_velocity(dxl_id, 50)  # 11.5 rev/min
        start = bus.present_position(dxl_id)
        target = start + STEP_COUNTS if start < 2048 else start - STEP_COUNTS
        bus.set_goal_position(dxl_id, target)
        time.sleep(0.05)
        assert bus.is_moving(dxl_id)
        _wait_still(bus, dxl_id)
        assert abs(bus.present_position(dxl_id) - target) <= 5
        assert bus.sync_present_positions([dxl_id])[dxl_id] == pytest.approx(target, abs=5)
        bus.set_goal_position(dxl_id, start)
        _wait_still(bus, dxl_id)
        assert abs(bus.present_position(dxl_id) - start) <= 5
    finally:
        bus.set_torque(dxl_id, False)


def test_pan_servo_reads_an_angle(bus, dxl_id):
    servo = DynamixelPanServo(bus, dxl_id)
    angle, t_us = servo.present_angle()
    assert -3.1416 < angle <= 3.1416 and t_us > 0
    assert servo.is_moving() is False

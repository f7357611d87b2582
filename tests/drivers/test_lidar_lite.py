"""LIDAR-Lite v3 driver against the register-level fake bus."""

from __future__ import annotations

import os
import threading

import pytest

from colloc.base.errors import BusError, DeviceTimeout, MeasurementError
from colloc.drivers.fake_bus import BusFaults, FakeLidarBus
from colloc.drivers.lidar_lite import (
    CMD_MEASURE,
    CMD_MEASURE_BIAS,
    DEFAULT_ADDRESS,
    STATUS_HEALTH,
    STATUS_INVALID_SIGNAL,
    STATUS_PROCESS_ERROR,
    STATUS_REFERENCE_OVERFLOW,
    STATUS_SECONDARY_RETURN,
    STATUS_SIGNAL_OVERFLOW,
    LidarLite,
    LidarTiming,
    decode_status,
)


def test_reads_metres_and_stamps_capture_time():
    clock = iter(range(1000, 100000, 10))
    bus = FakeLidarBus(lambda t: 3.27)
    lidar = LidarLite(bus, clock_us=lambda: next(clock))
    reading = lidar.read()
    assert reading.range_m == pytest.approx(3.27)
    assert reading.t_capture_us == 1005  # midway between trigger and busy clear
    assert lidar.counters["readings"] == 1


def test_register_address_and_data_are_separate_transactions():
    bus = FakeLidarBus(lambda t: 1.0)
    LidarLite(bus).read()
    # trigger, then status address + read (>= 1 poll), then 0x8f address + 2-byte read
    assert bus.log[0] == ("w", bytes([0x00, CMD_MEASURE_BIAS]))
    assert bus.log[-2] == ("w", bytes([0x8F]))
    assert bus.log[-1] == ("r", 0x8F, 2)
    # every message was its own i2c_rdwr call: no combined write+read
    assert bus.transactions == len(bus.log)


def test_busy_bit_is_polled_until_clear():
    bus = FakeLidarBus(lambda t: 2.0, acquisition_s=0.005)
    lidar = LidarLite(bus, timing=LidarTiming(poll_interval_s=0.0005))
    assert lidar.read().range_m == pytest.approx(2.0)
    status_reads = [e for e in bus.log if e == ("r", 0x01, 1)]
    assert len(status_reads) >= 2  # saw busy at least once


def test_bias_correction_every_n_readings():
    bus = FakeLidarBus(lambda t: 4.0)
    lidar = LidarLite(bus, bias_every=5)
    for _ in range(12):
        lidar.read()
    expected = [CMD_MEASURE_BIAS if i % 5 == 0 else CMD_MEASURE for i in range(12)]
    assert bus.triggers == expected
    assert lidar.counters["bias_corrections"] == 3


def test_acquisition_settings_reach_the_registers():
    bus = FakeLidarBus()
    lidar = LidarLite(bus)
    lidar.configure(max_acquisition_count=0x1D, quick_termination=True, threshold_bypass=0x80)
    assert (bus.registers[0x02], bus.registers[0x04], bus.registers[0x1C]) == (0x1D, 0x00, 0x80)
    lidar.configure()
    assert (bus.registers[0x02], bus.registers[0x04], bus.registers[0x1C]) == (0x80, 0x08, 0x00)
    lidar.apply_preset("max_range")
    assert bus.registers[0x02] == 0xFF
    with pytest.raises(ValueError, match="preset"):
        lidar.apply_preset("warp_speed")
    with pytest.raises(ValueError):
        lidar.configure(max_acquisition_count=0)


def test_decode_status_names_every_fault():
    assert decode_status(STATUS_HEALTH) == []
    names = decode_status(STATUS_PROCESS_ERROR | STATUS_SECONDARY_RETURN | STATUS_SIGNAL_OVERFLOW
                          | STATUS_REFERENCE_OVERFLOW | STATUS_INVALID_SIGNAL)
    assert set(names) == {"process_error", "secondary_return", "signal_overflow",
                          "reference_overflow", "invalid_signal", "unhealthy"}


@pytest.mark.parametrize("status, name", [
    (STATUS_HEALTH | STATUS_INVALID_SIGNAL, "invalid_signal"),
    (STATUS_HEALTH | STATUS_PROCESS_ERROR, "process_error"),
    (STATUS_HEALTH | STATUS_SIGNAL_OVERFLOW, "signal_overflow"),
    (0, "unhealthy"),
])
def test_status_faults_raise_measurement_error_then_recover(status, name):
    bus = FakeLidarBus(lambda t: 6.0, faults=BusFaults(status_faults={2: int(status)}))
    lidar = LidarLite(bus)
    assert lidar.read().range_m == pytest.approx(6.0)
    with pytest.raises(MeasurementError, match=name):
        lidar.read()
    assert lidar.read().range_m == pytest.approx(6.0)
    assert lidar.counters[f"status_{name}"] == 1
    assert lidar.counters["rejected"] == 1


def test_benign_flags_are_counted_not_rejected():
    flags = int(STATUS_HEALTH | STATUS_SECONDARY_RETURN | STATUS_REFERENCE_OVERFLOW)
    bus = FakeLidarBus(lambda t: 2.5, faults=BusFaults(status_faults={1: flags}))
    lidar = LidarLite(bus)
    assert lidar.read().range_m == pytest.approx(2.5)
    assert lidar.counters["status_secondary_return"] == 1
    assert lidar.counters["status_reference_overflow"] == 1


def test_no_return_is_a_measurement_error():
    bus = FakeLidarBus(lambda t: None)
    with pytest.raises(MeasurementError, match="invalid_signal"):
        LidarLite(bus).read()


def test_fault_storm_every_tenth_transaction_fails():
    bus = FakeLidarBus(lambda t: 7.5, faults=BusFaults(fail_every=10))
    lidar = LidarLite(bus, timing=LidarTiming(retries=2))
    done = threading.Event()
    readings = []

    def run():
        readings.extend(lidar.read() for _ in range(200))
        done.set()

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    assert done.wait(30.0), "fault storm hung the driver"
    assert len(readings) == 200
    assert all(r.range_m == pytest.approx(7.5) for r in readings)
    assert bus.injected_errors > 50
    assert lidar.counters["bus_errors"] == bus.injected_errors
    assert lidar.counters["retries"] == bus.injected_errors
    assert lidar.counters["bus_failures"] == 0


def test_persistent_bus_failure_raises_bus_error_after_bounded_retries():
    bus = FakeLidarBus(faults=BusFaults(absent=True))
    lidar = LidarLite(bus, timing=LidarTiming(retries=3))
    with pytest.raises(BusError, match="4 attempts"):
        lidar.read()
    assert bus.transactions == 4
    assert lidar.counters["bus_failures"] == 1
    assert isinstance(BusError("x"), OSError)


def test_stuck_busy_times_out():
    bus = FakeLidarBus(faults=BusFaults(stuck_busy=True))
    lidar = LidarLite(bus, timing=LidarTiming(busy_timeout_s=0.02))
    with pytest.raises(DeviceTimeout, match="busy"):
        lidar.read()
    assert lidar.counters["timeouts"] == 1


def test_wrong_address_nacks_into_bus_error():
    bus = FakeLidarBus(address=0x63)
    with pytest.raises(BusError):
        LidarLite(bus, address=DEFAULT_ADDRESS, timing=LidarTiming(retries=1)).read()


def test_range_function_over_time_follows_the_fake_clock():
    t = [0.0]
    bus = FakeLidarBus(lambda t_s: 1.0 + t_s, acquisition_s=0.0, clock_s=lambda: t[0])
    lidar = LidarLite(bus)
    got = []
    for k in range(3):
        t[0] = float(k)
        got.append(lidar.read().range_m)
    assert got == pytest.approx([1.0, 2.0, 3.0])


def test_bad_arguments():
    with pytest.raises(ValueError):
        LidarLite(FakeLidarBus(), address=0x80)
    with pytest.raises(ValueError):
        LidarLite(FakeLidarBus(), bias_every=0)
    with pytest.raises(ValueError, match="retries must be >= 0"):
        LidarTiming(retries=-1)


@pytest.mark.hardware
def test_real_lidar_lite():
    lidar = LidarLite.open(int(os.environ.get("COLLOC_I2C_BUS", "1")))
    try:
        lidar.configure()
        readings = [lidar.read() for _ in range(20)]
    finally:
        lidar.close()
    assert all(0.05 <= r.range_m <= 40.0 for r in readings)
    stamps = [r.t_capture_us for r in readings]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)


def test_open_on_a_missing_bus_is_a_bus_error():
    with pytest.raises(BusError, match="cannot open I2C bus"):
        LidarLite.open(bus=250)

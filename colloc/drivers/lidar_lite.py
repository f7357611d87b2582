"""Garmin LIDAR-Lite v3 over I2C (smbus2), after Garmin's LIDAR-Lite v3 Operation Manual.

One measurement: write 0x04 (receiver bias correction) or 0x03 to ACQ_COMMAND, poll STATUS
bit 0 until clear (with a deadline), read the two distance bytes (cm, high byte first) from
0x8f (0x0f with auto-increment). The manual asks for the register address to be written and the
data read as separate transactions (stop, then start), not a repeated-start combined read, so
every register read here is one ``i2c_rdwr`` with the address, then one with the read.

The bus is injected (anything with smbus2's ``i2c_rdwr(*msgs)``); ``LidarLite.open`` builds a
real ``smbus2.SMBus``. ``colloc.drivers.fake_bus.FakeLidarBus`` is the register-level fake.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntFlag

from colloc.base.errors import BusError, DeviceTimeout, MeasurementError
from colloc.base.types import unix_us
from colloc.drivers.interfaces import RangeReading

DEFAULT_ADDRESS = 0x62

_REG_ACQ_COMMAND = 0x00
_REG_STATUS = 0x01
_REG_SIG_COUNT_VAL = 0x02  # maximum acquisition count
_REG_ACQ_CONFIG = 0x04
_REG_THRESHOLD_BYPASS = 0x1C
_REG_FULL_DELAY_HIGH = 0x0F
_REG_FULL_DELAY_LOW = 0x10
_AUTO_INCREMENT = 0x80
_REG_DISTANCE = _AUTO_INCREMENT | _REG_FULL_DELAY_HIGH  # 0x8f: both distance bytes

CMD_RESET = 0x00
CMD_MEASURE = 0x03  # without receiver bias correction (faster)
CMD_MEASURE_BIAS = 0x04  # with receiver bias correction

_ACQ_CONFIG_DEFAULT = 0x08
_ACQ_CONFIG_NO_QUICK_TERMINATION = 0x08  # bit 3: 0 = quick termination enabled


class Status(IntFlag):
    """Bits of the STATUS register (0x01)."""

    BUSY = 0x01
    REFERENCE_OVERFLOW = 0x02  # reference correlation data saturated (happens periodically)
    SIGNAL_OVERFLOW = 0x04  # return signal saturated (very strong, close target)
    INVALID_SIGNAL = 0x08  # no peak in the correlation record: no valid measurement
    SECONDARY_RETURN = 0x10  # a second return was seen in the correlation record
    HEALTH = 0x20  # 1 = reference and receiver bias are operational
    PROCESS_ERROR = 0x40  # a system error was detected during the measurement


STATUS_BUSY = Status.BUSY
STATUS_REFERENCE_OVERFLOW = Status.REFERENCE_OVERFLOW
STATUS_SIGNAL_OVERFLOW = Status.SIGNAL_OVERFLOW
STATUS_INVALID_SIGNAL = Status.INVALID_SIGNAL
STATUS_SECONDARY_RETURN = Status.SECONDARY_RETURN
STATUS_HEALTH = Status.HEALTH
STATUS_PROCESS_ERROR = Status.PROCESS_ERROR

# Flags that make a reading unusable by default; the others are counted only.
DEFAULT_REJECT = Status.PROCESS_ERROR | Status.INVALID_SIGNAL | Status.SIGNAL_OVERFLOW

# Garmin's preset configurations: (max acquisition count, ACQ_CONFIG, threshold bypass).
PRESETS = {
    "default": (0x80, 0x08, 0x00),
    "short_fast": (0x1D, 0x08, 0x00),
    "default_fast": (0x80, 0x00, 0x00),  # quick termination on
    "max_range": (0xFF, 0x08, 0x00),
    "high_sensitivity": (0x80, 0x08, 0x80),
    "low_sensitivity": (0x80, 0x08, 0xB0),
}


def decode_status(value: int) -> list[str]:
    """Names of the fault-like conditions in a STATUS byte (empty when healthy and clean)."""
    status = Status(value & 0x7F)
    names = [flag.name.lower() for flag in Status
             if flag not in (Status.BUSY, Status.HEALTH) and flag in status]
    if Status.HEALTH not in status:
        names.append("unhealthy")
    return names


@dataclass(frozen=True)
class LidarTiming:
    """How the driver waits on and retries the bus.

    retries : extra attempts for one transaction after an ``OSError`` before ``BusError``.
    busy_timeout_s : deadline for the busy bit to clear after a trigger (``DeviceTimeout``
        past it).
    poll_interval_s : sleep between two polls of the busy bit (0: poll back to back).
    """

    retries: int = 3
    busy_timeout_s: float = 0.05
    poll_interval_s: float = 0.0002

    def __post_init__(self):
        if self.retries < 0 or self.busy_timeout_s <= 0:
            raise ValueError("retries must be >= 0 and busy_timeout_s > 0")


DEFAULT_TIMING = LidarTiming()


class LidarLite:
    """LIDAR-Lite v3 rangefinder implementing ``colloc.drivers.interfaces.Rangefinder``.

    Parameters
    ----------
    bus : SMBus-like
        Provides ``i2c_rdwr(*msgs)`` with smbus2 ``i2c_msg`` messages.
    address : int
        7-bit I2C address (0x62 by default).
    bias_every : int
        Take a receiver-bias-corrected measurement (0x04) once every ``bias_every`` readings
        (Garmin suggests 100), 0x03 otherwise. The first reading is always bias-corrected.
    timing : LidarTiming
        Retries after a failed transaction, the busy deadline and the polling interval.
    reject : Status
        Status flags that make a reading a ``MeasurementError``; an unhealthy device always does.
    min_range_m : float
        A shorter reading is a ``MeasurementError`` (no target).
    clock_us : callable
        Time source for ``t_capture_us`` (microseconds), the unit's clock.
    """

    def __init__(self, bus, address: int = DEFAULT_ADDRESS, *, bias_every: int = 100,
                 timing: LidarTiming = DEFAULT_TIMING, reject: Status = DEFAULT_REJECT,
                 min_range_m: float = 0.05, clock_us: Callable[[], int] = unix_us):
        if not 0 <= address <= 0x7F:
            raise ValueError(f"I2C address must be 7-bit, got {address:#x}")
        if bias_every < 1:
            raise ValueError(f"bias_every must be >= 1, got {bias_every}")
        self.bus = bus
        self.address = address
        self.bias_every = bias_every
        self.retries = timing.retries
        self.busy_timeout_s = timing.busy_timeout_s
        self.poll_interval_s = timing.poll_interval_s
        self.reject = Status(reject)
        self.min_range_m = min_range_m
        self.clock_us = clock_us
        self.last_status = 0
        self._since_bias = bias_every  # forces bias correction on the first reading
        self.counters: dict[str, int] = {
            "readings": 0, "bias_corrections": 0, "transactions": 0, "bus_errors": 0,
            "retries": 0, "bus_failures": 0, "timeouts": 0, "rejected": 0,
        }

    @classmethod
    def open(cls, bus: int | str = 1, address: int = DEFAULT_ADDRESS, **kwargs) -> LidarLite:
        """Open ``/dev/i2c-<bus>`` with smbus2 and return a driver on it."""
        from smbus2 import SMBus

        try:
            smbus = SMBus(bus)
        except OSError as exc:
            raise BusError(f"cannot open I2C bus {bus!r}: {exc}") from exc
        return cls(smbus, address, **kwargs)

    def close(self) -> None:
        close = getattr(self.bus, "close", None)
        if close is not None:
            close()

    # -- transactions ---------------------------------------------------------------------

    def _transact(self, what: str, fn: Callable[[], object]):
        """Run one bus transaction, retrying on OSError; BusError after the last attempt."""
        for attempt in range(self.retries + 1):
            self.counters["transactions"] += 1
            try:
                return fn()
            except OSError as exc:
                self.counters["bus_errors"] += 1
                if attempt == self.retries:
                    self.counters["bus_failures"] += 1
                    raise BusError(f"LIDAR-Lite {self.address:#x}: {what} failed after "
                                   f"{self.retries + 1} attempts: {exc}") from exc
                self.counters["retries"] += 1
        raise AssertionError("unreachable")

    def write_register(self, register: int, value: int) -> None:
        from smbus2 import i2c_msg  # here: reading a unit.toml's [lidar] needs no I2C library

        msg = i2c_msg.write(self.address, [register & 0xFF, value & 0xFF])
        self._transact(f"write {register:#04x}", lambda: self.bus.i2c_rdwr(msg))

    def read_registers(self, register: int, length: int = 1) -> bytes:
        """Write the register address, stop, then read ``length`` bytes (separate transactions)."""
        from smbus2 import i2c_msg

        def pair():
            self.bus.i2c_rdwr(i2c_msg.write(self.address, [register & 0xFF]))
            msg = i2c_msg.read(self.address, length)
            self.bus.i2c_rdwr(msg)
            return bytes(msg)

        return self._transact(f"read {register:#04x}", pair)

    def read_status(self) -> int:
        return self.read_registers(_REG_STATUS, 1)[0]

    # -- configuration --------------------------------------------------------------------

    def configure(self, *, max_acquisition_count: int = 0x80, quick_termination: bool = False,
                  threshold_bypass: int = 0x00) -> None:
        """Acquisition settings: SIG_COUNT_VAL (0x02), ACQ_CONFIG (0x04) bit 3, threshold (0x1c).

        Fewer acquisitions measure faster and shorter; quick termination ends a measurement early
        when the peak is expected to saturate (faster at short range, a little less accurate).
        """
        if not 1 <= max_acquisition_count <= 0xFF:
            raise ValueError(f"max_acquisition_count must be 1..255, got {max_acquisition_count}")
        if not 0 <= threshold_bypass <= 0xFF:
            raise ValueError(f"threshold_bypass must be 0..255, got {threshold_bypass}")
        acq_config = _ACQ_CONFIG_DEFAULT & ~_ACQ_CONFIG_NO_QUICK_TERMINATION
        if not quick_termination:
            acq_config = _ACQ_CONFIG_DEFAULT
        self.write_register(_REG_SIG_COUNT_VAL, max_acquisition_count)
        self.write_register(_REG_ACQ_CONFIG, acq_config)
        self.write_register(_REG_THRESHOLD_BYPASS, threshold_bypass)

    def apply_preset(self, name: str) -> None:
        """One of Garmin's presets (``PRESETS``)."""
        try:
            count, acq_config, threshold = PRESETS[name]
        except KeyError:
            raise ValueError(
                f"unknown LIDAR-Lite preset {name!r}; one of {sorted(PRESETS)}") from None
        self.write_register(_REG_SIG_COUNT_VAL, count)
        self.write_register(_REG_ACQ_CONFIG, acq_config)
        self.write_register(_REG_THRESHOLD_BYPASS, threshold)

    def reset(self) -> None:
        """Reset the device to its default registers (re-initialisation takes ~22 ms)."""
        self.write_register(_REG_ACQ_COMMAND, CMD_RESET)
        self._since_bias = self.bias_every

    # -- measurement ----------------------------------------------------------------------

    def _wait_not_busy(self) -> int:
        deadline = time.monotonic() + self.busy_timeout_s
        while True:
            status = self.read_status()
            if not status & Status.BUSY:
                return status
            if time.monotonic() >= deadline:
                self.counters["timeouts"] += 1
                raise DeviceTimeout(f"LIDAR-Lite {self.address:#x} still busy after "
                                    f"{self.busy_timeout_s * 1e3:.0f} ms")
            if self.poll_interval_s > 0:
                time.sleep(self.poll_interval_s)

    def _check_status(self, status: int) -> None:
        self.last_status = status
        faults = decode_status(status)
        for name in faults:
            key = f"status_{name}"
            self.counters[key] = self.counters.get(key, 0) + 1
        if status & self.reject or not status & Status.HEALTH:
            self.counters["rejected"] += 1
            raise MeasurementError(f"LIDAR-Lite {self.address:#x}: no valid measurement "
                                   f"(status {status:#04x}: {', '.join(faults)})")

    def read(self) -> RangeReading:
        """Trigger one measurement and return it in metres, stamped mid-acquisition."""
        bias = self._since_bias >= self.bias_every
        self.write_register(_REG_ACQ_COMMAND, CMD_MEASURE_BIAS if bias else CMD_MEASURE)
        t_start_us = self.clock_us()
        if bias:
            self._since_bias = 0
            self.counters["bias_corrections"] += 1
        self._since_bias += 1
        status = self._wait_not_busy()
        t_end_us = self.clock_us()
        self._check_status(status)
        high, low = self.read_registers(_REG_DISTANCE, 2)
        range_m = ((high << 8) | low) / 100.0
        if range_m < self.min_range_m:
            self.counters["rejected"] += 1
            raise MeasurementError(f"LIDAR-Lite {self.address:#x}: range {range_m:.2f} m is "
                                   f"below {self.min_range_m:.2f} m (no target)")
        self.counters["readings"] += 1
        return RangeReading(range_m=range_m, t_capture_us=(t_start_us + t_end_us) // 2)

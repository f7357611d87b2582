"""A register-level fake I2C bus holding one LIDAR-Lite v3, for tests and the simulator.

It speaks smbus2's ``i2c_rdwr(*msgs)`` and follows the Operation Manual's semantics: a write
message sets the register pointer (bit 7 = auto-increment) and writes any further bytes; a read
message returns bytes from the pointer; writing 0x03/0x04 to ACQ_COMMAND starts a measurement,
STATUS bit 0 stays set for the acquisition time, then the distance registers (0x0f high, 0x10 low,
in cm) and the status flags take the new result. ``range_fn(t_s)`` says what the beam hits, so
the simulator can plug a noise model in; OSErrors and status faults are scriptable.
"""

from __future__ import annotations

import ctypes
import errno
import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

from smbus2.smbus2 import I2C_M_RD

from colloc.drivers.lidar_lite import (
    _AUTO_INCREMENT,
    _REG_ACQ_COMMAND,
    _REG_FULL_DELAY_HIGH,
    _REG_FULL_DELAY_LOW,
    _REG_SIG_COUNT_VAL,
    _REG_STATUS,
    CMD_MEASURE,
    CMD_MEASURE_BIAS,
    CMD_RESET,
    DEFAULT_ADDRESS,
    Status,
)

_DEFAULTS = {_REG_SIG_COUNT_VAL: 0x80, 0x04: 0x08, 0x1C: 0x00, _REG_STATUS: int(Status.HEALTH)}
_MAX_RANGE_CM = 4000  # 40 m


@dataclass(frozen=True)
class BusFaults:
    """What a ``FakeLidarBus`` does wrong (nothing by default).

    fail_every : every ``fail_every``-th transaction (one ``i2c_rdwr`` call) raises OSError
        (0 = never).
    fail_at : 1-based transaction numbers that raise OSError.
    status_faults : measurement number (1-based) -> STATUS byte the measurement ends with
        (instead of the normal HEALTH-only byte), a mapping or a callable, e.g.
        ``{3: HEALTH | INVALID_SIGNAL, 5: 0}`` (5: unhealthy).
    stuck_busy : the busy bit never clears (a hung device).
    absent : nothing answers at any address (every transaction NACKs).
    """

    fail_every: int = 0
    fail_at: Iterable[int] = ()
    status_faults: Mapping[int, int] | Callable[[int], int | None] | None = None
    stuck_busy: bool = False
    absent: bool = False


NO_FAULTS = BusFaults()


class FakeLidarBus:
    """A fake SMBus with one LIDAR-Lite v3 at ``address``.

    Parameters
    ----------
    range_fn : callable(t_s) -> float | None
        Distance in metres the beam measures at time ``t_s`` (the fake's clock); ``None`` or a
        non-finite value means no return (INVALID_SIGNAL set, distance 1 cm as the device does).
    acquisition_s : float
        How long BUSY stays set after a trigger at the default max acquisition count (0x80);
        scaled by the count actually configured.
    faults : BusFaults
        The faults it injects; they become the bus's attributes of the same names, which a
        test may change while it runs.
    """

    def __init__(self, range_fn: Callable[[float], float | None] = lambda t_s: 5.0, *,
                 address: int = DEFAULT_ADDRESS, acquisition_s: float = 0.0005,
                 faults: BusFaults = NO_FAULTS, clock_s: Callable[[], float] = time.monotonic):
        self.range_fn = range_fn
        self.address = address
        self.acquisition_s = acquisition_s
        self.fail_every = faults.fail_every
        self.fail_at = set(faults.fail_at)
        self.status_faults = faults.status_faults
        self.stuck_busy = faults.stuck_busy
        self.absent = faults.absent
        self.clock_s = clock_s
        self.registers = bytearray(256)
        self.transactions = 0
        self.injected_errors = 0
        self.measurements = 0
        self.triggers: list[int] = []  # command byte of every trigger (0x03 / 0x04)
        self.log: list[tuple] = []  # ("w", bytes) | ("r", register, length), per message
        self._pointer = 0
        self._busy_until: float | None = None
        self._pending: tuple[int, int] | None = None  # (status, distance_cm) when done
        self._reset()
        self.closed = False

    def _reset(self) -> None:
        self.registers[:] = bytes(256)
        for register, value in _DEFAULTS.items():
            self.registers[register] = value
        self._busy_until = None
        self._pending = None

    # -- smbus2 surface -------------------------------------------------------------------

    def i2c_rdwr(self, *msgs) -> None:
        self.transactions += 1
        n = self.transactions
        if self.absent:
            raise OSError(errno.ENXIO, "No such device or address")
        if n in self.fail_at or (self.fail_every and n % self.fail_every == 0):
            self.injected_errors += 1
            raise OSError(errno.EREMOTEIO, "Remote I/O error (injected)")
        for msg in msgs:
            if msg.addr != self.address:
                raise OSError(errno.ENXIO, f"no device at {msg.addr:#x}")
            if msg.flags & I2C_M_RD:
                data = self._read(msg.len)
                ctypes.memmove(msg.buf, data, msg.len)
            else:
                self._write(bytes(msg))

    def close(self) -> None:
        self.closed = True

    # -- device model ---------------------------------------------------------------------

    def _settle(self) -> None:
        """Finish a measurement whose acquisition time has passed."""
        if self._busy_until is None or self.stuck_busy or self.clock_s() < self._busy_until:
            return
        status, distance_cm = self._pending
        self.registers[_REG_STATUS] = status & ~Status.BUSY
        self.registers[_REG_FULL_DELAY_HIGH] = distance_cm >> 8
        self.registers[_REG_FULL_DELAY_LOW] = distance_cm & 0xFF
        self._busy_until = None
        self._pending = None

    def _write(self, data: bytes) -> None:
        self.log.append(("w", data))
        if not data:
            return
        self._pointer = data[0]
        for value in data[1:]:
            register = self._pointer & 0x7F
            self._store(register, value)
            if self._pointer & _AUTO_INCREMENT:
                self._pointer = _AUTO_INCREMENT | ((register + 1) & 0x7F)

    def _store(self, register: int, value: int) -> None:
        if register == _REG_ACQ_COMMAND:
            if value == CMD_RESET:
                self._reset()
            elif value in (CMD_MEASURE, CMD_MEASURE_BIAS):
                self._trigger(value)
            return
        if register == _REG_STATUS:
            return  # read-only
        self.registers[register] = value

    def _trigger(self, command: int) -> None:
        self.triggers.append(command)
        self.measurements += 1
        t_s = self.clock_s()
        range_m = self.range_fn(t_s)
        status = int(Status.HEALTH)
        if range_m is None or not math.isfinite(range_m):
            status |= Status.INVALID_SIGNAL
            distance_cm = 1
        else:
            distance_cm = max(0, min(_MAX_RANGE_CM, round(range_m * 100.0)))
        fault = self._fault_for(self.measurements)
        if fault is not None:
            status = fault
        count = self.registers[_REG_SIG_COUNT_VAL] or 0x80
        self._busy_until = t_s + self.acquisition_s * count / 0x80
        self._pending = (status, distance_cm)
        self.registers[_REG_STATUS] |= Status.BUSY

    def _fault_for(self, measurement: int) -> int | None:
        if self.status_faults is None:
            return None
        if callable(self.status_faults):
            return self.status_faults(measurement)
        return self.status_faults.get(measurement)

    def _read(self, length: int) -> bytes:
        self.log.append(("r", self._pointer, length))
        self._settle()
        out = bytearray()
        for _ in range(length):
            register = self._pointer & 0x7F
            out.append(self.registers[register])
            if self._pointer & _AUTO_INCREMENT:
                self._pointer = _AUTO_INCREMENT | ((register + 1) & 0x7F)
        return bytes(out)

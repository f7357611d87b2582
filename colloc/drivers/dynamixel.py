"""Dynamixel XL430-W250-T driver (Protocol 2.0) on an injected serial port, and a PanServo on top.

The port is anything with pyserial's ``write(bytes)``, ``read(n) -> bytes`` (returning what came
within its ``timeout``), ``reset_input_buffer()`` and ``close()``; :meth:`Dynamixel.open` builds
the real pyserial one. Every transaction waits against a deadline computed from the baud rate and
the bytes on the wire (plus the servo's Return Delay Time and the adapter's USB latency), retries
a bounded number of times, and then raises:

- :class:`BusError` when the port itself fails (adapter unplugged),

- :class:`DeviceTimeout` when no (complete) status packet came,
- :class:`PacketError` when only corrupt packets came,
- :class:`ServoError` when the servo answered with a non-zero error number, or with the hardware
  alert bit set (read :meth:`Dynamixel.hardware_error_status`, then :meth:`Dynamixel.reboot`).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

from colloc.base.errors import BusError, ConfigError, DeviceTimeout, PacketError, ServoError
from colloc.base.types import unix_us, wrap_angle
from colloc.drivers import dxl_control_table as ct
from colloc.drivers import dxl_protocol as proto
from colloc.drivers.dxl_control_table import HardwareError, OperatingMode
from colloc.drivers.dxl_protocol import ErrorCode, StatusPacket

try:  # pyserial's tcflush on a vanished tty raises termios.error, which is no OSError
    import termios

    _PORT_ERRORS: tuple[type[BaseException], ...] = (OSError, termios.error)
except ImportError:  # not POSIX
    _PORT_ERRORS = (OSError,)

DEFAULT_BAUD = 57600
# FTDI-based adapters (U2D2) deliver bytes every latency-timer tick (16 ms by default); the SDK
# budgets two ticks plus 2 ms. Lower it (sysfs latency_timer = 1) and pass latency_s to match.
DEFAULT_LATENCY_S = 0.034
_STATUS_OVERHEAD = 11  # header 4, id, len 2, inst, err, crc 2


@dataclass(frozen=True, slots=True)
class PingInfo:
    dxl_id: int
    model_number: int
    firmware_version: int


class Dynamixel:
    """One Protocol 2.0 bus: several servos (IDs) on one serial port.

    Parameters
    ----------
    port : pyserial-like object (see the module docstring); the driver owns it after this.
    baud : bits per second on the bus, used for the deadlines only.
    retries : extra attempts after a timeout or corrupt reply (not after a ServoError).
    latency_s : fixed allowance per transaction for the USB adapter and the OS.
    return_delay_s : the servos' Return Delay Time (9): 250 x 2 us = 0.5 ms by default.
    """

    def __init__(self, port, baud: int = DEFAULT_BAUD, *, retries: int = 2,
                 latency_s: float = DEFAULT_LATENCY_S, return_delay_s: float = 0.0005,
                 clock: Callable[[], float] = time.monotonic):
        if baud <= 0 or retries < 0 or latency_s < 0:
            raise ConfigError(f"bad bus settings baud={baud} retries={retries} latency={latency_s}")
        self.port = port
        self.baud = int(baud)
        self.retries = int(retries)
        self.latency_s = float(latency_s)
        self.return_delay_s = float(return_delay_s)
        self.clock = clock
        self.counters = {"transactions": 0, "retries": 0, "timeouts": 0, "corrupt": 0,
                         "stray_packets": 0, "servo_errors": 0, "bus_errors": 0}
        self._lock = threading.Lock()  # one transaction on the wire at a time

    @classmethod
    def open(cls, path: str, baud: int = DEFAULT_BAUD, **kwargs) -> Dynamixel:
        """Open ``path`` (``/dev/ttyUSB0``, ``/dev/serial/by-id/...``, a pty) with pyserial."""
        import serial

        try:
            port = serial.Serial(path, baudrate=baud, bytesize=8, parity="N", stopbits=1,
                                 timeout=0.002, write_timeout=1.0)
        except (serial.SerialException, ValueError) as exc:
            raise ConfigError(f"cannot open Dynamixel port {path!r}: {exc}") from exc
        return cls(port, baud, **kwargs)

    def close(self) -> None:
        self.port.close()

    def __enter__(self) -> Dynamixel:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # transport --------------------------------------------------------------------------------
    def deadline_s(self, tx_bytes: int, rx_bytes: int, replies: int = 1) -> float:
        """Seconds to wait for ``replies`` status packets of ``rx_bytes`` each (10 bits a byte)."""
        wire = (tx_bytes + rx_bytes * replies) * 10.0 / self.baud
        return wire + replies * self.return_delay_s + self.latency_s

    def _grace_s(self) -> float:
        return 32 * 10.0 / self.baud + 0.005

    def _send(self, packet: bytes) -> None:
        try:
            self.port.reset_input_buffer()  # a late reply to an earlier try must not be taken
            self.port.write(packet)
        except _PORT_ERRORS as exc:  # SerialException is an OSError (adapter unplugged)
            self.counters["bus_errors"] += 1
            raise BusError(f"serial write failed: {exc}") from exc

    def _read_some(self) -> bytes:
        try:
            waiting = getattr(self.port, "in_waiting", 0) or 0
            return self.port.read(max(1, min(waiting, 4096)))
        except _PORT_ERRORS as exc:
            self.counters["bus_errors"] += 1
            raise BusError(f"serial read failed: {exc}") from exc

    def _receive(self, ids: list[int], deadline: float,
                 allow_alert: bool) -> dict[int, StatusPacket]:
        parser = proto.PacketParser(status_only=True)
        pending = list(ids)
        got: dict[int, StatusPacket] = {}
        corrupt = 0
        while pending:
            try:
                packet = parser.next_packet()
            except PacketError:
                corrupt += 1
                if corrupt >= len(pending):
                    # each servo answers once: after as many bad frames as missing replies,
                    # wait only for what may still be in flight, then let the caller retry
                    deadline = min(deadline, self.clock() + self._grace_s())
                continue
            if packet is None:
                if self.clock() >= deadline:
                    break
                parser.feed(self._read_some())
                continue
            try:
                status = proto.as_status(packet)
            except PacketError:
                corrupt += 1
                continue
            if status.dxl_id not in pending:
                self.counters["stray_packets"] += 1
                continue
            pending.remove(status.dxl_id)
            got[status.dxl_id] = status
        if pending:
            if corrupt:
                self.counters["corrupt"] += 1
                raise PacketError(f"corrupt status packet(s) from servo(s) {pending}")
            self.counters["timeouts"] += 1
            raise DeviceTimeout(f"no status from servo(s) {pending} within the deadline "
                                f"({self.baud} baud)")
        for status in got.values():
            self._check(status, allow_alert)
        return got

    def _check(self, status: StatusPacket, allow_alert: bool) -> None:
        if status.error != ErrorCode.NONE or (status.hardware_alert and not allow_alert):
            self.counters["servo_errors"] += 1
            what = status.error.name if status.error else "hardware alert"
            hint = " (read Hardware Error Status (70); reboot to clear)" if status.hardware_alert \
                else ""
            raise ServoError(f"servo {status.dxl_id} answered {what}{hint}", error=status.error,
                             hardware_alert=status.hardware_alert)

    def transact(self, packet: bytes, ids: list[int], rx_params: int, *,
                 allow_alert: bool = False) -> dict[int, StatusPacket]:
        """Send ``packet`` and collect one status per id in ``ids`` (none: fire and forget)."""
        with self._lock:
            self.counters["transactions"] += 1
            if not ids:
                self._send(packet)
                return {}
            budget = self.deadline_s(len(packet), _STATUS_OVERHEAD + rx_params, len(ids))
            error: Exception | None = None
            for attempt in range(self.retries + 1):
                if attempt:
                    self.counters["retries"] += 1
                try:
                    self._send(packet)
                    return self._receive(ids, self.clock() + budget, allow_alert)
                except (DeviceTimeout, PacketError, BusError) as exc:
                    error = exc
            raise error

    # raw instructions -------------------------------------------------------------------------
    def ping(self, dxl_id: int) -> PingInfo:
        status = self.transact(proto.ping_packet(dxl_id), [dxl_id], 3, allow_alert=True)[dxl_id]
        if len(status.params) < 3:
            raise PacketError(f"ping reply from servo {dxl_id} has {len(status.params)} params")
        p = status.params
        return PingInfo(dxl_id, p[0] | p[1] << 8, p[2])

    def read(self, dxl_id: int, address: int, length: int, *, allow_alert: bool = False) -> bytes:
        status = self.transact(proto.read_packet(dxl_id, address, length), [dxl_id], length,
                               allow_alert=allow_alert)[dxl_id]
        if len(status.params) != length:
            raise PacketError(f"servo {dxl_id} returned {len(status.params)} bytes, "
                              f"asked {length}")
        return status.params

    def write(self, dxl_id: int, address: int, data: bytes) -> None:
        ids = [] if dxl_id == proto.BROADCAST_ID else [dxl_id]
        self.transact(proto.write_packet(dxl_id, address, data), ids, 0)

    def reboot(self, dxl_id: int, *, boot_time_s: float = 0.5) -> None:
        """Reboot (clears a shutdown) and wait until the servo answers a ping again."""
        self.transact(proto.reboot_packet(dxl_id), [dxl_id], 0, allow_alert=True)
        end = self.clock() + boot_time_s
        while True:
            try:
                self.ping(dxl_id)
                return
            except DeviceTimeout:
                if self.clock() >= end:
                    raise

    def sync_read(self, ids: Iterable[int], address: int, length: int) -> dict[int, bytes]:
        ids = list(ids)
        got = self.transact(proto.sync_read_packet(address, length, ids), ids, length)
        out = {}
        for dxl_id in ids:
            params = got[dxl_id].params
            if len(params) != length:
                raise PacketError(f"servo {dxl_id} returned {len(params)} bytes, asked {length}")
            out[dxl_id] = params
        return out

    def sync_write(self, address: int, data: Mapping[int, bytes]) -> None:
        lengths = {len(chunk) for chunk in data.values()}
        if len(lengths) != 1:
            raise ConfigError(f"sync write needs equal lengths, got {sorted(lengths)}")
        self.transact(proto.sync_write_packet(address, lengths.pop(), data), [], 0)

    # named fields -----------------------------------------------------------------------------
    def read_field(self, dxl_id: int, name: str, *, allow_alert: bool = False) -> int:
        f = ct.field(name)
        return f.decode(self.read(dxl_id, f.address, f.size, allow_alert=allow_alert))

    def write_field(self, dxl_id: int, name: str, value: int) -> None:
        f = ct.field(name)
        if not f.writable:
            raise ConfigError(f"{name} is read-only")
        if not f.in_range(int(value)):
            raise ConfigError(f"{name}={value} outside {f.minimum}..{f.maximum}")
        self.write(dxl_id, f.address, f.encode(value))

    def sync_read_field(self, ids: Iterable[int], name: str) -> dict[int, int]:
        f = ct.field(name)
        return {i: f.decode(d) for i, d in self.sync_read(ids, f.address, f.size).items()}

    def sync_write_field(self, name: str, values: Mapping[int, int]) -> None:
        f = ct.field(name)
        for value in values.values():
            if not f.in_range(int(value)):
                raise ConfigError(f"{name}={value} outside {f.minimum}..{f.maximum}")
        self.sync_write(f.address, {i: f.encode(v) for i, v in values.items()})

    # the XL430 in words -----------------------------------------------------------------------
    def change_id(self, old_id: int, new_id: int) -> PingInfo:
        """Give servo ``old_id`` the ID ``new_id`` (EEPROM: torque is turned off first).

        The servo's status reply to that write already carries the new ID, so it is awaited
        from ``new_id``; a ping then confirms. An ID already answering on the bus is refused
        (two servos with one ID garble every reply)."""
        for v in (old_id, new_id):
            if not 0 <= int(v) <= proto.MAX_ID:
                raise ConfigError(f"servo id {v} out of range 0..{proto.MAX_ID}")
        if old_id == new_id:
            raise ConfigError(f"servo already has id {new_id}")
        try:
            self.ping(new_id)
        except DeviceTimeout:
            pass
        else:
            raise ConfigError(f"id {new_id} is already taken on this bus")
        self.set_torque(old_id, False)
        f = ct.field("id")
        self.transact(proto.write_packet(old_id, f.address, f.encode(new_id)), [new_id], 0)
        return self.ping(new_id)

    def model_number(self, dxl_id: int) -> int:
        return self.ping(dxl_id).model_number

    def torque_enabled(self, dxl_id: int) -> bool:
        return self.read_field(dxl_id, "torque_enable") == 1

    def set_torque(self, dxl_id: int, enabled: bool) -> None:
        self.write_field(dxl_id, "torque_enable", 1 if enabled else 0)

    def operating_mode(self, dxl_id: int) -> OperatingMode:
        value = self.read_field(dxl_id, "operating_mode")
        try:
            return OperatingMode(value)
        except ValueError:
            raise PacketError(f"servo {dxl_id} reports unknown operating mode {value}") from None

    def set_operating_mode(self, dxl_id: int, mode: OperatingMode) -> None:
        """EEPROM: the servo refuses (ACCESS) while torque is on, so torque goes off first."""
        mode = OperatingMode(mode)
        if self.torque_enabled(dxl_id):
            self.set_torque(dxl_id, False)
        self.write_field(dxl_id, "operating_mode", int(mode))

    def goal_position(self, dxl_id: int) -> int:
        return self.read_field(dxl_id, "goal_position")

    def set_goal_position(self, dxl_id: int, counts: int) -> None:
        self.write_field(dxl_id, "goal_position", int(counts))

    def present_position(self, dxl_id: int) -> int:
        return self.read_field(dxl_id, "present_position")

    def present_position_rad(self, dxl_id: int) -> float:
        """Present Position in radians from count 0 (no wrap: multi-turn in extended mode)."""
        return ct.counts_to_rad(self.present_position(dxl_id))

    def set_goal_position_rad(self, dxl_id: int, angle_rad: float) -> None:
        if not math.isfinite(angle_rad):
            raise ConfigError(f"goal angle must be finite, got {angle_rad}")
        self.set_goal_position(dxl_id, round(ct.rad_to_counts(angle_rad)))

    def profile_velocity(self, dxl_id: int) -> int:
        """Profile Velocity (112) in 0.229 rev/min units; 0 means "as fast as allowed"."""
        return self.read_field(dxl_id, "profile_velocity")

    def set_profile_velocity(self, dxl_id: int, units: int) -> None:
        self.write_field(dxl_id, "profile_velocity", int(units))

    def set_profile_velocity_rad_s(self, dxl_id: int, rad_s: float) -> None:
        if not (math.isfinite(rad_s) and rad_s > 0):
            raise ConfigError(f"profile velocity must be a positive rad/s, got {rad_s}")
        self.set_profile_velocity(dxl_id, ct.rad_s_to_velocity_units(rad_s))

    def is_moving(self, dxl_id: int) -> bool:
        return self.read_field(dxl_id, "moving") == 1

    def hardware_error_status(self, dxl_id: int) -> HardwareError:
        return HardwareError(self.read_field(dxl_id, "hardware_error_status", allow_alert=True))

    def sync_present_positions(self, ids: Iterable[int]) -> dict[int, int]:
        return self.sync_read_field(ids, "present_position")

    def sync_set_goal_positions(self, counts: Mapping[int, int]) -> None:
        self.sync_write_field("goal_position", {i: int(c) for i, c in counts.items()})


@dataclass(frozen=True)
class PanServoSetup:
    """What ``DynamixelPanServo.start`` checks and sets before it enables torque."""

    expect_model: int | None = ct.MODEL_NUMBER_XL430_W250  # None: any model answers
    profile_velocity_rad_s: float | None = None  # None: the servo's own Profile Velocity
    mode: OperatingMode | None = None  # None: the servo's own mode (3 or 4 is required)


DEFAULT_SETUP = PanServoSetup()


class DynamixelPanServo:
    """:class:`colloc.drivers.interfaces.PanServo` on one XL430.

    angle_rad = direction * (counts - zero_offset_counts) * 2 pi / 4096, wrapped to (-pi, pi].
    ``direction`` is -1 when the servo's positive rotation is clockwise seen from above (the
    unit's angles are counter-clockwise). In position mode (3) goals live in 0..4095, so the
    servo never crosses the 4095/0 seam (put the seam behind the unit); in extended position
    mode (4) the goal is taken the short way round from where the servo is.
    """

    def __init__(self, bus: Dynamixel, dxl_id: int = 1, *, zero_offset_counts: int = 0,
                 direction: int = 1, clock_us: Callable[[], int] = unix_us):
        if direction not in (1, -1):
            raise ConfigError(f"direction must be +1 or -1, got {direction}")
        self.bus = bus
        self.dxl_id = dxl_id
        self.zero_offset_counts = int(zero_offset_counts)
        self.direction = direction
        self.clock_us = clock_us
        self._mode: OperatingMode | None = None

    @classmethod
    def open(cls, path: str, baud: int = DEFAULT_BAUD, dxl_id: int = 1, *,
             setup: PanServoSetup = DEFAULT_SETUP, bus_kwargs: Mapping | None = None,
             servo_id: int | None = None, **kwargs) -> DynamixelPanServo:
        """Open the port and ``start`` the servo with ``setup`` (model check, optional mode and
        speed, torque on); ``bus_kwargs`` go to ``Dynamixel``, ``kwargs`` to this class.

        ``servo_id`` is an alias of ``dxl_id`` (the unit config calls the servo's ID ``id``).
        """
        if servo_id is not None:
            dxl_id = servo_id
        bus = Dynamixel.open(path, baud, **dict(bus_kwargs or {}))
        try:
            servo = cls(bus, dxl_id, **kwargs)
            servo.start(setup)
        except BaseException:
            bus.close()
            raise
        return servo

    def start(self, setup: PanServoSetup = DEFAULT_SETUP) -> None:
        """Check the model, set the mode and speed ``setup`` asks for, and enable torque."""
        info = self.bus.ping(self.dxl_id)
        expect_model, mode = setup.expect_model, setup.mode
        if expect_model is not None and info.model_number != expect_model:
            raise ConfigError(f"servo {self.dxl_id} is model {info.model_number}, "
                              f"expected {expect_model}")
        if mode is not None and self.bus.operating_mode(self.dxl_id) != mode:
            self.bus.set_operating_mode(self.dxl_id, mode)
        self._mode = self.bus.operating_mode(self.dxl_id)
        if self._mode not in (OperatingMode.POSITION, OperatingMode.EXTENDED_POSITION):
            raise ConfigError(f"servo {self.dxl_id} is in {self._mode.name} mode; a pan servo "
                              "needs POSITION (3) or EXTENDED_POSITION (4)")
        if setup.profile_velocity_rad_s is not None:
            self.bus.set_profile_velocity_rad_s(self.dxl_id, setup.profile_velocity_rad_s)
        self.bus.set_torque(self.dxl_id, True)

    @property
    def mode(self) -> OperatingMode:
        if self._mode is None:
            self._mode = self.bus.operating_mode(self.dxl_id)
        return self._mode

    def counts_to_angle(self, counts: float) -> float:
        return wrap_angle(self.direction * ct.counts_to_rad(counts - self.zero_offset_counts))

    def angle_to_counts(self, angle_rad: float) -> float:
        """Counts for ``angle_rad`` in one revolution from the zero offset (not wrapped)."""
        return self.zero_offset_counts + self.direction * ct.rad_to_counts(wrap_angle(angle_rad))

    def goal_counts(self, angle_rad: float, present_counts: int | None = None) -> int:
        """The Goal Position for ``angle_rad`` in the servo's current mode."""
        if not math.isfinite(angle_rad):
            raise ConfigError(f"goal angle must be finite, got {angle_rad}")
        if self.mode == OperatingMode.POSITION:
            return round(self.angle_to_counts(angle_rad)) % ct.COUNTS_PER_REV
        if present_counts is None:
            present_counts = self.bus.present_position(self.dxl_id)
        # shortest way round: the wrapped angle error, turned into counts from where it is
        delta_rad = wrap_angle(angle_rad - self.counts_to_angle(present_counts))
        goal = present_counts + round(self.direction * ct.rad_to_counts(delta_rad))
        if abs(goal) > ct.EXTENDED_POSITION_LIMIT:  # unwind by whole turns toward zero
            goal -= int(math.copysign(ct.COUNTS_PER_REV, goal))
        return goal

    def set_goal_angle(self, angle_rad: float) -> None:
        self.bus.set_goal_position(self.dxl_id, self.goal_counts(angle_rad))

    def present_angle(self) -> tuple[float, int]:
        t0 = self.clock_us()
        counts = self.bus.present_position(self.dxl_id)
        t1 = self.clock_us()
        return self.counts_to_angle(counts), (t0 + t1) // 2  # the servo sampled mid-transaction

    def is_moving(self) -> bool:
        return self.bus.is_moving(self.dxl_id)

    def hardware_error(self) -> HardwareError:
        return self.bus.hardware_error_status(self.dxl_id)

    def recover(self) -> None:
        """Reboot after a shutdown and enable torque again."""
        self.bus.reboot(self.dxl_id)
        self.bus.set_torque(self.dxl_id, True)

    def close(self) -> None:
        """Torque off (best effort) and close the port; a second call does nothing."""
        if getattr(self, "_closed", False):
            return
        self._closed = True
        try:
            self.bus.set_torque(self.dxl_id, False)
        except (DeviceTimeout, PacketError, ServoError):
            pass  # the port closes regardless; a dead servo must not block shutdown
        finally:
            self.bus.close()

"""An XL430-W250-T emulator speaking Dynamixel Protocol 2.0 on a pseudo-terminal.

``XL430Emulator(ids=(1, 2)).start()`` opens a pty, serves every servo of the bus from a thread
and exposes ``port_path`` (``/dev/pts/N``) for pyserial, our driver or DynamixelSDK. Each servo
has the full control table, a motion model (Profile Velocity or Velocity Limit, 4096 counts per
revolution, Moving flag, torque, operating mode), sync read/write, reboot and ping, and faults
can be injected (dropped replies, corrupt CRC, error bytes, hardware errors).

``colloc emulate xl430 [--id 1] [--ids 1,2] [--baud 57600]`` prints the pty path on its first
line and serves until interrupted.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import select
import signal
import sys
import threading
import time
import tty
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from colloc.base.errors import ConfigError, PacketError
from colloc.drivers import dxl_control_table as ct
from colloc.drivers import dxl_protocol as proto
from colloc.drivers.dxl_control_table import HardwareError, OperatingMode
from colloc.drivers.dxl_protocol import BROADCAST_ID, ErrorCode, Instruction

_CLEAR_MULTI_TURN = b"\x01\x44\x58\x4c\x22"  # Clear's option 1 and its fixed key bytes
_WRITABLE = bytearray(ct.TABLE_SIZE)  # 1 where a byte belongs to an RW field
_MAPPED = bytearray(ct.TABLE_SIZE)  # 1 where a byte belongs to any field
for _f in ct.XL430_W250:
    for _a in range(_f.address, _f.end):
        _MAPPED[_a] = 1
        _WRITABLE[_a] = 1 if _f.writable else 0


@dataclass
class Faults:
    """Faults for one servo. Counters apply to the next N replies; probabilities to every one."""

    drop_replies: int = 0
    corrupt_crc: int = 0
    error_replies: int = 0
    error_code: ErrorCode = ErrorCode.RESULT_FAIL
    drop_probability: float = 0.0
    corrupt_probability: float = 0.0


class EmulatedXL430:
    """One servo: a control table plus a first-order motion model. No I/O; the clock is passed in.

    Motion in position / extended position mode with torque on: Present Position moves towards
    Goal Position at Profile Velocity (0 = no profile: the Velocity Limit is used, as the motor
    cannot go faster), in 0.229 rev/min units, 4096 counts per revolution. Acceleration is not
    modelled (a rectangular profile). Velocity mode integrates Goal Velocity.
    """

    def __init__(self, dxl_id: int = 1, *, clock: Callable[[], float] = time.monotonic,
                 initial_position: float = 2048.0, reboot_time_s: float = 0.05):
        self.clock = clock
        self.reboot_time_s = reboot_time_s
        self.faults = Faults()
        self.registered: tuple[int, bytes] | None = None  # a Reg Write waiting for Action
        self.table = bytearray(ct.TABLE_SIZE)
        for f in ct.XL430_W250:
            self.table[f.address:f.end] = f.encode(f.default or 0)
        self._put("id", proto._check_id(dxl_id, broadcast_ok=False))
        self._position = float(initial_position)
        self._velocity_units = 0.0
        self._t_last = clock()
        self._t_boot = self._t_last
        self._booting_until = -math.inf
        self._put("goal_position", round(self._position))
        self._sync_present()

    # control-table access ---------------------------------------------------------------------
    def _get(self, name: str) -> int:
        f = ct.FIELDS[name]
        return f.decode(bytes(self.table[f.address:f.end]))

    def _put(self, name: str, value: int) -> None:
        f = ct.FIELDS[name]
        self.table[f.address:f.end] = f.encode(value)

    @property
    def dxl_id(self) -> int:
        return self.table[7]

    @property
    def position_counts(self) -> float:
        self.advance()
        return self._position

    @property
    def hardware_error(self) -> HardwareError:
        return HardwareError(self.table[70])

    def booting(self) -> bool:
        return self.clock() < self._booting_until

    # motion model -----------------------------------------------------------------------------
    def _speed_units(self) -> float:
        limit = self._get("velocity_limit")
        profile = self._get("profile_velocity")
        return float(min(profile, limit) if profile > 0 else limit)

    def advance(self) -> None:
        now = self.clock()
        dt = max(0.0, now - self._t_last)
        self._t_last = now
        mode = self.table[11]
        torque = self.table[64] == 1
        velocity = 0.0
        if torque and mode in (OperatingMode.POSITION, OperatingMode.EXTENDED_POSITION):
            target = float(self._get("goal_position"))
            speed = self._speed_units()
            step = speed * ct.VELOCITY_UNIT_RPM / 60.0 * ct.COUNTS_PER_REV * dt
            error = target - self._position
            if speed == 0.0 or abs(error) <= step:
                self._position = target  # no limit at all (both 0), or arriving this step
            else:
                self._position += math.copysign(step, error)
                velocity = math.copysign(speed, error)
        elif torque and mode == OperatingMode.VELOCITY:
            velocity = float(self._get("goal_velocity"))
            self._position += velocity * ct.VELOCITY_UNIT_RPM / 60.0 * ct.COUNTS_PER_REV * dt
        self._velocity_units = velocity
        self._sync_present()

    def _sync_present(self) -> None:
        now = self.clock()
        self._put("present_position", round(self._position))
        self._put("position_trajectory", round(self._position))
        self._put("present_velocity", round(self._velocity_units))
        self._put("velocity_trajectory", round(self._velocity_units))
        torque = self.table[64] == 1
        if torque and self.table[11] in (OperatingMode.POSITION, OperatingMode.EXTENDED_POSITION):
            moving = self._velocity_units != 0.0 or round(self._position) != self._get(
                "goal_position")
        else:
            moving = torque and self._velocity_units != 0.0
        self.table[122] = 1 if moving else 0
        self.table[123] = 0 if moving or not torque else 0x01  # bit 0: in position
        self._put("realtime_tick", int((now - self._t_boot) * 1000.0) % 32768)

    # instruction semantics --------------------------------------------------------------------
    def read(self, address: int, length: int) -> tuple[ErrorCode, bytes]:
        if length < 1:
            return ErrorCode.DATA_LENGTH, b""
        if address < 0 or address + length > ct.TABLE_SIZE:
            return ErrorCode.ACCESS, b""
        self.advance()
        return ErrorCode.NONE, bytes(self.table[address:address + length])

    def write(self, address: int, data: bytes) -> ErrorCode:
        """Validate the whole span first (as the firmware does), then apply it."""
        end = address + len(data)
        if not data:
            return ErrorCode.DATA_LENGTH
        if address < 0 or end > ct.TABLE_SIZE:
            return ErrorCode.ACCESS
        if not all(_MAPPED[address:end]) or not all(_WRITABLE[address:end]):
            return ErrorCode.ACCESS
        self.advance()
        torque_on = self.table[64] == 1
        updates = []
        for f in ct.fields_in(address, len(data)):
            if f.address < address or f.end > end:
                return ErrorCode.DATA_LENGTH
            value = f.decode(data[f.address - address:f.end - address])
            if f.eeprom and torque_on:
                return ErrorCode.ACCESS  # ROM lock while torque is enabled
            if not f.in_range(value):
                return ErrorCode.DATA_RANGE
            updates.append((f, value))
        for f, value in updates:
            error = self._limit_check(f.name, value, dict((g.name, v) for g, v in updates))
            if error:
                return error
        for f, value in updates:
            self._apply(f.name, value)
        self._sync_present()
        return ErrorCode.NONE

    def _limit_check(self, name: str, value: int, pending: dict[str, int]) -> ErrorCode:
        mode = pending.get("operating_mode", self.table[11])
        if name == "goal_position" and mode == OperatingMode.POSITION:
            lo = pending.get("min_position_limit", self._get("min_position_limit"))
            hi = pending.get("max_position_limit", self._get("max_position_limit"))
            if not lo <= value <= hi:
                return ErrorCode.DATA_LIMIT
        if name == "profile_velocity" and value > self._get("velocity_limit"):
            return ErrorCode.DATA_LIMIT
        if name == "operating_mode" and value not in tuple(OperatingMode):
            return ErrorCode.DATA_RANGE
        return ErrorCode.NONE

    def _apply(self, name: str, value: int) -> None:
        if name == "torque_enable":
            if value == 1 and self.table[64] == 0 and self.table[70]:
                return  # after a shutdown only a reboot gives torque back
            if value == 1 and self.table[64] == 0:
                # holding where it is: Goal Position takes the present position
                self._put("goal_position", round(self._position))
        if name == "operating_mode" and value == OperatingMode.POSITION:
            self._position = self._position % ct.COUNTS_PER_REV
            self._put("goal_position", round(self._position) % ct.COUNTS_PER_REV)
        self._put(name, value)

    def set_hardware_error(self, bits: HardwareError) -> None:
        """Raise hardware errors: every status gets the alert bit; Shutdown (63) bits cut torque."""
        self.advance()
        self.table[70] = int(bits) & 0xFF
        if self.table[70] & self.table[63]:
            self.table[64] = 0
        self._sync_present()

    def clear_multi_turn(self) -> ErrorCode:
        """Clear (0x10) option 1: fold Present Position into one revolution, only when still."""
        self.advance()
        if self.table[122]:
            return ErrorCode.RESULT_FAIL
        self._position = self._position % ct.COUNTS_PER_REV
        self._put("goal_position", round(self._position))
        self._sync_present()
        return ErrorCode.NONE

    def factory_reset(self, option: int) -> None:
        """Option 0xFF resets everything, 0x01 keeps the ID, 0x02 keeps the ID and baud rate."""
        keep = {0xFF: (), 0x01: ("id",), 0x02: ("id", "baud_rate")}[option]
        saved = {name: self._get(name) for name in keep}
        for f in ct.XL430_W250:
            if f.default is not None and f.name not in saved:
                self.table[f.address:f.end] = f.encode(f.default)
        for name, value in saved.items():
            self._put(name, value)
        self.reboot()

    def reboot(self) -> None:
        """RAM back to defaults, EEPROM kept; multi-turn position folds into one revolution."""
        self.advance()
        for f in ct.XL430_W250:
            if not f.eeprom and f.default is not None:
                self.table[f.address:f.end] = f.encode(f.default)
        self._position = self._position % ct.COUNTS_PER_REV
        self._velocity_units = 0.0
        self._put("goal_position", round(self._position))
        self._t_boot = self.clock()
        self._booting_until = self._t_boot + self.reboot_time_s
        self._sync_present()


class XL430Emulator:
    """A bus of emulated XL430s on a pty, served by a thread. Use as a context manager."""

    def __init__(self, ids: Iterable[int] = (1,), baud: int = 57600, *, pace: bool = True,
                 clock: Callable[[], float] = time.monotonic, initial_position: float = 2048.0,
                 reboot_time_s: float = 0.05, seed: int = 0):
        ids = list(ids)
        if not ids or len(set(ids)) != len(ids):
            raise ConfigError(f"emulator needs distinct servo ids, got {ids}")
        if baud not in ct.BAUD_RATES.values():
            raise ConfigError(f"baud {baud} is not an XL430 rate {sorted(ct.BAUD_RATES.values())}")
        self.baud = baud
        self.pace = pace
        self._rng = random.Random(seed)
        self._lock = threading.RLock()
        self.servos = {i: EmulatedXL430(i, clock=clock, initial_position=initial_position,
                                        reboot_time_s=reboot_time_s) for i in ids}
        self.baud_value = {v: k for k, v in ct.BAUD_RATES.items()}[baud]
        for servo in self.servos.values():
            servo.table[8] = self.baud_value
        self.counters = {"rx_packets": 0, "rx_crc_errors": 0, "tx_packets": 0, "dropped": 0,
                         "corrupted": 0, "ignored": 0}
        self._parser = proto.PacketParser()
        self._master = self._slave = -1
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.port_path = ""
        self.failure: BaseException | None = None  # a bug in the emulator, raised by stop()

    # life cycle -------------------------------------------------------------------------------
    def start(self) -> XL430Emulator:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line discipline: bytes pass untouched
        self.port_path = os.ttyname(self._slave)
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="xl430-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for fd in (self._master, self._slave):
            if fd >= 0:
                os.close(fd)
        self._master = self._slave = -1
        if self.failure is not None:
            failure, self.failure = self.failure, None
            raise RuntimeError("the XL430 emulator thread failed") from failure

    def __enter__(self) -> XL430Emulator:
        return self.start() if self._thread is None else self

    def __exit__(self, *exc) -> None:
        self.stop()

    def servo(self, dxl_id: int) -> EmulatedXL430:
        try:
            return self.servos[dxl_id]
        except KeyError:
            raise ConfigError(f"no emulated servo with id {dxl_id}") from None

    def inject(self, dxl_id: int | None = None, **faults) -> None:
        """Set fault fields (see :class:`Faults`) on one servo, or all with ``dxl_id=None``."""
        with self._lock:
            targets = self.servos.values() if dxl_id is None else [self.servo(dxl_id)]
            for servo in targets:
                for key, value in faults.items():
                    if not hasattr(servo.faults, key):
                        raise ConfigError(f"unknown fault {key!r}")
                    setattr(servo.faults, key, value)

    def clear_faults(self) -> None:
        with self._lock:
            for servo in self.servos.values():
                servo.faults = Faults()

    # the pty loop -----------------------------------------------------------------------------
    def _serve(self) -> None:
        try:
            self._serve_forever()
        except Exception as exc:  # noqa: BLE001 - kept and re-raised by stop(), not swallowed
            self.failure = exc

    def _serve_forever(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.05)
            if not ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:
                return  # pty closed under us
            self._parser.feed(data)
            while True:
                try:
                    packet = self._parser.next_packet()
                except PacketError:
                    self.counters["rx_crc_errors"] += 1
                    continue
                if packet is None:
                    break
                self.counters["rx_packets"] += 1
                for delay_s, reply in self.handle(packet):
                    self._send(reply, delay_s)

    def _send(self, reply: bytes, delay_s: float) -> None:
        if self.pace:
            # Return Delay Time, then the bytes' time on the wire at this baud rate
            time.sleep(delay_s + len(reply) * 10.0 / self.baud)
        view = memoryview(reply)
        while view:
            written = os.write(self._master, view)
            view = view[written:]
        self.counters["tx_packets"] += 1

    # protocol ---------------------------------------------------------------------------------
    def handle(self, packet: proto.Packet) -> list[tuple[float, bytes]]:
        """Replies to one instruction packet, as (return delay in s, bytes). Thread safe."""
        with self._lock:
            return self._handle(packet)

    def _handle(self, packet: proto.Packet) -> list[tuple[float, bytes]]:
        inst, params, target = packet.instruction, packet.params, packet.dxl_id
        if inst == Instruction.SYNC_READ:
            return self._sync_read(params)
        if inst == Instruction.SYNC_WRITE:
            self._sync_write(params)
            return []
        if target == BROADCAST_ID:
            servos = [s for s in self.servos.values() if not s.booting()]
            if inst == Instruction.PING:
                return [r for s in servos for r in self._reply(s, ErrorCode.NONE, self._ping(s))]
            if inst == Instruction.FACTORY_RESET and params == b"\xff":
                return []  # firmware 42+ refuses a broadcast "reset all"
            for servo in servos:  # broadcast writes, reboots, actions: executed, never answered
                self._execute(servo, inst, params)
            return []
        servo = next((s for s in self.servos.values() if s.dxl_id == target), None)
        if servo is None or servo.booting():
            self.counters["ignored"] += 1
            return []
        error, data = self._execute(servo, inst, params)
        level = servo.table[68]
        if inst != Instruction.PING and (level == 0 or level == 1 and inst != Instruction.READ):
            return []
        return self._reply(servo, error, data)

    @staticmethod
    def _ping(servo: EmulatedXL430) -> bytes:
        return bytes(servo.table[0:2]) + bytes([servo.table[6]])

    def _execute(self, servo: EmulatedXL430, inst: int, params: bytes) -> tuple[ErrorCode, bytes]:
        if inst == Instruction.PING:
            return ErrorCode.NONE, self._ping(servo)
        if inst == Instruction.READ:
            if len(params) != 4:
                return ErrorCode.DATA_LENGTH, b""
            address = int.from_bytes(params[0:2], "little")
            return servo.read(address, int.from_bytes(params[2:4], "little"))
        if inst == Instruction.WRITE:
            if len(params) < 3:
                return ErrorCode.DATA_LENGTH, b""
            old_id = servo.dxl_id
            error = servo.write(int.from_bytes(params[0:2], "little"), params[2:])
            if servo.dxl_id != old_id:
                self._rekey(old_id, servo)
            return error, b""
        if inst == Instruction.REBOOT:
            servo.reboot()
            return ErrorCode.NONE, b""
        if inst == Instruction.REG_WRITE:
            if len(params) < 3:
                return ErrorCode.DATA_LENGTH, b""
            servo.registered = (int.from_bytes(params[0:2], "little"), bytes(params[2:]))
            servo.table[69] = 1
            return ErrorCode.NONE, b""
        if inst == Instruction.ACTION:
            if servo.registered is None:
                return ErrorCode.INSTRUCTION, b""  # Action without Reg Write
            (address, data), servo.registered = servo.registered, None
            servo.table[69] = 0
            return self._execute(servo, Instruction.WRITE, address.to_bytes(2, "little") + data)
        if inst == Instruction.CLEAR:
            if params != _CLEAR_MULTI_TURN:
                return ErrorCode.DATA_RANGE, b""
            return servo.clear_multi_turn(), b""
        if inst == Instruction.FACTORY_RESET:
            if len(params) != 1 or params[0] not in (0x01, 0x02, 0xFF):
                return ErrorCode.DATA_RANGE, b""
            old_id = servo.dxl_id
            servo.factory_reset(params[0])
            if servo.dxl_id != old_id:
                self._rekey(old_id, servo)
            return ErrorCode.NONE, b""
        return ErrorCode.INSTRUCTION, b""

    def _rekey(self, old_id: int, servo: EmulatedXL430) -> None:
        if servo.dxl_id in self.servos:  # two servos with one ID would collide on the bus
            servo.table[7] = old_id
            return
        self.servos = {(servo.dxl_id if k == old_id else k): v for k, v in self.servos.items()}

    def _sync_read(self, params: bytes) -> list[tuple[float, bytes]]:
        if len(params) < 5:
            return []
        address = int.from_bytes(params[0:2], "little")
        length = int.from_bytes(params[2:4], "little")
        replies = []
        for dxl_id in params[4:]:
            servo = self.servos.get(dxl_id)
            if servo is None or servo.booting():
                continue
            error, data = servo.read(address, length)
            replies += self._reply(servo, error, data)
        return replies

    def _sync_write(self, params: bytes) -> None:
        if len(params) < 6:
            return
        address = int.from_bytes(params[0:2], "little")
        length = int.from_bytes(params[2:4], "little")
        body = params[4:]
        step = 1 + length
        if length < 1 or len(body) % step:
            return
        for k in range(0, len(body), step):
            servo = self.servos.get(body[k])
            if servo is not None and not servo.booting():
                servo.write(address, body[k + 1:k + step])

    def _reply(self, servo: EmulatedXL430, error: ErrorCode,
               data: bytes) -> list[tuple[float, bytes]]:
        faults = servo.faults
        if faults.drop_replies > 0 or self._rng.random() < faults.drop_probability:
            faults.drop_replies = max(0, faults.drop_replies - 1)
            self.counters["dropped"] += 1
            return []
        if faults.error_replies > 0:
            faults.error_replies -= 1
            error, data = faults.error_code, b""
        err_byte = int(error) | (proto.ALERT_BIT if servo.table[70] else 0)
        reply = proto.status_packet(servo.dxl_id, err_byte, data)
        if faults.corrupt_crc > 0 or self._rng.random() < faults.corrupt_probability:
            faults.corrupt_crc = max(0, faults.corrupt_crc - 1)
            reply = reply[:-1] + bytes([reply[-1] ^ 0x5A])
            self.counters["corrupted"] += 1
        return [(servo.table[9] * 2e-6, reply)]


def _parse_ids(text: str) -> list[int]:
    try:
        return [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise ConfigError(f"--ids wants a comma-separated list of integers, got {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="colloc emulate", description=__doc__.splitlines()[0])
    parser.add_argument("device", choices=["xl430"], help="which device to emulate")
    parser.add_argument("--id", type=int, default=1, help="servo id (default 1)")
    parser.add_argument("--ids", type=_parse_ids, default=None,
                        help="several servos on one bus, e.g. 1,2 (overrides --id)")
    parser.add_argument("--baud", type=int, default=57600, help="baud rate to pace replies")
    parser.add_argument("--position", type=float, default=2048.0,
                        help="initial Present Position in counts")
    parser.add_argument("--no-pace", action="store_true", help="reply at once, not at line rate")
    args = parser.parse_args(argv)
    ids = args.ids if args.ids else [args.id]
    emulator = XL430Emulator(ids, args.baud, pace=not args.no_pace,
                             initial_position=args.position)
    done = threading.Event()
    # both signals just end the wait, whenever they come (even before the loop is entered)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    with emulator:
        print(emulator.port_path, flush=True)
        print(f"emulating XL430-W250-T ids {ids} at {args.baud} baud; Ctrl-C stops",
              file=sys.stderr, flush=True)
        while not done.wait(0.5):
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())

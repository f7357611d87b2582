"""Dynamixel Protocol 2.0 framing: CRC-16, byte stuffing, packet builders and a parser. No I/O.

Wire format (ROBOTIS e-Manual, "Protocol 2.0")::

    FF FF FD 00 | ID | LEN_L LEN_H | INST | [ERR] PARAMS... | CRC_L CRC_H

LEN counts INST, the (stuffed) parameters and the CRC: params + 3 in an instruction packet,
params + 4 in a status packet (its ERR byte). Inside INST..PARAMS every ``FF FF FD`` is sent as
``FF FF FD FD``; LEN and the CRC cover the stuffed bytes. The CRC is CRC-16/BUYPASS: polynomial
0x8005, initial value 0, not reflected, no final xor ("123456789" -> 0xFEE8).

The parser is garbage tolerant and incremental. Whatever bytes it is fed, the only exception
that can escape it is :class:`colloc.base.errors.PacketError` (tests fuzz it to hold that promise).
"""

from __future__ import annotations

import enum
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from colloc.base.errors import PacketError

HEADER = b"\xff\xff\xfd\x00"
_SYNC = b"\xff\xff\xfd"
BROADCAST_ID = 0xFE
MAX_ID = 0xFC  # 253 (0xFD) and 255 (0xFF) are never IDs: they would look like a header
ALERT_BIT = 0x80
DEFAULT_MAX_LENGTH = 1024  # the largest LEN we accept (DynamixelSDK uses the same bound)
_MIN_LEN_INSTRUCTION = 3  # INST + CRC
_MIN_LEN_STATUS = 4  # INST + ERR + CRC


class Instruction(enum.IntEnum):
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    REBOOT = 0x08
    CLEAR = 0x10
    STATUS = 0x55
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83
    BULK_READ = 0x92
    BULK_WRITE = 0x93


class ErrorCode(enum.IntEnum):
    """Bits 0-6 of a status packet's error byte (bit 7 is the hardware alert, kept apart)."""

    NONE = 0x00
    RESULT_FAIL = 0x01
    INSTRUCTION = 0x02
    CRC = 0x03
    DATA_RANGE = 0x04
    DATA_LENGTH = 0x05
    DATA_LIMIT = 0x06
    ACCESS = 0x07

    @classmethod
    def _missing_(cls, value):
        # A firmware may report a number this table does not know; keep it rather than lose it.
        if isinstance(value, int) and 0 <= value < ALERT_BIT:
            member = int.__new__(cls, value)
            member._name_ = f"UNKNOWN_{value:#04x}"
            member._value_ = value
            return member
        return None


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16 (poly 0x8005, MSB first, init ``crc``) of ``data``."""
    table = _CRC_TABLE
    for byte in bytes(data):
        crc = ((crc << 8) & 0xFFFF) ^ table[((crc >> 8) ^ byte) & 0xFF]
    return crc


def stuff(payload: bytes) -> bytes:
    """Insert an extra 0xFD after every ``FF FF FD`` of ``payload`` (INST..PARAMS)."""
    if _SYNC not in payload:
        return bytes(payload)
    out = bytearray()
    for i, byte in enumerate(payload):
        out.append(byte)
        if byte == 0xFD and i >= 2 and payload[i - 1] == 0xFF and payload[i - 2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(payload: bytes, *, strict: bool = False) -> bytes:
    """Undo :func:`stuff`. With ``strict``, an unstuffed ``FF FF FD`` raises PacketError.

    Lenient by default because DynamixelSDK sends its instruction packets unstuffed (its
    ``addStuffing`` result is discarded when the packet grows), and a servo accepts them.
    """
    if _SYNC not in payload:
        return bytes(payload)
    out = bytearray()
    i, n = 0, len(payload)
    while i < n:
        byte = payload[i]
        out.append(byte)
        i += 1
        if byte == 0xFD and len(out) >= 3 and out[-2] == 0xFF and out[-3] == 0xFF:
            if i < n and payload[i] == 0xFD:
                i += 1  # the stuffing byte
            elif strict:
                raise PacketError("unstuffed FF FF FD inside a payload")
    return bytes(out)


def _check_id(dxl_id: int, *, broadcast_ok: bool = True) -> int:
    if not isinstance(dxl_id, int) or isinstance(dxl_id, bool):
        raise PacketError(f"servo id must be an int, got {dxl_id!r}")
    if 0 <= dxl_id <= MAX_ID or (broadcast_ok and dxl_id == BROADCAST_ID):
        return dxl_id
    raise PacketError(f"servo id {dxl_id} out of range 0..{MAX_ID} (or {BROADCAST_ID} broadcast)")


def _u16(value: int, what: str) -> bytes:
    if not 0 <= value <= 0xFFFF:
        raise PacketError(f"{what} {value} does not fit 16 bits")
    return value.to_bytes(2, "little")


def build_packet(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """A complete, stuffed, CRC-terminated packet (instruction or status)."""
    _check_id(dxl_id)
    if not 0 <= instruction <= 0xFF:
        raise PacketError(f"instruction {instruction} is not a byte")
    body = stuff(bytes([instruction]) + bytes(params))
    length = len(body) + 2
    if length > 0xFFFF:
        raise PacketError(f"packet too long ({length} bytes)")
    frame = HEADER + bytes([dxl_id]) + length.to_bytes(2, "little") + body
    return frame + crc16(frame).to_bytes(2, "little")


def ping_packet(dxl_id: int) -> bytes:
    return build_packet(dxl_id, Instruction.PING)


def read_packet(dxl_id: int, address: int, length: int) -> bytes:
    _check_id(dxl_id, broadcast_ok=False)
    params = _u16(address, "address") + _u16(length, "length")
    return build_packet(dxl_id, Instruction.READ, params)


def write_packet(dxl_id: int, address: int, data: bytes) -> bytes:
    if not data:
        raise PacketError("write needs at least one data byte")
    return build_packet(dxl_id, Instruction.WRITE, _u16(address, "address") + bytes(data))


def reboot_packet(dxl_id: int) -> bytes:
    return build_packet(dxl_id, Instruction.REBOOT)


def sync_read_packet(address: int, length: int, ids: Iterable[int]) -> bytes:
    ids = [_check_id(i, broadcast_ok=False) for i in ids]
    if not ids or len(set(ids)) != len(ids):
        raise PacketError(f"sync read needs distinct ids, got {ids}")
    params = _u16(address, "address") + _u16(length, "length") + bytes(ids)
    return build_packet(BROADCAST_ID, Instruction.SYNC_READ, params)


def sync_write_packet(address: int, length: int, data: Mapping[int, bytes]) -> bytes:
    if not data or length < 1:
        raise PacketError("sync write needs at least one id and one byte each")
    params = bytearray(_u16(address, "address") + _u16(length, "length"))
    for dxl_id, chunk in data.items():
        if len(chunk) != length:
            raise PacketError(f"sync write: id {dxl_id} has {len(chunk)} bytes, expected {length}")
        params.append(_check_id(dxl_id, broadcast_ok=False))
        params += chunk
    return build_packet(BROADCAST_ID, Instruction.SYNC_WRITE, bytes(params))


def status_packet(dxl_id: int, error: int = 0, params: bytes = b"") -> bytes:
    """A status packet as a servo sends it (used by the emulator)."""
    _check_id(dxl_id, broadcast_ok=False)
    if not 0 <= error <= 0xFF:
        raise PacketError(f"error byte {error} is not a byte")
    return build_packet(dxl_id, Instruction.STATUS, bytes([error]) + bytes(params))


@dataclass(frozen=True, slots=True)
class Packet:
    """Any well-formed packet: ``params`` are unstuffed (for a status packet they start at ERR)."""

    dxl_id: int
    instruction: int
    params: bytes


@dataclass(frozen=True, slots=True)
class StatusPacket:
    dxl_id: int
    error: ErrorCode
    hardware_alert: bool
    params: bytes

    @property
    def ok(self) -> bool:
        return self.error == ErrorCode.NONE


def as_status(packet: Packet) -> StatusPacket:
    """Interpret a parsed packet as a status packet; PacketError if it is not one."""
    if packet.instruction != Instruction.STATUS or not packet.params:
        raise PacketError(f"not a status packet (instruction {packet.instruction:#04x})")
    err = packet.params[0]
    return StatusPacket(packet.dxl_id, ErrorCode(err & ~ALERT_BIT), bool(err & ALERT_BIT),
                        packet.params[1:])


class PacketParser:
    """Incremental parser: :meth:`feed` bytes as they arrive, take packets with :meth:`next_packet`.

    Bytes before a header are skipped and counted in ``discarded_bytes``. A header followed by
    an impossible ID or LEN is treated as garbage too. A framed packet whose CRC does not match
    raises PacketError from :meth:`next_packet`; the parser has already dropped that header's first
    byte, so the next call resynchronises (a real packet may start inside the bad frame).
    """

    def __init__(self, *, max_length: int = DEFAULT_MAX_LENGTH, status_only: bool = False):
        self.max_length = int(max_length)
        self.status_only = status_only
        self._buf = bytearray()
        self.discarded_bytes = 0
        self.crc_errors = 0

    def feed(self, data: bytes) -> None:
        self._buf += data

    @property
    def buffered(self) -> int:
        return len(self._buf)

    def needed(self) -> int:
        """A lower bound on the bytes still missing for the next packet (at least 1)."""
        buf = self._buf
        if len(buf) >= 7 and buf[:4] == HEADER:
            return max(1, 7 + (buf[5] | buf[6] << 8) - len(buf))
        return max(1, 10 - len(buf))

    def clear(self) -> None:
        self._buf.clear()

    def _drop(self, count: int) -> None:
        del self._buf[:count]
        self.discarded_bytes += count

    def next_packet(self) -> Packet | None:
        """The next complete packet, or None until more bytes arrive."""
        buf = self._buf
        min_len = _MIN_LEN_STATUS if self.status_only else _MIN_LEN_INSTRUCTION
        while True:
            start = buf.find(HEADER)
            if start < 0:
                # keep a tail that may be the start of a header split across reads
                keep = next((k for k in (3, 2, 1) if buf.endswith(_SYNC[:k])), 0)
                self._drop(len(buf) - keep)
                return None
            if start:
                self._drop(start)
            if len(buf) < 7:
                return None
            dxl_id = buf[4]
            length = buf[5] | (buf[6] << 8)
            if dxl_id in (0xFD, 0xFF) or not min_len <= length <= self.max_length:
                self._drop(1)
                continue
            if self.status_only and dxl_id == BROADCAST_ID:
                self._drop(1)
                continue
            total = 7 + length
            if len(buf) < total:
                return None
            frame = bytes(buf[:total])
            if crc16(frame[:-2]) != int.from_bytes(frame[-2:], "little"):
                self._drop(1)
                self.crc_errors += 1
                raise PacketError(f"bad CRC in a packet from id {dxl_id}")
            instruction = frame[7]
            if self.status_only and instruction != Instruction.STATUS:
                self._drop(1)
                continue
            del buf[:total]
            return Packet(dxl_id, instruction, unstuff(frame[8:-2]))

    def packets(self) -> list[Packet]:
        """Every complete packet now buffered; skips (and counts) bad-CRC frames."""
        out = []
        while True:
            try:
                packet = self.next_packet()
            except PacketError:
                continue
            if packet is None:
                return out
            out.append(packet)


def parse_packet(data: bytes, *, max_length: int = DEFAULT_MAX_LENGTH) -> Packet:
    """The first packet in ``data`` (garbage before it is skipped); PacketError if none."""
    parser = PacketParser(max_length=max_length)
    parser.feed(bytes(data))
    packet = parser.next_packet()
    if packet is None:
        raise PacketError(f"no complete packet in {len(data)} bytes (truncated or garbage)")
    return packet


def parse_status(data: bytes, *, max_length: int = DEFAULT_MAX_LENGTH) -> StatusPacket:
    """The first status packet in ``data``; PacketError if none, truncated or bad CRC."""
    parser = PacketParser(max_length=max_length, status_only=True)
    parser.feed(bytes(data))
    packet = parser.next_packet()
    if packet is None:
        raise PacketError(f"no complete status packet in {len(data)} bytes")
    return as_status(packet)

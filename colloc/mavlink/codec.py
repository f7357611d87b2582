"""Pure framing and conversion: split datagrams into MAVLink frames, Observation <-> message.

No I/O here. Frames are checked for length only; CRC and payload are checked by the generated
dialect's ``decode``.
"""

from __future__ import annotations

import math

from colloc.errors import PacketError
from colloc.mavlink import dialect
from colloc.types import Observation

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
# a datagram holds at most 65507 bytes; the smallest frame is 8 bytes, so this bounds the work
MAX_FRAMES_PER_DATAGRAM = 8192

FLAG_RANGE_VALID = 1
FLAG_BEARING_VALID = 2
FLAG_SIMULATED = 4
FLAG_BEAM_LEAK = 8
FLAGS_MEASURED = FLAG_RANGE_VALID | FLAG_BEARING_VALID


def frame_length(buf, start: int) -> int | None:
    """Length of the frame starting at ``buf[start]`` (a magic byte), or None if truncated."""
    avail = len(buf) - start
    magic = buf[start]
    if magic == MAGIC_V2:
        if avail < 3:
            return None
        total = 12 + buf[start + 1] + (13 if buf[start + 2] & 0x01 else 0)
    else:
        if avail < 2:
            return None
        total = 8 + buf[start + 1]
    return total if total <= avail else None


def split_frames(datagram: bytes) -> tuple[list[bytes], int]:
    """Split one datagram into whole frames. Returns (frames, garbage_runs).

    ``garbage_runs`` counts stretches of bytes that were not part of a whole frame (leading
    junk, a truncated tail): each is one malformed packet for the counters.
    """
    frames: list[bytes] = []
    garbage = 0
    i, n = 0, len(datagram)
    in_junk = False
    find = datagram.find
    while i < n and len(frames) < MAX_FRAMES_PER_DATAGRAM:
        b = datagram[i]
        if b == MAGIC_V2 or b == MAGIC_V1:
            length = frame_length(datagram, i)
            if length is not None:
                frames.append(datagram[i : i + length])
                i += length
                in_junk = False
                continue
        if not in_junk:
            garbage += 1
            in_junk = True
        # skip to the next candidate magic byte in C, not byte by byte in Python
        nxt = [j for j in (find(b"\xfd", i + 1), find(b"\xfe", i + 1)) if j >= 0]
        i = min(nxt) if nxt else n
    return frames, garbage


_parser = None


def parser():
    """A MAVLink instance of the colloc dialect used for decoding only (no signing state)."""
    global _parser
    if _parser is None:
        mod = dialect.load()
        _parser = mod.MAVLink(None, srcSystem=0, srcComponent=0)
        _parser.robust_parsing = True
    return _parser


def decode(frame: bytes):
    """Decode one frame (CRC checked). Raises PacketError."""
    mod = dialect.load()
    try:
        return parser().decode(bytearray(frame))
    except (mod.MAVError, IndexError, ValueError) as exc:
        raise PacketError(f"bad MAVLink frame: {exc}") from None


def header_ids(frame: bytes) -> tuple[int, int]:
    """(system id, component id) of a v2 frame."""
    return frame[5], frame[6]


def observation_from_message(msg, source_system: int) -> Observation:
    """COLLOC_OBSERVATION -> Observation. Raises PacketError when it is not a usable one."""
    if msg.observer != source_system:
        raise PacketError(
            f"observation claims observer {msg.observer} but came from system {source_system}"
        )
    try:
        return Observation(
            observer_id=int(msg.observer),
            target_id=int(msg.target),
            t_capture_us=int(msg.t_capture_us),
            range_m=float(msg.range_m),
            bearing_rad=float(msg.bearing_rad),
            var_range_m2=float(msg.var_range_m2),
            var_bearing_rad2=float(msg.var_bearing_rad2),
        )
    except ValueError as exc:
        raise PacketError(str(exc)) from None


def observation_message(mav, obs: Observation, flags: int = FLAGS_MEASURED):
    """Observation -> COLLOC_OBSERVATION message object (values go to float32 on the wire)."""
    for name in ("observer_id", "target_id"):
        value = getattr(obs, name)
        if not 0 < value < 256:
            raise PacketError(f"{name} must be a MAVLink system id 1..255, got {value}")
    if not 0 <= obs.t_capture_us < 2**64:
        raise PacketError(f"t_capture_us out of range: {obs.t_capture_us}")
    values = (obs.range_m, obs.bearing_rad, obs.var_range_m2, obs.var_bearing_rad2)
    if not all(math.isfinite(v) and abs(v) < 3.0e38 for v in values):
        raise PacketError(f"observation does not fit float32: {obs}")
    return mav.colloc_observation_encode(
        obs.t_capture_us,
        obs.range_m,
        obs.bearing_rad,
        obs.var_range_m2,
        obs.var_bearing_rad2,
        obs.observer_id,
        obs.target_id,
        flags,
    )

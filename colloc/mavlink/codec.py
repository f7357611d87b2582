"""Pure framing and conversion: split datagrams into MAVLink frames, Observation <-> message.

No I/O here. Frames are checked for length only; CRC and payload are checked by the generated
dialect's ``decode``.
"""

from __future__ import annotations

import math

from colloc.base.errors import PacketError
from colloc.base.types import Observation
from colloc.mavlink import dialect

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
# a datagram holds at most 65507 bytes; the smallest frame is 8 bytes, so this bounds the work
MAX_FRAMES_PER_DATAGRAM = 8192

FLAG_RANGE_VALID = 1
FLAG_BEARING_VALID = 2
FLAG_SIMULATED = 4
FLAG_BEAM_LEAK = 8
FLAGS_MEASURED = FLAG_RANGE_VALID | FLAG_BEARING_VALID

# What a unit can physically measure. Both ends check it: a publisher refuses to send anything
# else and a listener drops it (counted by reason) before it can reach fusion. A range of 0 (a
# lidar glitch) or 1e30 would otherwise divide by zero or overflow downstream.
MIN_RANGE_M = 0.01  # centre to centre: two units are never closer than this
MAX_RANGE_M = 100.0  # LIDAR-Lite v3 reaches 40 m
MAX_ABS_BEARING_RAD = 2.0 * math.pi  # bearings are wrapped to (-pi, pi]; a turn of slack
MAX_VAR_RANGE_M2 = 100.0
MAX_VAR_BEARING_RAD2 = 10.0


class ImplausibleObservation(PacketError):
    """A well-formed observation with values no unit can measure; ``reason`` names the check
    (the listener's counter): ``nonfinite``, ``bad_range``, ``bad_bearing``, ``bad_variance``,
    ``bad_unit_id``."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def observation_problem(obs: Observation) -> tuple[str, str] | None:
    """(reason, message) if ``obs`` is outside what a unit can measure, else None."""
    return values_problem(obs.observer_id, obs.target_id, range_m=obs.range_m,
                          bearing_rad=obs.bearing_rad, var_range_m2=obs.var_range_m2,
                          var_bearing_rad2=obs.var_bearing_rad2)


def values_problem(observer: int, target: int, *, range_m: float, bearing_rad: float,
                   var_range_m2: float, var_bearing_rad2: float) -> tuple[str, str] | None:
    """The checks of :func:`observation_problem` on raw field values."""
    values = (range_m, bearing_rad, var_range_m2, var_bearing_rad2)
    if not all(math.isfinite(v) for v in values):
        return "nonfinite", f"non-finite value in {values} (unit {observer} -> {target})"
    if not MIN_RANGE_M <= range_m <= MAX_RANGE_M:
        return "bad_range", (f"range_m {range_m!r} outside [{MIN_RANGE_M}, {MAX_RANGE_M}] m "
                             f"(unit {observer} -> {target})")
    if not abs(bearing_rad) <= MAX_ABS_BEARING_RAD:
        return "bad_bearing", f"bearing_rad {bearing_rad!r} beyond +-2 pi"
    if not (0.0 < var_range_m2 <= MAX_VAR_RANGE_M2
            and 0.0 < var_bearing_rad2 <= MAX_VAR_BEARING_RAD2):
        return "bad_variance", (f"variances must be > 0 and at most {MAX_VAR_RANGE_M2} m^2 / "
                                f"{MAX_VAR_BEARING_RAD2} rad^2, got {var_range_m2!r}, "
                                f"{var_bearing_rad2!r}")
    for name, value in (("observer", observer), ("target", target)):
        if not 0 < value < 256:
            return "bad_unit_id", f"{name} must be a MAVLink system id 1..255, got {value}"
    if observer == target:
        return "bad_unit_id", f"unit {observer} cannot observe itself"
    return None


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


def split_frames(datagram: bytes, max_frames: int = MAX_FRAMES_PER_DATAGRAM
                 ) -> tuple[list[bytes], int]:
    """Split one datagram into at most ``max_frames`` whole frames. Returns (frames,
    garbage_runs).

    ``garbage_runs`` counts stretches of bytes that were not part of a whole frame (leading
    junk, a truncated tail): each is one malformed packet for the counters.
    """
    frames: list[bytes] = []
    garbage = 0
    i, n = 0, len(datagram)
    in_junk = False
    find = datagram.find
    while i < n and len(frames) < max_frames:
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


def observation_from_message(msg, source_system: int) -> Observation:
    """COLLOC_OBSERVATION -> Observation. Raises PacketError when it is not a usable one
    (:class:`ImplausibleObservation`, with its reason, for values no unit can measure)."""
    if msg.observer != source_system:
        raise PacketError(
            f"observation claims observer {msg.observer} but came from system {source_system}"
        )
    problem = values_problem(msg.observer, msg.target, range_m=msg.range_m,
                             bearing_rad=msg.bearing_rad, var_range_m2=msg.var_range_m2,
                             var_bearing_rad2=msg.var_bearing_rad2)
    if problem is not None:
        raise ImplausibleObservation(*problem)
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
    """Observation -> COLLOC_OBSERVATION message object (values go to float32 on the wire).

    Raises :class:`ImplausibleObservation` for values no unit can measure (see
    :func:`observation_problem`), PacketError for a capture time that does not fit."""
    problem = observation_problem(obs)
    if problem is not None:
        raise ImplausibleObservation(problem[0], f"refusing to send: {problem[1]}")
    if not 0 <= obs.t_capture_us < 2**64:
        raise PacketError(f"t_capture_us out of range: {obs.t_capture_us}")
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

"""MAVLink 2 signing: set up outgoing signatures; verify incoming frames without shared state.

pymavlink's own ``check_signature`` records a stream's timestamp *before* it checks the HMAC, so
one forged frame with a far-future timestamp for a (link_id, sysid, compid) makes every later
genuine frame of that stream look replayed. :class:`SignatureVerifier` checks the HMAC first and
only then touches its replay table, so forged traffic cannot change what it accepts.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import struct
import time

from colloc.errors import ConfigError

# signing timestamps count 10 us ticks since 2015-01-01T00:00:00Z (MAVLink 2 spec)
_EPOCH_2015_S = 1420070400
_TICKS_PER_S = 100_000
SIGNATURE_LEN = 13  # link_id (1) + timestamp (6) + signature (6)
IFLAG_SIGNED = 0x01
# a new stream may start at most this far behind our clock (the spec's one minute)
NEW_STREAM_WINDOW_TICKS = 60 * _TICKS_PER_S


class Verdict(enum.IntEnum):
    ACCEPT = 0
    UNSIGNED = 1
    BAD_SIGNATURE = 2
    REPLAYED = 3


def signing_timestamp(now_s: float | None = None) -> int:
    """The MAVLink 2 signing timestamp (10 us ticks since 2015) for a UNIX time."""
    now_s = time.time() if now_s is None else now_s
    return max(0, int((now_s - _EPOCH_2015_S) * _TICKS_PER_S))


def check_key(key: bytes) -> bytes:
    if not isinstance(key, bytes | bytearray) or len(key) != 32:
        raise ConfigError("a MAVLink 2 signing key is 32 bytes")
    return bytes(key)


def setup_signing(mav, key: bytes, link_id: int, timestamp: int | None = None) -> None:
    """Sign everything ``mav`` (a generated-dialect MAVLink instance) sends from now on.

    Incoming verification is not delegated to ``mav`` (see the module note); ``mav`` is used
    for encoding only.
    """
    if not 0 <= link_id <= 255:
        raise ConfigError(f"link_id must be 0..255, got {link_id}")
    mav.signing.secret_key = check_key(key)
    mav.signing.link_id = link_id
    mav.signing.timestamp = signing_timestamp() if timestamp is None else timestamp
    mav.signing.sign_outgoing = True


def bump_timestamp(mav) -> None:
    """Keep the outgoing timestamp at least at wall-clock time (restarts stay monotonic)."""
    if mav.signing.sign_outgoing:
        mav.signing.timestamp = max(mav.signing.timestamp, signing_timestamp())


class SignatureVerifier:
    """Checks MAVLink 2 frames against one key, with per-stream replay protection.

    A stream is (link_id, system id, component id), as in the MAVLink 2 signing spec. Frames must
    carry strictly increasing timestamps per stream; a stream never seen before is accepted if
    its timestamp is no more than a minute behind the newest authenticated timestamp (or the
    wall clock).
    """

    def __init__(self, key: bytes, clock=time.time):
        self._key = check_key(key)
        self._clock = clock
        self._streams: dict[tuple[int, int, int], int] = {}
        self._newest = 0

    def check(self, frame: bytes | bytearray | memoryview) -> Verdict:
        """Verdict for one complete MAVLink 2 frame (header..signature)."""
        if len(frame) < 12 + SIGNATURE_LEN or frame[0] != 0xFD or not frame[2] & IFLAG_SIGNED:
            return Verdict.UNSIGNED
        expected = hashlib.sha256(self._key + bytes(frame[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(frame[-6:])):
            return Verdict.BAD_SIGNATURE
        link_id = frame[-13]
        (low, high) = struct.unpack_from("<IH", frame, len(frame) - 12)
        stamp = low | (high << 32)
        stream = (link_id, frame[5], frame[6])
        last = self._streams.get(stream)
        if last is not None:
            if stamp <= last:
                return Verdict.REPLAYED
        else:
            now = max(self._newest, signing_timestamp(self._clock()))
            if stamp + NEW_STREAM_WINDOW_TICKS < now:
                return Verdict.REPLAYED
        self._streams[stream] = stamp
        self._newest = max(self._newest, stamp)
        return Verdict.ACCEPT

"""MAVLink 2 signing: set up outgoing signatures; verify incoming frames without shared state.

pymavlink's own ``check_signature`` records a stream's timestamp *before* it checks the HMAC, so
one forged frame with a far-future timestamp for a (link_id, sysid, compid) makes every later
genuine frame of that stream look replayed. :class:`SignatureVerifier` checks the HMAC first and
only then touches its replay table, so forged traffic cannot change what it accepts.

Cheap checks come first (length, magic, the signed flag, the timestamp against the replay table
and the clock), so a flood of fake-signed frames costs no HMAC unless its timestamps are
plausible. A timestamp more than ``future_tolerance_s`` ahead of our clock is refused
(``FUTURE``): one genuine-looking frame from a year ahead would otherwise lock its stream (and,
through the new-stream window, every new stream) out until a restart.

The MAVLink 2 signing spec asks a receiver to keep each stream's last timestamp across restarts
(about once a minute): with ``state_path`` the table is loaded at start and saved by
``maybe_save`` (every ``save_period_s``) and ``save``, so captured frames stay refused after
a restart.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import json
import os
import struct
import time

from colloc.base.errors import ConfigError

# signing timestamps count 10 us ticks since 2015-01-01T00:00:00Z (MAVLink 2 spec)
_EPOCH_2015_S = 1420070400
_TICKS_PER_S = 100_000
SIGNATURE_LEN = 13  # link_id (1) + timestamp (6) + signature (6)
IFLAG_SIGNED = 0x01
# a new stream may start at most this far behind our clock (the spec's one minute)
NEW_STREAM_WINDOW_TICKS = 60 * _TICKS_PER_S
# how far ahead of our clock a timestamp may be (units' clocks are NTP-synchronised)
FUTURE_TOLERANCE_S = 5.0
SAVE_PERIOD_S = 60.0


class Verdict(enum.IntEnum):
    ACCEPT = 0
    UNSIGNED = 1
    BAD_SIGNATURE = 2
    REPLAYED = 3
    FUTURE_TIMESTAMP = 4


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
    carry strictly increasing timestamps per stream, no more than ``future_tolerance_s`` ahead of
    the clock; a stream never seen before is accepted if its timestamp is no more than a minute
    behind the newest authenticated timestamp (or the wall clock).
    """

    def __init__(self, key: bytes, clock=time.time, *,
                 future_tolerance_s: float | None = FUTURE_TOLERANCE_S,
                 state_path: str | None = None, save_period_s: float = SAVE_PERIOD_S):
        self._key = check_key(key)
        self._clock = clock
        # None: no bound (a peer whose clock is not ours, e.g. an autopilot's boot-time stamps)
        self._future_ticks = 1 << 62 if future_tolerance_s is None else int(
            future_tolerance_s * _TICKS_PER_S)
        self._streams: dict[tuple[int, int, int], int] = {}
        self._newest = 0
        self.state_path = state_path
        self._save_period_s = save_period_s
        self._next_save = time.monotonic() + save_period_s
        self._dirty = False
        self.save_errors = 0
        if state_path is not None:
            self._load(state_path)

    def _load(self, path: str) -> None:
        try:
            with open(path) as f:
                data = json.load(f)
            streams = {tuple(int(v) for v in k.split(":")): int(t) for k, t in data.items()}
        except FileNotFoundError:
            return
        except (OSError, ValueError, AttributeError, TypeError) as exc:
            raise ConfigError(f"signing state {path}: unreadable ({exc}); delete it to start "
                              f"afresh (captured frames younger than a minute are then "
                              f"accepted once)") from None
        now = signing_timestamp(self._clock())
        for stream, stamp in streams.items():
            if len(stream) == 3:  # a stamp from beyond our tolerance is not kept (see above)
                self._streams[stream] = min(stamp, now + self._future_ticks)
        self._newest = max(self._streams.values(), default=0)

    def save(self) -> None:
        """Write the stream table (atomically: a kill mid-write leaves the old one)."""
        if self.state_path is None:
            return
        tmp = self.state_path + ".tmp"
        try:
            with open(tmp, "w") as f:
                json.dump({":".join(map(str, k)): v for k, v in sorted(self._streams.items())}, f)
            os.replace(tmp, self.state_path)
            self._dirty = False
        except OSError:
            self.save_errors += 1  # counted; the listener keeps working from memory

    def maybe_save(self, now_monotonic: float | None = None) -> None:
        now = time.monotonic() if now_monotonic is None else now_monotonic
        if self._dirty and now >= self._next_save:
            self._next_save = now + self._save_period_s
            self.save()

    def check(self, frame: bytes | bytearray | memoryview) -> Verdict:
        """Verdict for one complete MAVLink 2 frame (header..signature)."""
        if len(frame) < 12 + SIGNATURE_LEN or frame[0] != 0xFD or not frame[2] & IFLAG_SIGNED:
            return Verdict.UNSIGNED
        # the timestamp first: rejecting on it changes no state, and costs no HMAC
        link_id = frame[-13]
        (low, high) = struct.unpack_from("<IH", frame, len(frame) - 12)
        stamp = low | (high << 32)
        stream = (link_id, frame[5], frame[6])
        now = signing_timestamp(self._clock())
        if stamp > now + self._future_ticks:
            return Verdict.FUTURE_TIMESTAMP
        last = self._streams.get(stream)
        if last is not None:
            if stamp <= last:
                return Verdict.REPLAYED
        elif stamp + NEW_STREAM_WINDOW_TICKS < max(self._newest, now):
            return Verdict.REPLAYED
        expected = hashlib.sha256(self._key + bytes(frame[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(frame[-6:])):
            return Verdict.BAD_SIGNATURE
        self._streams[stream] = stamp
        self._newest = max(self._newest, stamp)
        self._dirty = True
        return Verdict.ACCEPT

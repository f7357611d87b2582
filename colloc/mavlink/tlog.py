"""Telemetry logs (.tlog): each frame as sent or received, prefixed by an 8-byte big-endian
UNIX time in microseconds. This is the format MAVProxy writes and pymavlink's ``mavlogfile``
reads (``mavutil.mavlink_connection("x.tlog")``).

A writer flushes at least every ``flush_period_s`` (200 ms), so a killed process loses at most
that much. :func:`fresh_path` picks a new file for a new session (``hub.tlog`` exists ->
``hub-1.tlog``...), so sessions are never mixed in one log.
"""

from __future__ import annotations

import os
import struct
import threading
import time
from collections.abc import Iterator

from colloc.base.errors import ConfigError, PacketError
from colloc.mavlink.codec import MAGIC_V1, MAGIC_V2, frame_length

_STAMP = struct.Struct(">Q")


FLUSH_PERIOD_S = 0.2


def fresh_path(path: str | os.PathLike) -> str:
    """``path`` if it does not exist or is empty, else the first free ``STEM-N.SUFFIX``."""
    path = os.fspath(path)
    if not os.path.exists(path) or (os.path.isfile(path) and os.path.getsize(path) == 0):
        return path
    stem, suffix = os.path.splitext(path)
    n = 1
    while os.path.exists(f"{stem}-{n}{suffix}"):
        n += 1
    return f"{stem}-{n}{suffix}"


class TlogWriter:
    """Append frames to a .tlog. Thread-safe (the pose streamer may write from its thread).

    Flushed when a write finds the last flush ``flush_period_s`` old, and by ``maybe_flush``
    (call it from a loop so a quiet log is flushed too)."""

    def __init__(self, path: str | os.PathLike, clock_us=None,
                 flush_period_s: float = FLUSH_PERIOD_S):
        self.path = os.fspath(path)
        folder = os.path.dirname(os.path.abspath(self.path))
        if not os.path.isdir(folder):
            raise ConfigError(f"tlog {self.path}: folder {folder} does not exist")
        if os.path.isdir(self.path):
            raise ConfigError(f"tlog {self.path}: is a directory, not a file")
        try:
            self._file = open(self.path, "ab")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise ConfigError(f"tlog {self.path}: cannot write ({exc.strerror})") from None
        self._lock = threading.Lock()
        self._clock_us = clock_us or (lambda: time.time_ns() // 1000)
        self._flush_period_s = flush_period_s
        self._next_flush = time.monotonic() + flush_period_s
        self.frames = 0

    def write(self, frame: bytes, t_us: int | None = None) -> None:
        stamp = self._clock_us() if t_us is None else t_us
        with self._lock:
            self._file.write(_STAMP.pack(stamp) + bytes(frame))
            self.frames += 1
        self.maybe_flush()

    def maybe_flush(self) -> None:
        """Flush if the last flush is ``flush_period_s`` old."""
        now = time.monotonic()
        if now >= self._next_flush:
            self._next_flush = now + self._flush_period_s
            self.flush()

    def flush(self) -> None:
        with self._lock:
            if not self._file.closed:
                self._file.flush()

    def close(self) -> None:
        with self._lock:
            if not self._file.closed:
                self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class TlogCorrupt(PacketError):
    """A .tlog record that cannot be read; ``offset`` is the byte where the record starts."""

    def __init__(self, message: str, offset: int):
        super().__init__(message)
        self.offset = offset


def read_tlog(path: str | os.PathLike) -> Iterator[tuple[int, bytes]]:
    """Yield (t_us, frame) for every frame in a .tlog; raise :class:`TlogCorrupt` (a
    PacketError) at the first record that cannot be read, after every good one before it."""
    for _offset, t_us, frame in read_records(path):
        yield t_us, frame


def read_records(path: str | os.PathLike) -> Iterator[tuple[int, int, bytes]]:
    """As :func:`read_tlog`, with each record's byte offset first: (offset, t_us, frame)."""
    data = open(path, "rb").read()  # noqa: SIM115 - logs are small enough to read at once
    i, n = 0, len(data)
    while i < n:
        if n - i < 9:
            raise TlogCorrupt(f"{path}: truncated record at byte {i}", i)
        (t_us,) = _STAMP.unpack_from(data, i)
        start = i + 8
        if data[start] not in (MAGIC_V1, MAGIC_V2):
            raise TlogCorrupt(f"{path}: no MAVLink magic at byte {start}", i)
        length = frame_length(data, start)
        if length is None:
            raise TlogCorrupt(f"{path}: truncated frame at byte {start}", i)
        yield i, t_us, data[start : start + length]
        i = start + length

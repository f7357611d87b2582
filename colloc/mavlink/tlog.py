"""Telemetry logs (.tlog): each frame as sent or received, prefixed by an 8-byte big-endian
UNIX time in microseconds. This is the format MAVProxy writes and pymavlink's ``mavlogfile``
reads (``mavutil.mavlink_connection("x.tlog")``).
"""

from __future__ import annotations

import os
import struct
import threading
import time
from collections.abc import Iterator

from colloc.errors import PacketError
from colloc.mavlink.codec import MAGIC_V1, MAGIC_V2, frame_length

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Append frames to a .tlog. Thread-safe (the pose streamer may write from its thread)."""

    def __init__(self, path: str | os.PathLike, clock_us=None):
        self.path = os.fspath(path)
        self._file = open(self.path, "ab")  # noqa: SIM115 - closed in close()
        self._lock = threading.Lock()
        self._clock_us = clock_us or (lambda: time.time_ns() // 1000)
        self.frames = 0

    def write(self, frame: bytes, t_us: int | None = None) -> None:
        stamp = self._clock_us() if t_us is None else t_us
        with self._lock:
            self._file.write(_STAMP.pack(stamp) + bytes(frame))
            self.frames += 1

    def flush(self) -> None:
        with self._lock:
            self._file.flush()

    def close(self) -> None:
        with self._lock:
            if not self._file.closed:
                self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_tlog(path: str | os.PathLike) -> Iterator[tuple[int, bytes]]:
    """Yield (t_us, frame) for every frame in a .tlog; raise PacketError on a corrupt record."""
    data = open(path, "rb").read()  # noqa: SIM115 - logs are small enough to read at once
    i, n = 0, len(data)
    while i < n:
        if n - i < 9:
            raise PacketError(f"{path}: truncated record at byte {i}")
        (t_us,) = _STAMP.unpack_from(data, i)
        start = i + 8
        if data[start] not in (MAGIC_V1, MAGIC_V2):
            raise PacketError(f"{path}: no MAVLink magic at byte {start}")
        length = frame_length(data, start)
        if length is None:
            raise PacketError(f"{path}: truncated frame at byte {start}")
        yield t_us, data[start : start + length]
        i = start + length

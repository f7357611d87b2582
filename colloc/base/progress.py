"""A progress bar on stderr for long commands (``colloc eval mrclam``, ``colloc sim``).

Long loops call :func:`update` with how far they are; that is a no-op unless the ``colloc``
dispatcher opened a bar (only when stderr is a terminal and the command was not given
``--json``), so library code and tests pay one attribute check and print nothing.
"""

from __future__ import annotations

import contextlib
import sys
import time

_WIDTH = 30
_MIN_PERIOD_S = 0.2  # redraws at most 5 times a second: the bar must not cost the loop


class Bar:
    def __init__(self, label: str, stream=None, clock=time.monotonic):
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self._clock = clock
        self._t0 = clock()
        self._last_draw = -1e9
        self._drawn = False

    def update(self, done: float, total: float) -> None:
        now = self._clock()
        if now - self._last_draw < _MIN_PERIOD_S or total <= 0:
            return
        self._last_draw = now
        share = min(max(done / total, 0.0), 1.0)
        filled = int(round(share * _WIDTH))
        self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (_WIDTH - filled)}] "
                          f"{share:4.0%} {now - self._t0:5.0f} s")
        self.stream.flush()
        self._drawn = True

    def close(self) -> None:
        if self._drawn:  # clear the line so what follows starts clean
            self.stream.write("\r\x1b[K")
            self.stream.flush()


_current: Bar | None = None


def update(done: float, total: float) -> None:
    """Report progress of the running command (no-op without an open bar)."""
    if _current is not None:
        _current.update(done, total)


def wanted(argv: list[str], stream=None) -> bool:
    """A bar only for a person watching a terminal, never into machine output."""
    stream = stream if stream is not None else sys.stderr
    isatty = getattr(stream, "isatty", None)
    return bool(isatty and isatty()) and "--json" not in argv and "--jsonl" not in argv


@contextlib.contextmanager
def bar(label: str, enabled: bool = True, stream=None):
    global _current
    if not enabled:
        yield None
        return
    previous, _current = _current, Bar(label, stream)
    try:
        yield _current
    finally:
        _current.close()
        _current = previous

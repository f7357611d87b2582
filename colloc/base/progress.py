"""A progress bar on stderr for long commands (``colloc eval mrclam``, ``colloc sim``).

Long loops call :func:`update` with how far they are; that is a no-op unless the ``colloc``
dispatcher opened a bar (only when stderr is a terminal and the command was not given
``--json``), so library code and tests pay one attribute check and print nothing. A loop over
steps that each report their own progress (the stations of a stationary experiment) wraps
step k of n in :func:`part`, so the bar runs once from 0 to 100 % instead of once per step.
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

    def update(self, share: float) -> None:
        """Draw the bar at ``share`` (0-1) of the whole command."""
        now = self._clock()
        if now - self._last_draw < _MIN_PERIOD_S:
            return
        self._last_draw = now
        share = min(max(share, 0.0), 1.0)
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
_span = (0.0, 1.0)  # the share of the whole command that the running part covers


def update(done: float, total: float) -> None:
    """Report progress of the running command, or of the running :func:`part` of it (no-op
    without an open bar)."""
    if _current is not None and total > 0:
        lo, hi = _span
        _current.update(lo + (hi - lo) * min(max(done / total, 0.0), 1.0))


@contextlib.contextmanager
def part(index: int, count: int):
    """Inside, :func:`update` reports on step ``index`` of ``count`` equal steps of the
    enclosing span (parts nest)."""
    global _span
    if not 0 <= index < count:
        raise ValueError(f"progress.part: step {index} of {count}")
    previous = _span
    lo, hi = previous
    width = (hi - lo) / count
    _span = (lo + index * width, lo + (index + 1) * width)
    try:
        yield
    finally:
        _span = previous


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

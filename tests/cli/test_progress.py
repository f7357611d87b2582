"""One progress bar per command: steps that each report their own progress share it."""

import io
import re

import pytest

from colloc.base import progress


class _Tty(io.StringIO):
    def isatty(self):
        return True


def _shares(text: str) -> list[int]:
    return [int(m) for m in re.findall(r"\] +(\d+)%", text)]


def test_parts_run_the_bar_once_from_0_to_100():
    stream, now = _Tty(), [0.0]
    with progress.bar("colloc sim", stream=stream) as bar:
        bar._clock = lambda: now[0]
        for station in range(3):  # as the stationary experiment's stations
            with progress.part(station, 3):
                for k in range(4):
                    now[0] += 0.25  # simulated time: every update is due
                    progress.update(k + 1, 4)
    shares = _shares(stream.getvalue())
    assert shares == sorted(shares) and shares[0] == 8 and shares[-1] == 100
    assert shares[3] == 33 and shares[7] == 67  # each station ends at its third


def test_parts_nest_and_restore_the_span():
    stream, now = _Tty(), [0.0]
    with progress.bar("x", stream=stream) as bar:
        bar._clock = lambda: now[0]
        with progress.part(1, 2):
            with progress.part(0, 2):
                now[0] += 1
                progress.update(1, 1)  # the end of the first quarter of the second half
        now[0] += 1
        progress.update(1, 10)  # outside the parts: the whole command's share again
    assert _shares(stream.getvalue()) == [75, 10]


def test_a_part_outside_its_count_is_refused():
    with pytest.raises(ValueError, match="step 3 of 3"):
        with progress.part(3, 3):
            pass

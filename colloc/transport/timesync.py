"""MAVLink TIMESYNC (#111) on the autopilot link: answer the autopilot's requests, send our own,
and estimate the offset between the autopilot's clock and ours.

The protocol (common.xml): a request carries ``tc1 = 0`` and ``ts1`` = the sender's clock in ns;
the answer echoes ``ts1`` and puts the answerer's clock in ``tc1``. From the answer to our own
request, received at local time ``t4``: round trip ``rtt = t4 - ts1`` and, assuming the two legs
take equally long, ``offset = tc1 - (ts1 + t4) / 2`` (autopilot minus local).

What the autopilots do with it (read in their sources):
- ArduPilot ``GCS_MAVLINK::handle_timesync`` answers a request with ``tc1`` = its
  ``micros64()`` (time since boot) x 1000, stamped at the packet's arrival; it only logs the
  answers to its own requests. Its pose handlers map our ``time_usec`` onto its clock with
  ``correct_offboard_timestamp_usec_to_ms`` (a jitter-corrected minimum-lag fit), which takes
  either a UNIX stamp or one in its boot time base.
- PX4 ``MavlinkTimesync`` / ``Timesync::sync_stamp`` originates requests and, once converged on
  our answers, adds its own offset estimate to every ``time_usec`` we send; until then it
  replaces our stamp by the arrival time. So for PX4 we answer and keep our own time base (a
  stamp already in PX4's base would be shifted twice).

Samples are kept in a short window; the estimate is the offset of the sample with the smallest
round trip (the least queueing, so the least asymmetric), which is robust on a loaded host.
"""

from __future__ import annotations

import math
from collections import deque

# a request older than this is forgotten (its answer would be stale anyway)
PENDING_MAX = 16
WINDOW = 16  # samples the estimate chooses from
CONVERGED_SAMPLES = 3


class TimeSync:
    """Clock-offset estimator for one link. All times are integers in nanoseconds.

    ``handle(tc1, ts1, now_ns)`` for every TIMESYNC received; returns ``(tc1, ts1)`` of the
    answer to send, or None. ``request(now_ns)`` returns the ``ts1`` of a new request to send
    (with ``tc1 = 0``).
    """

    def __init__(self, max_rtt_ns: int = 200_000_000):
        self.max_rtt_ns = int(max_rtt_ns)
        self._pending: deque[int] = deque(maxlen=PENDING_MAX)
        self._samples: deque[tuple[int, int]] = deque(maxlen=WINDOW)  # (rtt_ns, offset_ns)
        self.answered = 0  # requests from the autopilot that we answered
        self.replies = 0  # answers to our requests that we used
        self.rejected = 0  # answers we could not use (unknown ts1, rtt too long)

    # -- estimate ---------------------------------------------------------------------------
    @property
    def converged(self) -> bool:
        return len(self._samples) >= CONVERGED_SAMPLES

    @property
    def offset_ns(self) -> int | None:
        """Autopilot clock minus ours (ns), or None before CONVERGED_SAMPLES samples."""
        if not self.converged:
            return None
        return min(self._samples)[1]

    @property
    def offset_us(self) -> int | None:
        off = self.offset_ns
        return None if off is None else int(round(off / 1000.0))

    @property
    def rtt_ns(self) -> int | None:
        return min(self._samples)[0] if self._samples else None

    def to_autopilot_us(self, t_local_us: int) -> int | None:
        """A local time (us) in the autopilot's time base, or None while unknown."""
        off = self.offset_us
        return None if off is None else int(t_local_us) + off

    # -- protocol ---------------------------------------------------------------------------
    def request(self, now_ns: int) -> int:
        ts1 = int(now_ns)
        if ts1 <= 0:
            raise ValueError(f"TIMESYNC ts1 must be > 0, got {ts1}")
        self._pending.append(ts1)
        return ts1

    def handle(self, tc1: int, ts1: int, now_ns: int) -> tuple[int, int] | None:
        tc1, ts1, now_ns = int(tc1), int(ts1), int(now_ns)
        if tc1 == 0:
            # the autopilot's request: answer at once with our clock, echoing its ts1
            self.answered += 1
            return now_ns, ts1
        if ts1 not in self._pending:
            self.rejected += 1  # someone else's request, or one we forgot
            return None
        self._pending.remove(ts1)
        rtt = now_ns - ts1
        if rtt < 0 or rtt > self.max_rtt_ns:
            self.rejected += 1
            return None
        offset = tc1 - (ts1 + now_ns) // 2
        if not math.isfinite(offset):  # pragma: no cover - ints are always finite
            return None
        self._samples.append((rtt, offset))
        self.replies += 1
        return None

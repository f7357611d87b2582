"""Pose streams of a simulated swarm to one MAVLink endpoint (``colloc sim --mavlink-out``).

One system id per robot (unit id = system id), each with its own HEARTBEAT and pose messages,
all through one UDP socket, scheduled on the simulation clock so a faster- or slower-than-real-
time run still gives ``rate_hz`` per simulated second. With ``realtime=True`` (what ``colloc sim
--mavlink-out`` does unless ``--fast``) each step also waits until the wall clock has caught up
with the simulation: a real autopilot (SITL or hardware) fuses at its own real-time pace and
cannot follow 60 s of poses sent in 1.4 s. A simulation slower than real time is not slowed
further (its lag is counted in ``behind_s``).

    out = SimPoseOut("udpout:127.0.0.1:14550", [2, 3], PoseOutConfig(rate_hz=30.0))
    for t_us, estimates in run:          # estimates: {unit_id: PoseEstimate}
        out.step(t_us, estimates)
    out.close()
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping

from colloc.base.types import PoseEstimate
from colloc.transport.pose_out import PoseOutConfig, PoseStreamer, _Link


class _SharedLink:
    def __init__(self, link: _Link):
        self._link = link

    def write(self, frame: bytes) -> bool:
        return self._link.write(frame)

    def close(self) -> None:  # the owner closes the real link once
        pass


class SimPoseOut:
    """PoseStreamers for every simulated robot, driven by simulation time."""

    def __init__(self, url: str, unit_ids: Iterable[int], config: PoseOutConfig | None = None, *,
                 key: bytes | None = None, tlog=None, realtime: bool = False,
                 sleep: Callable[[float], None] = time.sleep,
                 monotonic: Callable[[], float] = time.monotonic):
        """``config`` applies to every robot's stream (default ``PoseOutConfig()``: 30 Hz
        ODOMETRY, generic profile); ``sleep`` and ``monotonic`` pace a ``realtime`` run."""
        self._link = _Link(url)
        self._t_us = 0
        self.realtime = bool(realtime)
        self._sleep, self._monotonic = sleep, monotonic
        self._wall0: tuple[float, int] | None = None  # (wall s, sim us) at the first step
        self.behind_s = 0.0  # the most the simulation ran behind the wall clock
        shared = _SharedLink(self._link)
        self.streamers = {
            uid: PoseStreamer(url, uid, config, key=key, clock_us=lambda: self._t_us,
                              link=shared, tlog=tlog)
            for uid in unit_ids
        }

    def step(self, t_us: int, estimates: Mapping[int, PoseEstimate]) -> int:
        """Give the estimates at sim time ``t_us`` and send everything due; returns pose sends."""
        self._t_us = int(t_us)
        if self.realtime:
            self._pace(self._t_us)
        sends = 0
        for uid, streamer in self.streamers.items():
            est = estimates.get(uid)
            if est is not None:
                streamer.update(est)
            sends += streamer.run_pending(self._t_us * 1e-6)
        return sends

    def _pace(self, t_us: int) -> None:
        now = self._monotonic()
        if self._wall0 is None:
            self._wall0 = (now, t_us)
            return
        due = self._wall0[0] + (t_us - self._wall0[1]) * 1e-6
        if due > now:
            self._sleep(due - now)
        else:
            self.behind_s = max(self.behind_s, now - due)

    def close(self) -> None:
        for streamer in self.streamers.values():
            streamer.close()
        self._link.close()


def open_sim_out(url: str, unit_ids: Iterable[int], config: PoseOutConfig | None = None,
                 **kwargs) -> SimPoseOut:
    """What ``colloc sim SCENARIO --mavlink-out URL`` calls (SimPoseOut's arguments)."""
    return SimPoseOut(url, unit_ids, config, **kwargs)

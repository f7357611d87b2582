"""The robot's wheel odometry into ``colloc-unit``: MAVLink ODOMETRY (common.xml #331) from the
robot base's driver (mavros' odometry plugin bridging ROS ``/odom``, or a base driver of your
own), over UDP.

Only the twist is used: forward speed ``vx`` and yaw rate ``yawspeed`` in a body frame
(``child_frame_id`` MAV_FRAME_BODY_FRD, or the older MAV_FRAME_BODY_NED, which means the same
for velocities). FRD's z axis points down, so colloc's counter-clockwise yaw rate is
``-yawspeed``. Each sample is stamped on the unit's clock when it arrives (a link on the robot
adds a few ms; the fusion node's odometry model tolerates that).

Never feed the autopilot's own estimate back here: it is fused from colloc's pose, so the loop
would confirm its own errors. Frames from another system or component, outside a body frame,
non-finite, unsigned or wrongly signed (when a key is given), replayed or malformed are dropped
and counted; a sample older than ``max_age_s`` is not used.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from colloc.base.errors import ConfigError
from colloc.base.types import unix_us
from colloc.mavlink import dialect
from colloc.transport.bus import ListenerConfig, ObservationListener

BODY_FRAMES = (8, 12)  # MAV_FRAME_BODY_NED (velocities: = FRD), MAV_FRAME_BODY_FRD
COUNTERS = ("accepted", "wrong_source", "not_body_frame", "nonfinite", "stale")


class MavlinkWheelOdometry:
    """Latest wheel-odometry sample from MAVLink ODOMETRY on ``url`` (``udpin:HOST:PORT``).

    ``poll()`` reads what has arrived and returns ``(t_us, v_mps, omega_radps)`` of the newest
    genuine sample, or None when there is none younger than ``max_age_s``."""

    def __init__(self, url: str, system_id: int, *, component_id: int | None = None,
                 key: bytes | None = None, max_age_s: float = 0.5,
                 clock_us: Callable[[], int] = unix_us):
        if not 1 <= int(system_id) <= 255:
            raise ConfigError(f"odometry system_id must be 1..255, got {system_id}")
        if not (max_age_s > 0 and math.isfinite(max_age_s)):
            raise ConfigError(f"odometry max_age_s must be > 0, got {max_age_s}")
        self._listener = ObservationListener(url, key, ListenerConfig(max_datagrams=64))
        self.port = self._listener.port
        self.system_id = int(system_id)
        self.component_id = component_id
        self._max_age_us = int(max_age_s * 1e6)
        self._clock_us = clock_us
        self._odometry_id = dialect.load().MAVLINK_MSG_ID_ODOMETRY
        self._latest: tuple[int, float, float] | None = None
        self._was_fresh = False
        self.counters = dict.fromkeys(COUNTERS, 0)

    @property
    def link_counters(self) -> dict:
        """The link's own drops: unsigned, bad_signature, replayed, malformed."""
        c = self._listener.counters
        return {k: c[k] for k in ("unsigned", "bad_signature", "replayed", "malformed")}

    def poll(self) -> tuple[int, float, float] | None:
        self._listener.poll()
        for msg in self._listener.messages:
            if msg.get_msgId() == self._odometry_id:
                self._take(msg)
        now = self._clock_us()
        fresh = self._latest is not None and now - self._latest[0] <= self._max_age_us
        if self._was_fresh and not fresh:
            self.counters["stale"] += 1  # once per outage: the robot base went quiet
        self._was_fresh = fresh
        return self._latest if fresh else None

    def _take(self, msg) -> None:
        if msg.get_srcSystem() != self.system_id or (
                self.component_id is not None and msg.get_srcComponent() != self.component_id):
            self.counters["wrong_source"] += 1
            return
        if msg.child_frame_id not in BODY_FRAMES:
            self.counters["not_body_frame"] += 1
            return
        v, omega = float(msg.vx), -float(msg.yawspeed)
        if not (math.isfinite(v) and math.isfinite(omega)):
            self.counters["nonfinite"] += 1
            return
        self.counters["accepted"] += 1
        self._latest = (self._clock_us(), v, omega)

    def close(self) -> None:
        self._listener.close()

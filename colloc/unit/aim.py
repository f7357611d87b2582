"""Aim: the servo, fault-tolerant, and when the target counts as centred."""

from __future__ import annotations

import math

from colloc.base.errors import BusError, DeviceTimeout, PacketError, ServoError
from colloc.base.types import wrap_angle
from colloc.drivers.interfaces import PanServo
from colloc.unit.params import AimParams

SERVO_LIMIT_RAD = math.pi  # position mode: one revolution, no wrap through the back
_SERVO_ERRORS = (DeviceTimeout, ServoError, PacketError, BusError)


class ServoPort:
    """The servo behind every part that moves or reads it: a failed call is counted
    (``servo_timeouts``, ``servo_errors``) and reported as not done, never raised."""

    def __init__(self, servo: PanServo, counters: dict):
        self.servo = servo
        self.counters = counters
        self.goal_rad: float | None = None  # the last goal the servo accepted

    def call(self, name: str, *args) -> tuple[bool, object]:
        """(done, result) of ``servo.<name>(*args)``."""
        try:
            return True, getattr(self.servo, name)(*args)
        except DeviceTimeout:
            self.counters["servo_timeouts"] += 1
        except _SERVO_ERRORS:
            self.counters["servo_errors"] += 1
        return False, None

    def set_goal(self, angle_rad: float) -> None:
        goal = max(-SERVO_LIMIT_RAD, min(SERVO_LIMIT_RAD, wrap_angle(angle_rad)))
        ok, _ = self.call("set_goal_angle", goal)
        if ok:
            self.goal_rad = goal


class Aim:
    """Turns the servo towards a target seen ``alpha`` off the image centre until it is
    centred within a tolerance tighter than the landmark's half-width, so the beam hits it."""

    def __init__(self, params: AimParams, port: ServoPort, landmark_radius_m: float):
        self.params = params
        self.port = port
        self.landmark_radius_m = landmark_radius_m

    def tolerance(self, last_range_m: float | None) -> float:
        if last_range_m:
            half_width = math.atan2(self.landmark_radius_m, last_range_m)
            return min(self.params.centre_tolerance_rad, 0.8 * half_width)
        return self.params.centre_tolerance_rad

    def centred(self, alpha_rad: float, angle_rad: float, last_range_m: float | None) -> bool:
        """True when centred; otherwise turns towards the target and returns False."""
        if abs(alpha_rad) > self.tolerance(last_range_m):
            self.port.set_goal(angle_rad + alpha_rad)
            return False
        return True

"""The few value types shared across the package.

Conventions (docs/architecture.md): SI units in names; world frame is an ENU-like plane, x east,
y north, angles counter-clockwise from +x; bearings are relative to the observer's heading, so a
target seen at (range_m, bearing_rad) from a unit at pose (x, y, phi) lies at
(x + range_m cos(bearing_rad + phi), y + range_m sin(bearing_rad + phi))  -- eq. 3.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np


def wrap_angle(angle_rad):
    """Wrap angle(s) to (-pi, pi]. Works on floats and numpy arrays."""
    wrapped = np.mod(np.asarray(angle_rad, dtype=float) + np.pi, 2.0 * np.pi) - np.pi
    wrapped = np.where(wrapped <= -np.pi, wrapped + 2.0 * np.pi, wrapped)
    if np.ndim(wrapped) == 0:
        return float(wrapped)
    return wrapped


class TrackState(IntEnum):
    """What a unit's controller is doing: the values of the MAVLink dialect's
    COLLOC_TRACK_STATE (colloc/mavlink/colloc.xml; a test holds the two equal), here so the
    unit loop and the protocol layer share one definition."""

    IDLE = 0  # not started
    SEARCH = 1  # sweeping the servo, the target not in view
    TRACK = 2  # the target in view: aiming and ranging
    LOST = 3  # the target not found on a full sweep
    FAULT = 4  # a device fault stops measurement


@dataclass(frozen=True, slots=True)
class Observation:
    """One range/bearing measurement from one unit to another, stamped at capture time.

    ``range_m`` is centre to centre: from the observer's rotation axis to the target's landmark
    axis (the unit adds the landmark radius to the lidar's surface reading before emitting).
    ``bearing_rad`` is counter-clockwise from the observer's heading, wrapped to (-pi, pi].
    """

    observer_id: int
    target_id: int
    t_capture_us: int
    range_m: float
    bearing_rad: float
    var_range_m2: float
    var_bearing_rad2: float

    def __post_init__(self):
        values = (self.range_m, self.bearing_rad, self.var_range_m2, self.var_bearing_rad2)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"observation has a non-finite value: {self}")
        if self.range_m < 0.0:
            raise ValueError(f"range_m must be >= 0, got {self.range_m}")
        if self.var_range_m2 <= 0.0 or self.var_bearing_rad2 <= 0.0:
            raise ValueError(f"variances must be > 0: {self}")
        if self.observer_id == self.target_id:
            raise ValueError(f"a unit cannot observe itself: {self}")


@dataclass(frozen=True, slots=True)
class Pose2:
    """A planar pose: position in metres, heading phi in radians (CCW from +x)."""

    x_m: float
    y_m: float
    phi_rad: float

    def as_array(self) -> np.ndarray:
        return np.array([self.x_m, self.y_m, self.phi_rad], dtype=float)


@dataclass(frozen=True, slots=True)
class PoseEstimate:
    """A unit's pose estimate with its 3x3 covariance over (x_m, y_m, phi_rad)."""

    unit_id: int
    t_us: int
    pose: Pose2
    cov: np.ndarray = field(repr=False)
    vel_mps: tuple[float, float] = (0.0, 0.0)
    reset_counter: int = 0
    valid: bool = True


def unix_us() -> int:
    """Stamps that cross processes are Unix-epoch microseconds (CONTRACTS.md, time base)."""
    return time.time_ns() // 1000

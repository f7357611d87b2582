"""The interfaces the unit runtime talks to. Real drivers and the simulator both implement them.

Times are microseconds on the clock passed to the runtime (Unix-epoch ``colloc.base.types.unix_us``
on hardware, since stamps cross processes and robots; simulated time in the simulator).
Everything here may raise the CollocError subclasses of ``colloc.base.errors``; the unit catches
them, counts them and carries on.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True, slots=True)
class RangeReading:
    range_m: float  # to the surface the beam hit
    t_capture_us: int


@dataclass(frozen=True, slots=True)
class Frame:
    image_bgr: np.ndarray  # HxWx3 uint8
    t_capture_us: int
    index: int  # frame counter from the source (gaps = dropped frames)


@runtime_checkable
class Rangefinder(Protocol):
    def read(self) -> RangeReading:
        """One distance measurement; raises MeasurementError, BusError or DeviceTimeout."""

    def close(self) -> None:
        """Release the bus (idempotent)."""


@runtime_checkable
class PanServo(Protocol):
    """The servo that turns camera + rangefinder about the unit's vertical axis.

    Angles are radians, CCW, zero = the unit's forward (heading) direction, wrapped (-pi, pi].
    """

    def set_goal_angle(self, angle_rad: float) -> None: ...

    def present_angle(self) -> tuple[float, int]:
        """(angle_rad, t_us) read from the encoder."""

    def is_moving(self) -> bool: ...

    def close(self) -> None:
        """Torque off where the servo has torque, release the port (idempotent)."""


@runtime_checkable
class FrameSource(Protocol):
    def read(self) -> Frame:
        """Next frame; raises CameraError when the source is gone."""

    def close(self) -> None: ...

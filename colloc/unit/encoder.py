"""The servo encoder as a bearing source: the camera's pinhole model (pixel -> angle off the
optical axis), the encoder readings interpolated to a frame's capture time, and the dither
that keeps repeated observations independent."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

from colloc.base.types import wrap_angle
from colloc.unit.aim import ServoPort
from colloc.unit.params import EncoderParams


def pinhole(intrinsics) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels from a tuple, or an object with fx.. or fx_px.. fields."""
    if isinstance(intrinsics, Sequence):
        fx, fy, cx, cy = (float(v) for v in intrinsics)
    else:
        get = (lambda n: getattr(intrinsics, n)) if hasattr(intrinsics, "fx") else \
            (lambda n: getattr(intrinsics, n + "_px"))
        fx, fy, cx, cy = (float(get(n)) for n in ("fx", "fy", "cx", "cy"))
    if not (fx > 0 and fy > 0 and math.isfinite(cx) and math.isfinite(cy)):
        raise ValueError(f"bad intrinsics fx={fx} fy={fy} cx={cx} cy={cy}")
    return fx, fy, cx, cy


class Encoder:
    """Encoder readings (t_us, angle_rad) kept for interpolation; the bearing of a detection
    is the angle at the frame's capture time plus the pixel's angle off the axis."""

    def __init__(self, params: EncoderParams, port: ServoPort, *, fx_px: float, cx_px: float):
        self.params = params
        self.port = port
        self.fx_px, self.cx_px = fx_px, cx_px
        self.history: deque[tuple[int, float]] = deque(maxlen=params.history)
        self._dither_sign = 1.0

    def offset_rad(self, u_px: float) -> float:
        """Angle of image column ``u_px`` off the optical axis: right of centre = clockwise =
        negative."""
        return math.atan2(self.cx_px - u_px, self.fx_px)

    def angle_at(self, t_us: int) -> tuple[float | None, bool]:
        """(encoder angle at ``t_us`` interpolated in the readings, fresh): fresh when read for
        this frame; a stale angle only aims the servo, it never stamps a bearing."""
        ok, reading = self.port.call("present_angle")
        if ok:
            self.history.append((int(reading[1]), float(reading[0])))
        if not self.history:
            return None, False
        return self.interpolate(t_us), ok

    def interpolate(self, t_us: int) -> float:
        history = self.history
        before = [h for h in history if h[0] <= t_us]
        after = [h for h in history if h[0] >= t_us]
        if not before or not after:
            return history[-1][1]  # outside the readings: the freshest one
        (t0, a0), (t1, a1) = before[-1], after[0]
        if t1 == t0:
            return a1
        return wrap_angle(a0 + wrap_angle(a1 - a0) * (t_us - t0) / (t1 - t0))

    def dither(self, angle_rad: float) -> None:
        """Nudge the shaft about an encoder count before the next measurement: the encoder's
        steps and the silhouette's pixel grid then fall differently, so repeated observations
        of a still target carry independent bearing errors, as fusion (which averages them)
        assumes. Unnudged, every one repeats the first one's error."""
        if self.params.dither_rad > 0:
            self._dither_sign = -self._dither_sign
            self.port.set_goal(angle_rad + self._dither_sign * self.params.dither_rad)

"""Range validation: lidar readings -> a centre-to-centre range (eq. 1-2), or the reason the
readings do not belong to the landmark aimed at."""

from __future__ import annotations

import math
from dataclasses import dataclass

from colloc.base.errors import BusError, DeviceTimeout, MeasurementError
from colloc.base.noise import NoiseTable
from colloc.drivers.interfaces import Rangefinder
from colloc.unit.params import RangeParams

_LIDAR_ERRORS = {BusError: "lidar_bus_errors", MeasurementError: "lidar_no_signal",
                 DeviceTimeout: "lidar_timeouts"}


@dataclass(frozen=True)
class Ranged:
    """A range for the detection aimed at, or ``why`` there is none: ``"no_return"`` (the lidar
    gave no reading off the landmark) or the check the range failed (a counter's name)."""

    NO_RETURN = "no_return"


    range_m: float = math.nan
    var_range_m2: float = math.nan
    why: str | None = None


class RangeValidator:
    """Reads the lidar, keeps the returns off the landmark, corrects for where the beam met the
    cylinder, and checks the range against the detection's size and image row."""

    def __init__(self, params: RangeParams, range_table: NoiseTable, counters: dict, *,
                 fx_px: float, fy_px: float, cy_px: float):
        self.params = params
        self.range_table = range_table
        self.counters = counters
        self.fx_px, self.fy_px, self.cy_px = fx_px, fy_px, cy_px

    def read(self, lidar: Rangefinder) -> list[float]:
        """``lidar_samples`` surface readings, failures counted and skipped."""
        surface = []
        for _ in range(self.params.lidar_samples):
            try:
                surface.append(lidar.read().range_m)
            except tuple(_LIDAR_ERRORS) as exc:
                key = next(v for k, v in _LIDAR_ERRORS.items() if isinstance(exc, k))
                self.counters[key] += 1
        return surface

    def landmark_returns(self, surface: list[float]) -> list[float]:
        """The readings off the landmark (NoiseTable.landmark_returns), counting the rest."""
        kept = self.range_table.landmark_returns(surface)
        if len(surface) >= 3:
            if kept:
                self.counters["lidar_outliers"] += len(surface) - len(kept)
            else:
                self.counters["mixed_returns"] += 1  # mostly background: no range this time
        return kept

    def centre_range_m(self, surface_m: float, aim_offset_rad: float) -> float:
        """Surface reading -> range to the landmark's axis. The beam meets the cylinder
        ``aim_offset`` off its axis (the unit measures within the centring tolerance), where the
        surface lies sqrt(r^2 - l^2) before the axis, not r."""
        r = self.params.landmark_radius_m
        lateral_m = (max(0.0, surface_m) + r) * math.sin(min(abs(aim_offset_rad), math.pi / 2))
        return max(0.0, surface_m) + math.sqrt(max(0.0, r * r - lateral_m * lateral_m))

    def consistency(self, range_m: float, v_px: float, width_px: float | None, *,
                    rivals_v: list[float]) -> str | None:
        """Why the range does not belong to this detection, or None. A landmark at range d
        looks 2 r fx / d wide, and its colour transition lies on row cy - fy * dz / d; a beam
        that hit the background, a false pair on a flag stripe or where two landmarks overlap,
        or just above/below another landmark, fails one or the other."""
        r, dz = self.params.landmark_radius_m, self.params.transition_dz_m
        if width_px is not None and math.isnan(width_px):
            return "unconfirmed"
        if width_px is not None and range_m > r > 0:
            expected = 2.0 * self.fx_px * r / math.sqrt(range_m**2 - r**2)
            if abs(width_px - expected) > max(3.0, 0.35 * expected):
                return "size_mismatch"
        if dz is None:
            return None
        v_pred = self.cy_px - self.fy_px * dz / range_m
        err = abs(v_px - v_pred)
        if err > max(3.0, self.fy_px * 0.05 / range_m):  # 5 cm at the landmark, at least 3 px
            return "range_mismatch"
        if any(abs(v - v_pred) <= err for v in rivals_v):
            return "ambiguous"
        return None

    def measure(self, lidar: Rangefinder, *, v_px: float | None = None,
                rivals_v: list[float] = (), width_px: float | None = None,
                aim_offset_rad: float = 0.0) -> Ranged:
        """One validated range of the landmark the beam points at; ``why`` is counted."""
        surface = self.read(lidar)
        if surface:
            surface = self.landmark_returns(surface)
        if not surface:
            self.counters["measure_failures"] += 1
            return Ranged(why=Ranged.NO_RETURN)
        # eq. 1-2: the mean of N readings, variance sigma(mean)^2 / N; the table's bias removed
        mean_m, var_m2 = self.range_table.mean_and_variance(surface)
        mean_m -= float(self.range_table.bias_at(mean_m))
        range_m = self.centre_range_m(mean_m, aim_offset_rad)
        why = None if v_px is None or range_m <= 0 else \
            self.consistency(range_m, v_px, width_px, rivals_v=list(rivals_v))
        if why is not None:
            self.counters[why] += 1
            self.counters["measure_failures"] += 1
            return Ranged(why=why)
        return Ranged(range_m, var_m2)

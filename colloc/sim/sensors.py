"""Simulated servo, lidar and camera behind the drivers' interfaces (colloc.drivers.interfaces).

All three read one shared ``SimClock``: stepped (the scenario runner advances it; nothing waits)
or real time (``colloc-unit --sim``: the camera paces itself at its frame rate). The lidar and
the camera sit on a ``SimMount``: the world, their unit, its servo, that clock. Faults from the
scenario (``[[fault]]``) are injected here: lidar bus errors and lost signals, lost servo replies,
a frozen camera; a unit that is absent is neither rendered nor hit by a beam (colloc.sim.world).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass

import numpy as np

from colloc.base.errors import BusError, CameraError, DeviceTimeout, MeasurementError
from colloc.base.noise import NoiseTable
from colloc.base.types import wrap_angle
from colloc.drivers.interfaces import Frame, RangeReading
from colloc.sim.scenario import FaultSpec, LidarSpec, ServoSpec

EPOCH_ENV = "COLLOC_SIM_EPOCH_US"


class SimClock:
    """Simulation time. ``stepped=True``: time moves only by ``advance``/``sleep``;
    otherwise it is wall time (``time.monotonic``) since construction, plus ``start_s``.

    Real time with a shared ``epoch_us`` (argument, or the COLLOC_SIM_EPOCH_US environment
    variable): world time is Unix time since the epoch, so several processes simulate one world,
    and stamps (``now_us``) are Unix-epoch microseconds like the hardware's (CONTRACTS.md).
    """

    def __init__(self, stepped: bool = True, start_s: float = 0.0, epoch_us: int | None = None):
        self.stepped = stepped
        self._t = float(start_s)
        self._origin = time.monotonic() - float(start_s)
        if epoch_us is None and not stepped and os.environ.get(EPOCH_ENV):
            epoch_us = int(os.environ[EPOCH_ENV])
        self.epoch_us = None if stepped else epoch_us

    def now_s(self) -> float:
        if self.stepped:
            return self._t
        if self.epoch_us is not None:
            return (time.time_ns() // 1000 - self.epoch_us) / 1e6
        return time.monotonic() - self._origin

    def now_us(self) -> int:
        if self.epoch_us is not None:
            return time.time_ns() // 1000
        return int(round(self.now_s() * 1e6))

    def __call__(self) -> int:  # a clock callable in microseconds, like the hardware's
        return self.now_us()

    def advance(self, dt_s: float) -> None:
        if dt_s < 0:
            raise ValueError(f"cannot step the clock backwards ({dt_s} s)")
        if not self.stepped:
            raise RuntimeError("advance() on a real-time clock")
        self._t += dt_s

    def sleep(self, dt_s: float) -> None:
        if self.stepped:
            self.advance(max(0.0, dt_s))
        else:
            time.sleep(max(0.0, dt_s))


def _active(faults, kind, t_s):
    """Fault rate of ``kind`` at ``t_s`` (a window [a, b) with b > a limits when it applies)."""
    rate = 0.0
    for f in faults:
        a, b = f.t_s
        if f.kind == kind and (b <= a or a <= t_s < b):
            rate = max(rate, f.rate if f.rate > 0 else 1.0)
    return rate


class SimServo:
    """A pan servo in position mode: constant-speed moves, encoder quantised to
    ``counts_per_rev``, range [-pi, pi] (no wrap through the back: position mode has none)."""

    def __init__(self, clock: SimClock, spec: ServoSpec | None = None, *, initial_rad: float = 0.0,
                 faults: tuple[FaultSpec, ...] = (), rng: np.random.Generator | None = None):
        self.clock, self.spec = clock, spec if spec is not None else ServoSpec()
        self._t0, self._a0, self._goal = clock.now_s(), float(initial_rad), float(initial_rad)
        self.faults = faults
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.counters = {"timeouts": 0}
        self.step_rad = 2 * math.pi / self.spec.counts_per_rev

    def _lost_reply(self):
        rate = _active(self.faults, "servo_timeout", self.clock.now_s())
        if rate and self.rng.random() < rate:
            self.counters["timeouts"] += 1
            raise DeviceTimeout("simulated servo: status packet lost")

    def true_angle(self, t_s: float | None = None) -> float:
        """The shaft angle (rad, unquantised) at ``t_s`` (default now)."""
        t = self.clock.now_s() if t_s is None else t_s
        travel = self.spec.max_speed_rad_s * max(0.0, t - self._t0)
        delta = self._goal - self._a0
        return self._goal if abs(delta) <= travel else self._a0 + math.copysign(travel, delta)

    def close(self) -> None:
        """Nothing to release: the simulated shaft simply stops being driven."""

    def set_goal_angle(self, angle_rad: float) -> None:
        if not math.isfinite(angle_rad):
            raise ValueError(f"goal angle must be finite, got {angle_rad}")
        self._lost_reply()
        now = self.clock.now_s()
        self._a0, self._t0 = self.true_angle(now), now
        # Goal Position is an integer count, as on the XL430; the position loop stops a little
        # off it (settle_sigma_counts), and the encoder reads the shaft where it stopped
        goal = round(float(np.clip(wrap_angle(angle_rad), -math.pi, math.pi)) / self.step_rad)
        settle = self.spec.settle_sigma_counts * float(self.rng.standard_normal()) \
            if self.spec.settle_sigma_counts > 0 else 0.0
        self._goal = (goal + settle) * self.step_rad

    def present_angle(self) -> tuple[float, int]:
        self._lost_reply()
        counts = round(self.true_angle() / self.step_rad)
        return wrap_angle(counts * self.step_rad), self.clock.now_us()

    def is_moving(self) -> bool:
        self._lost_reply()
        return abs(self.true_angle() - self._goal) > 1e-12


@dataclass(frozen=True)
class SimMount:
    """Where a simulated lidar or camera sits: on unit ``unit_id`` of ``world``
    (colloc.sim.world.World), turned by ``servo``, stamping with ``clock``."""

    world: object
    unit_id: int
    servo: SimServo
    clock: SimClock


class SimLidar:
    """A LIDAR-Lite along the pan servo's current angle.

    The beam's footprint is ``divergence_rad * d`` wide; the landmark returns a usable echo over
    ``full_return_width_m``. While the footprint fits, every reading is the surface distance with
    the device's noise (``table``: paper Fig. 5), this unit's constant ``bias_m`` and the
    register's 1 cm steps; the beam points ``boresight_rad`` off the camera's axis. Wider, a
    share of the readings (the share of the footprint off the landmark) come from whatever lies
    behind: the next landmark or the wall. Nothing in reach but walls: the wall distance;
    nothing within ``max_range_m``: MeasurementError.
    """

    def __init__(self, mount: SimMount, table: NoiseTable, spec: LidarSpec | None = None, *,
                 rng: np.random.Generator | None = None, faults: tuple[FaultSpec, ...] = (),
                 bias_m: float = 0.0, boresight_rad: float = 0.0):
        if table.kind != "range":
            raise ValueError(f"SimLidar needs a range noise table, got {table.kind!r}")
        self.mount = mount
        self.world, self.unit_id, self.servo, self.clock = (mount.world, mount.unit_id,
                                                            mount.servo, mount.clock)
        self.table, self.faults = table, faults
        self.spec = spec if spec is not None else LidarSpec()
        self.rng = rng if rng is not None else np.random.default_rng(self.unit_id)
        self.bias_m, self.boresight_rad = float(bias_m), float(boresight_rad)
        self.counters = {"bus_errors": 0, "no_signal": 0, "background": 0}

    def noisy(self, distance_m: float) -> float:
        """One reading of a surface at ``distance_m`` filling the beam (a flat panel): the
        device's noise and bias at that distance, this unit's own bias, whole centimetres."""
        d = distance_m + float(self.table.bias_at(distance_m)) + self.bias_m
        d += float(self.table.sigma_at(distance_m)) * self.rng.standard_normal()
        res = self.spec.resolution_m
        if res > 0:
            d = round(d / res) * res
        return max(0.0, d)


    def on_target_share(self, hit, beam_w_m: float) -> float:
        """Share of the footprint [lateral +- beam/2] on the echoing strip of the landmark."""
        half_r, half_b = self.spec.full_return_width_m / 2, beam_w_m / 2
        lo, hi = max(-half_r, hit.lateral_m - half_b), min(half_r, hit.lateral_m + half_b)
        return max(0.0, hi - lo) / beam_w_m

    def read(self) -> RangeReading:
        t = self.clock.now_s()
        t_us = self.clock.now_us()
        rate = _active(self.faults, "lidar_bus_error", t)
        if rate and self.rng.random() < rate:
            self.counters["bus_errors"] += 1
            raise BusError("simulated I2C: remote I/O error")
        rate = _active(self.faults, "lidar_no_signal", t)
        if rate and self.rng.random() < rate:
            self.counters["no_signal"] += 1
            raise MeasurementError("simulated lidar: no valid signal")
        me = self.world.pose(self.unit_id, t)
        angle = me.phi_rad + self.servo.true_angle(t) + self.boresight_rad
        u = self.rng.random()
        for hit in self.world.beam_hits(self.unit_id, angle, t, reach_m=1.0):
            beam_w = max(1e-6, self.spec.divergence_rad * hit.centre_m)
            share = self.on_target_share(hit, beam_w)
            if u < share:
                return RangeReading(self.noisy(hit.surface_m), t_us)
            u = (u - share) / max(1e-12, 1.0 - share)  # the rest of the beam goes on behind
        wall = self.world.wall_distance(me.x_m, me.y_m, angle)
        if wall > self.spec.max_range_m:
            self.counters["no_signal"] += 1
            raise MeasurementError("simulated lidar: no return within range")
        self.counters["background"] += 1
        return RangeReading(self.noisy(wall), t_us)

    def close(self) -> None:
        pass


class SimCamera:
    """Frames of the unit's view at the clock's time and the servo's true angle.

    In real-time mode ``read`` waits for the next frame period, as a camera does; in stepped
    mode it renders the present instant. ``camera_freeze`` faults repeat the last image (with
    a fresh index and time stamp, as a stuck sensor pipeline does).
    """

    def __init__(self, mount: SimMount, renderer, *, fps: float = 30.0,
                 rng: np.random.Generator | None = None, faults: tuple[FaultSpec, ...] = ()):
        self.mount = mount
        self.world, self.unit_id, self.servo, self.clock = (mount.world, mount.unit_id,
                                                            mount.servo, mount.clock)
        self.renderer, self.fps, self.faults = renderer, fps, faults
        self.rng = rng if rng is not None else np.random.default_rng(self.unit_id)
        self.intrinsics = renderer.k
        self.index = 0
        self._last = None
        self._closed = False
        self._next_s = self.clock.now_s()
        self.counters = {"frozen": 0}

    def read(self) -> Frame:
        if self._closed:
            raise CameraError("simulated camera is closed")
        if not self.clock.stepped:
            wait = self._next_s - self.clock.now_s()
            if wait > 0:
                time.sleep(wait)
            self._next_s = max(self._next_s, self.clock.now_s()) + 1.0 / self.fps
        t = self.clock.now_s()
        if self._last is not None and _active(self.faults, "camera_freeze", t):
            self.counters["frozen"] += 1
            image = self._last
        else:
            image = self.renderer.render(self.world, self.unit_id, self.servo.true_angle(t), t_s=t,
                                         rng=self.rng)
            self._last = image
        self.index += 1
        return Frame(image, self.clock.now_us(), self.index)

    def close(self) -> None:
        self._closed = True

"""A fast measurement step for the simulator: the unit's aim-and-measure cycle with detection
taken from the world's truth instead of camera + tracker.

It drives the same simulated servo and lidar as the full unit loop (speed limit, beam
divergence and background leak, the lidar's bias and steps, injected faults) and averages the
same way (N lidar readings, one frame's bearing, the range table's bias removed). It stands in
for camera + tracker + encoder with what the unit pipeline's characterisation measured: the
bearing is ``true bearing + the unit's constant offset + N(0, sigma_theta(range))``. Used where
thousands of measurements are needed (paper-stationary's 90 positions x trials, the swarm);
``colloc sim --measure unit`` runs colloc.unit.runtime.UnitController on rendered frames instead.
"""

from __future__ import annotations

import numpy as np

from colloc.base.errors import BusError, DeviceTimeout, MeasurementError
from colloc.base.types import Observation, wrap_angle
from colloc.sim.rig import SimRig
from colloc.sim.world import World


class OracleUnit:
    """One unit cycling over its targets: aim (servo), then ``samples`` lidar readings and
    bearing samples, emitted as one Observation (eq. 1-2 mean and variance)."""

    def __init__(self, world: World, rig: SimRig, targets, *, clock, samples: int = 10,
                 max_range_m: float = 12.0, aim_tol_rad: float = 0.004,
                 rng: np.random.Generator | None = None):
        self.world, self.rig, self.clock = world, rig, clock
        self.unit_id = rig.unit_id
        self.targets = [t for t in targets if t != rig.unit_id]
        self.samples, self.max_range_m, self.aim_tol = int(samples), max_range_m, aim_tol_rad
        self.rng = rng if rng is not None else np.random.default_rng(rig.unit_id)
        self.radius = world.scenario.landmark.radius_m
        self._k = 0
        self._last_brg: dict[int, tuple[float, float]] = {}
        self.counters = {"observations": 0, "occluded": 0, "out_of_range": 0, "absent": 0,
                         "lidar_errors": 0, "servo_timeouts": 0, "lidar_outliers": 0,
                         "mixed_returns": 0, "unmeasured": 0}

    @property
    def target(self) -> int:
        return self.targets[self._k % len(self.targets)]

    def _next(self):
        self._k += 1

    def visible(self, target_id: int, t_s: float) -> bool | str:
        """True, or the reason it cannot be measured now."""
        if not self.world.present(target_id, t_s):
            return "absent"
        rng_m, brg = self.world.truth(self.unit_id, target_id, t_s)
        if rng_m > self.max_range_m:
            return "out_of_range"
        me = self.world.pose(self.unit_id, t_s)
        hits = self.world.beam_hits(self.unit_id, me.phi_rad + brg, t_s, reach_m=0.0)
        if hits and hits[0].unit_id != target_id:
            return "occluded"
        return True

    def step(self) -> list[Observation]:
        """One frame period of work; returns the observation completed in it, if any."""
        if not self.targets:
            return []
        t = self.clock.now_s()
        for _ in range(len(self.targets)):  # skip targets that cannot be measured now
            why = self.visible(self.target, t)
            if why is True:
                break
            self.counters[why] += 1
            self._next()
        else:
            return []
        _, brg = self.world.truth(self.unit_id, self.target, t)
        brg += self.rig.bearing_offset_rad  # where the unit's camera centres it
        last = self._last_brg.get(self.target)
        self._last_brg[self.target] = (t, brg)
        frame_s = 1.0 / self.world.scenario.camera.fps
        if last is not None and not 0 < t - last[0] < 2.5 * frame_s:
            last = None  # seen too long ago to tell its motion
        # Measure once the shaft is within an encoder count of the target; for a target that
        # moves across the unit's frame, aim where it will be at the next frame (a tracking
        # servo leads its target), so the beam stays on it.
        step = self.rig.servo.step_rad
        rate = (wrap_angle(brg - last[1]) * frame_s / (t - last[0])) if last is not None else 0.0
        moving = abs(rate) >= 0.5 * step and abs(rate) < self.aim_tol
        try:
            err = abs(wrap_angle(self.rig.servo.true_angle() - brg))
            if err > 0.5 * step or moving:
                self.rig.servo.set_goal_angle(brg + (rate if moving else 0.0))
            if err > 1.05 * step or (not moving and self.rig.servo.is_moving()):
                return []
            # the unit stamps its bearing with the encoder: a lost reply costs the measurement
            self.rig.servo.present_angle()
        except DeviceTimeout:
            self.counters["servo_timeouts"] += 1
            return []
        obs = self.measure(self.target)
        self._next()
        return [] if obs is None else [obs]

    def bearing_samples(self, target_id: int, n: int) -> np.ndarray:
        """``n`` single-frame bearings (rad) as the unit pipeline measures them: the target's
        true bearing, this unit's constant offset (its believed principal point) and the noise
        its characterisation found, N(0, sigma_theta(range)) from the unit's bearing table
        (encoder steps, settling and the silhouette's pixels together)."""
        t = self.clock.now_s()
        rng_m, brg = self.world.truth(self.unit_id, target_id, t)
        sb = float(self.rig.bearing_table.sigma_at(rng_m))
        return brg + self.rig.bearing_offset_rad + sb * self.rng.standard_normal(n)

    def measure(self, target_id: int) -> Observation | None:
        """Sample lidar and bearing now, as the unit does: ``samples`` lidar readings averaged
        with the table's bias removed (eq. 1-2), one frame's bearing."""
        ranges = []
        for _ in range(self.samples):
            try:
                ranges.append(self.rig.lidar.read().range_m)
            except (BusError, MeasurementError, DeviceTimeout):
                self.counters["lidar_errors"] += 1
        if ranges:
            kept = self.rig.range_table.landmark_returns(ranges)
            if kept:
                self.counters["lidar_outliers"] += len(ranges) - len(kept)
            else:
                self.counters["mixed_returns"] += 1
            ranges = kept
        if not ranges:
            self.counters["unmeasured"] += 1
            return None
        mean_m, var_m2 = self.rig.range_table.mean_and_variance(ranges)
        mean_m -= float(self.rig.range_table.bias_at(mean_m))
        range_m = max(0.0, mean_m) + self.radius
        bearing = float(self.bearing_samples(target_id, 1)[0])
        sb = float(self.rig.bearing_table.sigma_at(range_m))
        self.counters["observations"] += 1
        return Observation(
            observer_id=self.unit_id, target_id=target_id, t_capture_us=self.clock.now_us(),
            range_m=range_m, bearing_rad=wrap_angle(bearing),
            var_range_m2=var_m2, var_bearing_rad2=sb * sb)

"""The unit's loop: search, track, aim and measure (paper section IV.B).

One ``UnitController.step()`` handles one camera frame: the tracker (one batched Tracker over
every peer's colour pair) finds the landmarks; the scheduler's current target is tracked by
turning the servo so it is centred; once centred within tolerance the lidar measures it, and an
``Observation`` goes out stamped at the frame's capture time, bearing = encoder angle at capture
+ pixel offset through the intrinsics, range = lidar surface reading + landmark radius, variances
from the characterisation tables. While the target is not in view the servo sweeps its range.
Every fault (camera, servo, lidar, a vanished target) is caught, counted and recovered from.
``colloc.unit.runtime`` builds it on real or simulated devices and runs it (``colloc-unit``).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from colloc.base.errors import (
    BusError,
    CameraError,
    DeviceTimeout,
    MeasurementError,
    PacketError,
    ServoError,
)
from colloc.base.noise import PAPER_BEARING, PAPER_RANGE, NoiseTable
from colloc.base.types import Observation, unix_us, wrap_angle
from colloc.drivers.camera import EndOfStream, FrameMonitor
from colloc.drivers.interfaces import FrameSource, PanServo, Rangefinder
from colloc.unit.params import DEFAULT_CONTROL as _CTL

SERVO_LIMIT_RAD = math.pi  # position mode: one revolution, no wrap through the back
SWEEP_LIMIT_RAD = math.pi - 0.01  # sweep ends, inside the limit (-pi wraps to +pi)
_SERVO_ERRORS = (DeviceTimeout, ServoError, PacketError, BusError)
# A bearing is given up on for the rest of a visit once its ranges failed the size/row checks
# this often: one failure is also what the true landmark gives now and then far away (its
# transition row is a few pixels there, the tolerance 3 px), and ignoring it sent the unit
# sweeping for seconds with the landmark in the middle of its view.
REJECTIONS_TO_IGNORE = 3
_TRACK_STATE = {"idle": 0, "search": 1, "track": 2, "lost": 3, "fault": 4}
_LIDAR_ERRORS = {BusError: "lidar_bus_errors", MeasurementError: "lidar_no_signal",
                 DeviceTimeout: "lidar_timeouts"}


def _pinhole(intrinsics) -> tuple[float, float, float, float]:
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


def _run(on: np.ndarray, c: int) -> tuple[int, int]:
    """[start, stop) of the run of True around index ``c`` of ``on`` (pixel i spans
    [i, i+1), so the run's centre is (start + stop) / 2 and its width stop - start)."""
    back, ahead = on[c::-1], on[c:]
    n_left = int(np.argmin(back)) if not back.all() else back.size  # run length leftwards
    n_right = int(np.argmin(ahead)) if not ahead.all() else ahead.size
    return c - n_left + 1, c + n_right


@dataclass
class TargetState:
    """What the unit knows about one peer; ``status`` marks what could not be measured."""

    target_id: int
    pair: tuple[str, str]
    status: str = "unseen"  # unseen | seen | measured | lost
    last_seen_us: int | None = None
    last_bearing_rad: float | None = None  # unit frame, where it was last seen
    last_measured_us: int | None = None
    last_range_m: float | None = None
    measured_bearing_rad: float | None = None
    observations: int = 0
    failed_visits: int = 0
    retry_after_us: int = 0
    # sweep ends reached while searching for it since it was last seen (kept across visits,
    # so a search interrupted to measure another target resumes instead of starting over)
    swept_ends: dict = field(default_factory=lambda: {1.0: False, -1.0: False})


class UnitController:
    """One unit's measurement loop over injected devices (real drivers or the simulator's).

    Parameters
    ----------
    unit_id : int
        This unit's id (the observer of every observation).
    tracker : object
        ``step(image_bgr) -> list[Detection]``, one detection per entry of ``targets`` in order
        (``detected``, ``u``, ``v`` pixels); ``colloc.tracker.Tracker`` built with those pairs.
    servo, lidar, camera : PanServo, Rangefinder, FrameSource
    targets : mapping of int to (str, str)
        Peer unit id -> (top, bottom) colour pair, in the tracker's pair order.
    intrinsics : (fx, fy, cx, cy) or object
        Camera intrinsics in pixels.
    range_table, bearing_table : NoiseTable
        Characterisation tables (paper Figs. 5-6): sigma at distance, in m and rad.
    clock : callable -> int
        Microseconds on the clock the devices stamp with.
    uncertainty : callable(target_id) -> float or None, optional
        How uncertain the fused estimate of a target is (e.g. covariance trace, m^2); the
        scheduler visits uncertain targets sooner.
    transition_dz_m : float, optional
        Height of the landmarks' colour transition above the camera's optical centre (m).
        With it a range is kept only if the detection lies on the row a landmark at that range
        would (``_consistency``); without it, targets sharing an image column are not measured.
    max_bearing_jump_rad, max_bearing_rate_rad_s : float
        A detection farther than jump + rate x (time since) from the target's last measured
        bearing is taken as false (targets move, the robot turns), unless the target has been
        out of sight for ``reacquire_after_s``.
    dither_rad : float
        After each observation the servo steps this far, alternately one way and back (about
        an encoder count; 0 turns it off), so repeated observations are independent draws.
    """

    def __init__(self, unit_id: int, tracker, servo: PanServo, lidar: Rangefinder,
                 camera: FrameSource, *, targets: Mapping[int, tuple[str, str]], intrinsics,
                 range_table: NoiseTable = PAPER_RANGE[1],
                 bearing_table: NoiseTable = PAPER_BEARING[1],
                 clock: Callable[[], int] = unix_us, landmark_radius_m: float = 0.053,
                 centre_tolerance_rad: float = _CTL.centre_tolerance_rad,
                 sweep_step_rad: float = _CTL.sweep_step_rad,
                 settle_frames: int = _CTL.settle_frames,
                 first_look_frames: int = _CTL.first_look_frames,
                 measurements_per_visit: int = _CTL.measurements_per_visit,
                 max_attempts_per_visit: int = _CTL.max_attempts_per_visit,
                 visit_timeout_s: float = _CTL.visit_timeout_s,
                 retry_lost_after_s: float = _CTL.retry_lost_after_s,
                 memory_s: float = _CTL.memory_s, frozen_limit: int = _CTL.frozen_limit,
                 lidar_samples: int = 1, uncertainty: Callable[[int], float | None] | None = None,
                 uncertainty_weight: float = 10.0,
                 max_bearing_jump_rad: float = _CTL.max_bearing_jump_rad,
                 max_bearing_rate_rad_s: float = _CTL.max_bearing_rate_rad_s,
                 opportunity_s: float = 2.0,
                 transition_dz_m: float | None = None,
                 camera_factory: Callable[[], FrameSource] | None = None,
                 reopen_interval_s: float = 1.0, dither_rad: float = 2 * math.pi / 4096,
                 reacquire_after_s: float = 0.5):
        if not targets:
            raise ValueError("a unit needs at least one target")
        if unit_id in targets:
            raise ValueError(f"unit {unit_id} cannot target itself")
        if range_table.kind != "range" or bearing_table.kind != "bearing":
            raise ValueError("need a range table and a bearing table")
        if landmark_radius_m < 0 or centre_tolerance_rad <= 0 or lidar_samples < 1:
            raise ValueError("landmark_radius_m >= 0, centre_tolerance_rad > 0, "
                             "lidar_samples >= 1 required")
        self.unit_id = unit_id
        self.tracker, self.servo, self.lidar, self.camera = tracker, servo, lidar, camera
        self.order = list(targets)
        self.targets = {tid: TargetState(tid, tuple(pair)) for tid, pair in targets.items()}
        self.fx, self.fy, self.cx, self.cy = _pinhole(intrinsics)
        self.range_table, self.bearing_table = range_table, bearing_table
        self.clock = clock
        self.landmark_radius_m = landmark_radius_m
        self.centre_tolerance_rad = centre_tolerance_rad
        self.sweep_step_rad = sweep_step_rad
        self.settle_frames = settle_frames
        self.first_look_frames = first_look_frames
        self.measurements_per_visit = measurements_per_visit
        self.max_attempts_per_visit = max_attempts_per_visit
        self.visit_timeout_us = int(visit_timeout_s * 1e6)
        self.retry_lost_us = int(retry_lost_after_s * 1e6)
        self.memory_us = int(memory_s * 1e6)
        self.frozen_limit = frozen_limit
        self.lidar_samples = lidar_samples
        self.uncertainty = uncertainty
        self.uncertainty_weight = uncertainty_weight
        self.max_bearing_jump_rad = max_bearing_jump_rad
        self.max_bearing_rate_rad_s = max_bearing_rate_rad_s
        self.opportunity_us = int(opportunity_s * 1e6)
        self.dither_rad = dither_rad
        self.reacquire_us = int(reacquire_after_s * 1e6)
        self._dither_sign = 1.0
        self.transition_dz_m = transition_dz_m
        # () -> (t_us, v_mps, omega_radps) or None (none fresh): the robot's own wheel odometry
        # where it is wired (the simulator's; on hardware the robot base's, not colloc's sensors)
        self.wheel_odometry: Callable[[], tuple[int, float, float] | None] | None = None
        self.odometry_in = None  # on hardware: the MAVLink input behind it (counters, close)
        self.camera_factory = camera_factory
        self.reopen_interval_us = int(reopen_interval_s * 1e6)
        self._next_reopen_us = 0
        self.monitor = FrameMonitor()
        self.counters: dict[str, int] = dict.fromkeys((
            "frames", "frozen_frames", "camera_frozen", "camera_errors", "camera_reopened",
            "servo_timeouts", "servo_errors", "lidar_bus_errors", "lidar_no_signal",
            "lidar_timeouts", "measure_failures", "false_detections", "ambiguous",
            "range_mismatch", "size_mismatch", "unconfirmed", "lidar_outliers", "mixed_returns",
            "switches", "visits", "visits_failed", "targets_lost", "observations"), 0)
        self.latencies_us: deque[int] = deque(maxlen=100_000)
        self.events: deque[tuple[int, int, str]] = deque(maxlen=1000)  # (t_us, target, why)
        self.current: int | None = None
        self.mode = "idle"  # idle | search | track | lost | fault (COLLOC_TRACK_STATE)
        self._last_visited: int | None = None
        self._angle_history: deque[tuple[int, float]] = deque(maxlen=16)
        self._goal_rad: float | None = None
        self._frozen_episode = False
        self._widths: dict[int, float | None] = {}  # silhouette widths of this frame
        self._reset_visit(0)

    # -- devices, fault-tolerant ------------------------------------------------------------

    def _servo_call(self, fn, *args):
        try:
            return True, fn(*args)
        except DeviceTimeout:
            self.counters["servo_timeouts"] += 1
        except _SERVO_ERRORS:
            self.counters["servo_errors"] += 1
        return False, None

    def _set_goal(self, angle_rad: float) -> None:
        goal = max(-SERVO_LIMIT_RAD, min(SERVO_LIMIT_RAD, wrap_angle(angle_rad)))
        ok, _ = self._servo_call(self.servo.set_goal_angle, goal)
        if ok:
            self._goal_rad = goal

    def _angle_at(self, t_us: int) -> tuple[float | None, bool]:
        """(encoder angle at ``t_us`` interpolated in the readings, fresh): fresh when read for
        this frame; a stale angle only aims the servo, it never stamps a bearing."""
        ok, reading = self._servo_call(self.servo.present_angle)
        if ok:
            self._angle_history.append((int(reading[1]), float(reading[0])))
        history = self._angle_history
        if not history:
            return None, False
        return self._interpolate(t_us), ok

    def _interpolate(self, t_us: int) -> float:
        history = self._angle_history
        before = [h for h in history if h[0] <= t_us]
        after = [h for h in history if h[0] >= t_us]
        if not before or not after:
            return history[-1][1]  # outside the readings: the freshest one
        (t0, a0), (t1, a1) = before[-1], after[0]
        if t1 == t0:
            return a1
        return wrap_angle(a0 + wrap_angle(a1 - a0) * (t_us - t0) / (t1 - t0))

    def _read_frame(self):
        try:
            return self.camera.read()
        except EndOfStream:
            raise
        except CameraError as exc:
            self.counters["camera_errors"] += 1
            now = self.clock()
            self.events.append((now, -1, f"camera: {exc}"))
            if self.camera_factory is not None and now >= self._next_reopen_us:
                self._next_reopen_us = now + self.reopen_interval_us  # don't hammer the driver
                try:
                    self.camera.close()
                except CameraError:
                    pass
                try:
                    self.camera = self.camera_factory()
                    self.counters["camera_reopened"] += 1
                except CameraError:
                    self.counters["camera_errors"] += 1
            elif self.camera_factory is not None:
                time.sleep(0.01)  # a dead camera must not spin the loop
            return None

    # -- scheduling -------------------------------------------------------------------------

    def _reset_visit(self, now_us: int) -> None:
        self._visit_start_us = now_us
        self._visit_measured = 0
        self._visit_attempts = 0
        self._used_memory = False
        self._sweep_dir = 1.0
        self._settled = 0
        self._rejected_rad: list[float] = []  # bearings where the target proved false
        self._swept = False  # the sweep has left the visit's first view

    def _score(self, state: TargetState, now_us: int) -> float:
        if state.last_measured_us is None:
            staleness = 1e9  # never measured: first
        else:
            staleness = (now_us - state.last_measured_us) / 1e6
        if self.uncertainty is not None:
            u = self.uncertainty(state.target_id)
            if u is not None and math.isfinite(u):
                staleness *= 1.0 + self.uncertainty_weight * max(0.0, u)
        if state.last_seen_us is not None and now_us - state.last_seen_us < self.memory_us:
            staleness *= 2.0  # in view or nearly: cheap to measure
        return staleness

    def _choose(self, now_us: int) -> int:
        ready = [s for s in self.targets.values() if s.retry_after_us <= now_us]
        if not ready:
            return min(self.targets.values(), key=lambda s: s.retry_after_us).target_id
        if len(ready) > 1:  # cycle: never the same target twice in a row when others wait
            ready = [s for s in ready if s.target_id != self._last_visited] or ready
        best = max(ready, key=lambda s: (self._score(s, now_us), -self.order.index(s.target_id)))
        return best.target_id

    def _end_visit(self, now_us: int, success: bool, why: str = "") -> None:
        state = self.targets[self.current]
        self.counters["visits"] += 1
        if not success:
            self.counters["visits_failed"] += 1
            state.failed_visits += 1
            state.retry_after_us = now_us + self.retry_lost_us
            if why == "not found":
                self.counters["targets_lost"] += 1
                state.status = "lost"
                state.swept_ends = {1.0: False, -1.0: False}
            self.events.append((now_us, state.target_id, why))
        self._last_visited = self.current
        self.current = None
        self._reset_visit(now_us)

    # -- measuring --------------------------------------------------------------------------

    def _consistency(self, range_m: float, v_px: float, width_px: float | None,
                     rivals_v: list[float]) -> str | None:
        """Why the range does not belong to this detection, or None. A landmark at range d
        looks 2 r fx / d wide, and its colour transition lies on row cy - fy * dz / d; a beam
        that hit the background, a false pair on a flag stripe or where two landmarks overlap,
        or just above/below another landmark, fails one or the other."""
        if width_px is not None and math.isnan(width_px):
            return "unconfirmed"
        if width_px is not None and range_m > self.landmark_radius_m > 0:
            expected = 2.0 * self.fx * self.landmark_radius_m / math.sqrt(
                range_m**2 - self.landmark_radius_m**2)
            if abs(width_px - expected) > max(3.0, 0.35 * expected):
                return "size_mismatch"
        if self.transition_dz_m is None:
            return None
        v_pred = self.cy - self.fy * self.transition_dz_m / range_m
        err = abs(v_px - v_pred)
        if err > max(3.0, self.fy * 0.05 / range_m):  # 5 cm at the landmark, at least 3 px
            return "range_mismatch"
        if any(abs(v - v_pred) <= err for v in rivals_v):
            return "ambiguous"
        return None

    def _landmark_returns(self, surface: list[float]) -> list[float]:
        """The readings off the landmark (NoiseTable.landmark_returns), counting the rest."""
        kept = self.range_table.landmark_returns(surface)
        if len(surface) >= 3:
            if kept:
                self.counters["lidar_outliers"] += len(surface) - len(kept)
            else:
                self.counters["mixed_returns"] += 1  # mostly background: no range this time
        return kept

    def _measure(self, state: TargetState, bearing_rad: float, t_capture_us: int,
                 v_px: float | None = None, rivals_v: list[float] = (),
                 width_px: float | None = None, aim_offset_rad: float = 0.0):
        surface = []
        for _ in range(self.lidar_samples):
            try:
                surface.append(self.lidar.read().range_m)
            except tuple(_LIDAR_ERRORS) as exc:
                key = next(v for k, v in _LIDAR_ERRORS.items() if isinstance(exc, k))
                self.counters[key] += 1
        if surface:
            surface = self._landmark_returns(surface)
        if not surface:
            self.counters["measure_failures"] += 1
            return None
        # eq. 1-2: the mean of N readings, variance sigma(mean)^2 / N; the table's bias removed
        mean_m, var_m2 = self.range_table.mean_and_variance(surface)
        mean_m -= float(self.range_table.bias_at(mean_m))
        # The beam meets the cylinder ``aim_offset`` off its axis (the unit measures within the
        # centring tolerance), where the surface lies sqrt(r^2 - l^2) before the axis, not r
        r = self.landmark_radius_m
        lateral_m = (max(0.0, mean_m) + r) * math.sin(min(abs(aim_offset_rad), math.pi / 2))
        range_m = max(0.0, mean_m) + math.sqrt(max(0.0, r * r - lateral_m * lateral_m))
        why = None if v_px is None or range_m <= 0 else \
            self._consistency(range_m, v_px, width_px, list(rivals_v))
        if why is not None:
            self.counters[why] += 1
            self.counters["measure_failures"] += 1
            self._rejected_rad.append(wrap_angle(bearing_rad))
            return None
        var_bearing = float(self.bearing_table.sigma_at(range_m)) ** 2
        obs = Observation(observer_id=self.unit_id, target_id=state.target_id,
                          t_capture_us=int(t_capture_us), range_m=float(range_m),
                          bearing_rad=float(wrap_angle(bearing_rad)),
                          var_range_m2=float(var_m2), var_bearing_rad2=var_bearing)
        state.last_measured_us, state.last_range_m = t_capture_us, range_m
        state.measured_bearing_rad = obs.bearing_rad
        state.observations += 1
        state.status = "measured"
        self.counters["observations"] += 1
        return obs

    def _tolerance(self, state: TargetState) -> float:
        """Centring tolerance: tighter than the landmark's half-width so the beam hits it."""
        if state.last_range_m:
            half_width = math.atan2(self.landmark_radius_m, state.last_range_m)
            return min(self.centre_tolerance_rad, 0.8 * half_width)
        return self.centre_tolerance_rad

    def _search(self, state: TargetState, angle: float | None, now_us: int,
                forming: bool = False) -> None:
        """Go to where the target was last seen, else sweep end to end until both ends seen.
        ``forming``: the tracker has hits on the target but no lock yet, so wait longer."""
        if angle is None:
            return
        if not self._used_memory and state.last_bearing_rad is not None:
            self._used_memory = True
            self._set_goal(state.last_bearing_rad)
            self._settled = 0
            return
        ok, moving = self._servo_call(self.servo.is_moving)
        if not ok or moving:
            return
        self._settled += 1
        # a few still frames for the tracker to lock on; longer at the visit's first view
        # (where the target was: it may have moved only a little) and while hits are forming
        wait = self.first_look_frames if not self._swept else self.settle_frames
        if self._settled <= wait * (4 if forming else 1):
            return
        self._swept = True
        if state.swept_ends[self._sweep_dir] and not state.swept_ends[-self._sweep_dir]:
            self._sweep_dir = -self._sweep_dir  # resume an interrupted search: the other end
        if abs(angle - self._sweep_dir * SWEEP_LIMIT_RAD) < 0.01:
            state.swept_ends[self._sweep_dir] = True
            if all(state.swept_ends.values()):
                return  # both ends seen: step() ends the visit
            self._sweep_dir = -self._sweep_dir
        goal = angle + self._sweep_dir * self.sweep_step_rad
        self._set_goal(max(-SWEEP_LIMIT_RAD, min(SWEEP_LIMIT_RAD, goal)))
        self._settled = 0

    def step(self) -> list[Observation]:
        """Process one frame; returns the observations it produced (0 or 1)."""
        frame = self._read_frame()
        if frame is None:
            self.mode = "fault"
            return []
        self.counters["frames"] += 1
        if self.monitor.check(frame):
            self._frozen(frame.t_capture_us)
            return []  # a stale image says nothing about now
        self._frozen_episode = False
        t_us = frame.t_capture_us
        detections = self.tracker.step(frame.image_bgr)
        angle, fresh = self._angle_at(t_us)
        detected, ambiguous, offsets = self._locate(detections, angle, fresh, t_us,
                                                    frame.image_bgr)

        if self.current is None:
            self.current = self._choose(t_us)
            self._reset_visit(t_us)
        state = self.targets[self.current]
        if t_us - self._visit_start_us > self.visit_timeout_us:
            self._end_visit(t_us, False, "visit timed out")
            return []
        if self.current in offsets and angle is not None and sum(
                abs(wrap_angle(angle + offsets[self.current] - r)) < self.max_bearing_jump_rad / 4
                for r in self._rejected_rad) >= REJECTIONS_TO_IGNORE:
            del offsets[self.current]  # the false pair again: keep searching elsewhere
        self.mode = "track" if self.current in offsets else "search"
        if self.current in offsets:
            if angle is None:
                return []
            return self._aim_and_measure(state, detected, ambiguous, offsets[self.current],
                                         angle, fresh, t_us)
        other = self._opportunity(offsets, ambiguous, fresh, t_us)
        if other is not None:  # searching, and another due target is in view: measure it
            self.counters["switches"] += 1
            self.current = other
            self._reset_visit(t_us)
            return []
        det = detections[self.order.index(self.current)]
        self._search(state, angle, t_us, float(getattr(det, "hit_fraction", 0.0)) > 0.0)
        if all(state.swept_ends.values()):
            self._end_visit(t_us, False, "not found")
            self.mode = "lost"
        return []

    def _opportunity(self, offsets: dict, ambiguous: set, fresh: bool, t_us: int) -> int | None:
        """While the current target is searched for, a target in view that has not been
        measured for ``opportunity_s`` (or never) is worth measuring first: the sweep then
        pays for itself. The target searched for stays due."""
        if not fresh or self.opportunity_us <= 0:
            return None
        due = [t for t in offsets if t != self.current and t not in ambiguous
               and self.targets[t].retry_after_us <= t_us
               and (self.targets[t].last_measured_us is None
                    or t_us - self.targets[t].last_measured_us > self.opportunity_us)]
        if not due:
            return None
        return max(due, key=lambda t: self._score(self.targets[t], t_us))

    def _frozen(self, t_us: int) -> None:
        self.counters["frozen_frames"] += 1
        if self.monitor.frozen_run >= self.frozen_limit:
            self.mode = "fault"
            if not self._frozen_episode:
                self._frozen_episode = True
                self.counters["camera_frozen"] += 1
                self.events.append((t_us, -1, "camera frozen"))

    def _silhouette(self, image, tid: int, det) -> tuple[float, float | None]:
        """(column of the landmark's axis, silhouette width in px or None). The particles
        settle anywhere along the colour transition of a near landmark (a flat ridge of the
        likelihood), so their mean can sit off the axis by up to half the landmark's width;
        the silhouette is symmetric about the axis whatever the shading, so the middle of the
        colour runs just above and below the transition row is taken instead, when the tracker
        exposes its colour table. Its width tells the range (``_consistency``). Width None:
        no colour table to look with; NaN: the two runs do not make one cylinder (one
        missing, or of different widths: a false pair on a background of one of the colours,
        or a landmark partly hidden)."""
        u = float(det.u)
        lut = getattr(self.tracker, "lut", None)
        if image is None or lut is None:
            return u, None
        k = self.order.index(tid)
        h, w = image.shape[:2]
        half = max(2, int(round(0.5 * float(getattr(det, "scale_px", 4.0)))))
        runs = []
        for dv, mask in ((-half, self.tracker.top_mask[k]), (half, self.tracker.bottom_mask[k])):
            row = int(float(det.v) + dv)
            if not 0 <= row < h:
                continue
            px = image[row].astype(np.uint32)
            bits = lut[((px[:, 0] >> 3) << 10) | ((px[:, 1] >> 3) << 5) | (px[:, 2] >> 3)]
            on = (bits & mask) != 0
            c = min(w - 1, max(0, int(u)))
            if on[c]:
                runs.append(_run(on, c))
        if not runs:
            return u, math.nan
        axis = float(np.mean([(a + b) / 2.0 for a, b in runs]))
        if abs(axis - u) > 4 * half:
            return u, math.nan
        widths = [b - a for a, b in runs]
        agree = len(widths) == 2 and abs(widths[0] - widths[1]) <= max(2, 0.3 * max(widths))
        return axis, float(np.mean(widths)) if agree else math.nan

    def _locate(self, detections, angle, fresh: bool, t_us: int, image=None):
        """(plausible detections, ambiguous ids, pixel offset angles) of this frame; remembers
        where each unambiguous target was seen."""
        detected = {tid: det for tid, det in zip(self.order, detections, strict=True)
                    if det.detected}
        false, ambiguous = self._screen(detected, angle, t_us)
        if false:
            self.counters["false_detections"] += len(false)
            detected = {t: d for t, d in detected.items() if t not in false}
        # pixel right of centre = clockwise = negative angle
        offsets = {}
        self._widths = {}
        for tid, det in detected.items():
            axis_u, self._widths[tid] = self._silhouette(image, tid, det)
            offsets[tid] = math.atan2(self.cx - axis_u, self.fx)
        for tid in offsets:
            if fresh and tid not in ambiguous:
                state = self.targets[tid]
                state.last_seen_us = t_us
                state.last_bearing_rad = wrap_angle(angle + offsets[tid])
                state.swept_ends = {1.0: False, -1.0: False}
                if state.status in ("unseen", "lost"):
                    state.status = "seen"
        return detected, ambiguous, offsets

    def _aim_and_measure(self, state: TargetState, detected: dict, ambiguous: set,
                         alpha: float, angle: float, fresh: bool, t_us: int):
        """Turn towards the current target; once centred, measure it."""
        if abs(alpha) > self._tolerance(state):
            self._set_goal(angle + alpha)
            return []
        if not fresh:
            return []  # centred, but no encoder reading to stamp the bearing with
        self._visit_attempts += 1
        rivals_v = [float(d.v) for t, d in detected.items()
                    if t != self.current and t in ambiguous]
        if rivals_v and self.transition_dz_m is None:
            self.counters["ambiguous"] += 1  # no geometry to tell them apart
            if self._visit_attempts >= self.max_attempts_per_visit:
                self._end_visit(t_us, False, "ambiguous: another pair in the same column")
            return []
        obs = self._measure(state, angle + alpha, t_us, float(detected[self.current].v),
                            rivals_v, self._widths.get(self.current), alpha)
        if obs is None:
            if self._visit_attempts >= self.max_attempts_per_visit:
                self._end_visit(t_us, False, "lidar gave no valid range")
            return []
        self.latencies_us.append(self.clock() - t_us)
        if self.dither_rad > 0:
            # Nudge the shaft about an encoder count before the next measurement: the encoder's
            # steps and the silhouette's pixel grid then fall differently, so repeated
            # observations of a still target carry independent bearing errors, as fusion
            # (which averages them) assumes. Unnudged, every one repeats the first one's error.
            self._dither_sign = -self._dither_sign
            self._set_goal(angle + self._dither_sign * self.dither_rad)
        self._visit_measured += 1
        if self._visit_measured >= self.measurements_per_visit:
            self._end_visit(t_us, True)
        return [obs]

    def status(self) -> dict:
        """Health in COLLOC_UNIT_STATUS terms (``ObservationPublisher.send_status`` keywords)."""
        c = self.counters
        now = self.clock()
        tracked = sum(1 for s in self.targets.values() if s.last_measured_us is not None
                      and now - s.last_measured_us < 3 * self.memory_us)
        return {
            "frames": c["frames"], "observations": c["observations"],
            "lidar_faults": c["lidar_bus_errors"] + c["lidar_no_signal"] + c["lidar_timeouts"],
            "servo_faults": c["servo_timeouts"] + c["servo_errors"],
            "camera_faults": c["camera_errors"] + c["camera_frozen"],
            "rejected": c["range_mismatch"] + c["ambiguous"] + c["false_detections"],
            "state": _TRACK_STATE[self.mode], "targets_tracked": tracked,
        }

    def close(self) -> None:
        """Close every device the unit drives: the camera, the servo (torque off), the lidar,
        the wheel-odometry input. Each is closed even when an earlier one fails; the first
        failure is raised afterwards."""
        first = None
        for device in (self.camera, self.servo, self.lidar, self.odometry_in):
            close = getattr(device, "close", None)  # test fakes may have nothing to release
            if close is None:
                continue
            try:
                close()
            except Exception as exc:  # a device that fails to close must not keep others open
                first = first or exc
        if first is not None:
            raise first

    def _implausible(self, tid: int, bearing_rad: float | None, now_us: int) -> bool:
        """A detection farther from where that target was seen (or measured) moments ago than it
        can have moved is a false one (a background stripe above another landmark). The bound
        grows with the time since: targets move and this unit's robot turns
        (``max_bearing_rate``). A target out of sight for ``reacquire_after_s`` may have been
        carried anywhere (a landmark placed by hand, a robot that drove off): no bound then; the
        range, size and row checks at measuring still apply."""
        state = self.targets[tid]
        if bearing_rad is None or state.last_seen_us is None \
                or now_us - state.last_seen_us > self.reacquire_us:
            return False
        ref_us, ref_rad = state.last_seen_us, state.last_bearing_rad
        if state.last_measured_us is not None and state.last_measured_us >= ref_us:
            ref_us, ref_rad = state.last_measured_us, state.measured_bearing_rad
        if ref_rad is None:
            return False
        dt_s = max(0.0, (now_us - ref_us) / 1e6)
        bound = self.max_bearing_jump_rad + self.max_bearing_rate_rad_s * dt_s
        return abs(wrap_angle(bearing_rad - ref_rad)) > bound

    def _screen(self, detected: dict, angle: float | None, now_us: int) -> tuple[set, set]:
        """(false, ambiguous) target ids. False: implausible given a recent measurement.
        Ambiguous: detected in the same image column as another plausible detection; the beam
        would hit whichever is nearer, so neither can be measured."""
        false = set()
        for tid, det in detected.items():
            bearing = None if angle is None else \
                angle + math.atan2(self.cx - float(det.u), self.fx)
            if self._implausible(tid, bearing, now_us):
                false.add(tid)
        ambiguous = set()
        items = [(t, d) for t, d in detected.items() if t not in false]
        for i, (ta, a) in enumerate(items):
            for tb, b in items[i + 1:]:
                width_px = max(float(getattr(a, "scale_px", 0.0)),
                               float(getattr(b, "scale_px", 0.0)), 4.0)
                if abs(float(a.u) - float(b.u)) < width_px:
                    ambiguous.update((ta, tb))
        return false, ambiguous

    def target_status(self) -> dict[int, dict]:
        """Per target: status, observation count, age of the last measurement."""
        return {tid: {"status": s.status, "observations": s.observations,
                      "failed_visits": s.failed_visits, "last_measured_us": s.last_measured_us}
                for tid, s in self.targets.items()}


def unit_pf_params():
    """Tracker tunables for a unit. Landmarks are small far away (a 53 mm cylinder at 8 m is a
    few pixels wide) and a landmark coming into view must be found in a few frames, before
    the sweep moves on or the target moves: lost particles diffuse less (they keep a single
    hit's neighbourhood), a hit weighs much more than a miss, most lost particles are re-drawn
    each frame, and the scale prior stops at 16 px (a small pattern still fits a near
    landmark's transition; the unit measures the silhouette itself, ``_silhouette``).
    While lost, a quarter of the particles are also re-drawn each frame around the colour
    transitions a 4 px grid finds over the whole frame (the tracker's global search,
    ``PFParams.search_fraction``): a landmark that comes into view anywhere is tested on the
    frame it appears, not when a uniform re-seed happens to land on its few-pixel transition
    (``python -m colloc.bench.refind --unit``; figures in docs/lab-notebook.md)."""
    from colloc.tracker.params import PFParams

    return PFParams(sigma_pos_lost_px=3.0, scale_max_px=16.0, weight_hi=65536,
                    reseed_fraction=0.6, search_fraction=0.25, search_step_px=4)


def build_tracker(pairs: list[tuple[str, str]], particles: int, backend: str, seed: int,
                  colours=None):
    """One batched ``colloc.tracker.Tracker`` over every pair, with the unit's tunables;
    ``colours`` overrides or adds named HSV ranges (unit.toml's [colours])."""
    from colloc.tracker import Tracker

    return Tracker(pairs=pairs, particles=particles, backend=backend, seed=seed,
                   params=unit_pf_params(), colours=colours)

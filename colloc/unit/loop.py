"""The unit's loop: search, track, aim and measure (paper section IV.B).

One ``UnitController.step()`` handles one camera frame: the tracker (one batched Tracker over
every peer's colour pair) finds the landmarks; the scheduler's current target is tracked by
turning the servo so it is centred; once centred within tolerance the lidar measures it, and an
``Observation`` goes out stamped at the frame's capture time, bearing = encoder angle at capture
+ pixel offset through the intrinsics, range = lidar surface reading + landmark radius, variances
from the characterisation tables. While the target is not in view the servo sweeps its range.
Every fault (camera, servo, lidar, a vanished target) is caught, counted and recovered from.
``colloc.unit.runtime`` builds it on real or simulated devices and runs it (``colloc-unit``).

``UnitController`` is the facade over the parts that do the work, each with its own parameter
object (colloc.unit.params): ``scheduler`` (colloc.unit.targets: which target, the visit),
``screen`` and ``search`` (colloc.unit.acquire: which detections are believed, the sweep),
``aim`` and its ``ServoPort`` (colloc.unit.aim), ``ranging`` (colloc.unit.ranging: lidar
readings -> validated range) and ``encoder`` (colloc.unit.encoder: bearing from the encoder).
It is built from three objects: ``UnitDevices`` (what it drives, and the clock),
``UnitCalibration`` (intrinsics, noise tables) and ``UnitParams`` (one per part).
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from colloc.base.errors import CameraError
from colloc.base.noise import PAPER_BEARING, PAPER_RANGE, NoiseTable
from colloc.base.types import Observation, TrackState, unix_us, wrap_angle
from colloc.drivers.camera import EndOfStream, FrameMonitor
from colloc.drivers.interfaces import FrameSource, PanServo, Rangefinder
from colloc.unit.acquire import Screen, Search
from colloc.unit.aim import Aim, ServoPort
from colloc.unit.encoder import Encoder, pinhole
from colloc.unit.params import DEFAULT_UNIT, ScreenParams, UnitParams
from colloc.unit.ranging import Ranged, RangeValidator
from colloc.unit.targets import TargetScheduler, TargetState

__all__ = ["REJECTIONS_TO_IGNORE", "TargetState", "TrackState", "UnitCalibration",
           "UnitController", "UnitDevices", "UnitParams", "build_tracker", "unit_pf_params"]

REJECTIONS_TO_IGNORE = ScreenParams.rejections_to_ignore
_COUNTERS = (
    "frames", "frozen_frames", "camera_frozen", "camera_errors", "camera_reopened",
    "servo_timeouts", "servo_errors", "lidar_bus_errors", "lidar_no_signal",
    "lidar_timeouts", "measure_failures", "false_detections", "ambiguous",
    "range_mismatch", "size_mismatch", "unconfirmed", "lidar_outliers", "mixed_returns",
    "switches", "visits", "visits_failed", "targets_lost", "observations")


@dataclass
class UnitDevices:
    """What the unit drives (real drivers or the simulator's), and the clock they stamp with."""

    servo: PanServo
    lidar: Rangefinder
    camera: FrameSource
    clock: Callable[[], int] = unix_us  # microseconds
    # reopens a failed camera, at most once per CameraParams.reopen_interval_s
    camera_factory: Callable[[], FrameSource] | None = None


@dataclass(frozen=True)
class UnitCalibration:
    """What the unit knows of its own sensors: the camera's intrinsics, ``(fx, fy, cx, cy)`` in
    pixels or an object with those fields, and the characterisation tables (paper Figs. 5-6:
    sigma at distance, in m and rad)."""

    intrinsics: object
    range_table: NoiseTable = PAPER_RANGE[1]
    bearing_table: NoiseTable = PAPER_BEARING[1]

    def __post_init__(self):
        if self.range_table.kind != "range" or self.bearing_table.kind != "bearing":
            raise ValueError("need a range table and a bearing table")


class UnitController:
    """One unit's measurement loop over injected devices (real drivers or the simulator's).

    Parameters
    ----------
    unit_id : int
        This unit's id (the observer of every observation).
    tracker : object
        ``step(image_bgr) -> list[Detection]``, one detection per entry of ``targets`` in order
        (``detected``, ``u``, ``v`` pixels); ``colloc.tracker.Tracker`` built with those pairs.
    devices : UnitDevices
        The servo, lidar and camera, the clock they stamp with, and what reopens the camera.
    targets : mapping of int to (str, str)
        Peer unit id -> (top, bottom) colour pair, in the tracker's pair order.
    calibration : UnitCalibration
        Camera intrinsics and the range and bearing characterisation tables.
    params : UnitParams
        Every part's parameters (colloc.unit.params documents each, with its default);
        ``UnitParams.of(lidar_samples=3, ...)`` sets single fields.
    uncertainty : callable(target_id) -> float or None, optional
        How uncertain the fused estimate of a target is (e.g. covariance trace, m^2); the
        scheduler visits uncertain targets sooner.
    """

    def __init__(self, unit_id: int, tracker, devices: UnitDevices, *,
                 targets: Mapping[int, tuple[str, str]], calibration: UnitCalibration,
                 params: UnitParams = DEFAULT_UNIT,
                 uncertainty: Callable[[int], float | None] | None = None):
        if not targets:
            raise ValueError("a unit needs at least one target")
        if unit_id in targets:
            raise ValueError(f"unit {unit_id} cannot target itself")
        self.unit_id = unit_id
        self.tracker, self.lidar, self.camera = tracker, devices.lidar, devices.camera
        self.fx, self.fy, self.cx, self.cy = pinhole(calibration.intrinsics)
        self.range_table, self.bearing_table = calibration.range_table, calibration.bearing_table
        self.clock = devices.clock
        self.counters: dict[str, int] = dict.fromkeys(_COUNTERS, 0)
        self.latencies_us: deque[int] = deque(maxlen=100_000)
        self.events: deque[tuple[int, int, str]] = deque(maxlen=1000)  # (t_us, target, why)
        self.mode = TrackState.IDLE
        # () -> (t_us, v_mps, omega_radps) or None (none fresh): the robot's own wheel odometry
        # where it is wired (the simulator's; on hardware the robot base's, not colloc's sensors)
        self.wheel_odometry: Callable[[], tuple[int, float, float] | None] | None = None
        self.odometry_in = None  # on hardware: the MAVLink input behind it (counters, close)
        self.port = ServoPort(devices.servo, self.counters)
        self._build_parts(targets, params, uncertainty)
        self.camera_params = params.camera
        self.camera_factory = devices.camera_factory
        self.reopen_interval_us = int(params.camera.reopen_interval_s * 1e6)
        self._next_reopen_us = 0
        self.monitor = FrameMonitor()
        self._frozen_episode = False
        self._reset_visit(0)

    def _build_parts(self, targets: Mapping[int, tuple[str, str]], params: UnitParams,
                     uncertainty: Callable[[int], float | None] | None) -> None:
        """The parts, each over its own parameter object; they share ``counters``."""
        self.scheduler = TargetScheduler(targets, params.scheduler, uncertainty)
        self.encoder = Encoder(params.encoder, self.port, fx_px=self.fx, cx_px=self.cx)
        self.screen = Screen(params.screen, self.scheduler.targets, self.scheduler.order,
                             encoder=self.encoder, counters=self.counters)
        self.search = Search(params.search, self.port)
        self.aim = Aim(params.aim, self.port, params.ranging.landmark_radius_m)
        self.ranging = RangeValidator(params.ranging, self.range_table, self.counters,
                                      fx_px=self.fx, fy_px=self.fy, cy_px=self.cy)

    # -- the parts' state, under the names the loop has always exposed -----------------------

    @property
    def servo(self) -> PanServo:
        return self.port.servo

    @servo.setter
    def servo(self, servo: PanServo) -> None:
        self.port.servo = servo

    @property
    def landmark_radius_m(self) -> float:
        return self.ranging.params.landmark_radius_m

    @landmark_radius_m.setter
    def landmark_radius_m(self, radius_m: float) -> None:
        # both parts that use it: the range correction and the centring tolerance
        self.ranging.params = dataclasses.replace(self.ranging.params, landmark_radius_m=radius_m)
        self.aim.landmark_radius_m = radius_m

    @property
    def targets(self) -> dict[int, TargetState]:
        return self.scheduler.targets

    @property
    def order(self) -> list[int]:
        return self.scheduler.order

    @property
    def current(self) -> int | None:
        """The target being visited (None between visits)."""
        return self.scheduler.current

    @current.setter
    def current(self, target_id: int | None) -> None:
        self.scheduler.current = target_id

    # -- camera, fault-tolerant -------------------------------------------------------------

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
                self._reopen_camera()
            elif self.camera_factory is not None:
                time.sleep(0.01)  # a dead camera must not spin the loop
            return None

    def _reopen_camera(self) -> None:
        try:
            self.camera.close()
        except CameraError:
            pass
        try:
            self.camera = self.camera_factory()
            self.counters["camera_reopened"] += 1
        except CameraError:
            self.counters["camera_errors"] += 1

    def _frozen(self, t_us: int) -> None:
        self.counters["frozen_frames"] += 1
        if self.monitor.frozen_run >= self.camera_params.frozen_limit:
            self.mode = TrackState.FAULT
            if not self._frozen_episode:
                self._frozen_episode = True
                self.counters["camera_frozen"] += 1
                self.events.append((t_us, -1, "camera frozen"))

    # -- visits -----------------------------------------------------------------------------

    def _reset_visit(self, now_us: int) -> None:
        """Start the current target's visit afresh (every part's per-visit state)."""
        self.scheduler.visit.start_us = now_us
        self.scheduler.visit.measured = self.scheduler.visit.attempts = 0
        self.search.reset()
        self.screen.rejected_rad = []

    def _end_visit(self, now_us: int, success: bool, why: str = "") -> None:
        self.scheduler.end_visit(now_us, success, why, counters=self.counters, events=self.events)
        self._reset_visit(now_us)

    # -- one frame --------------------------------------------------------------------------

    def step(self) -> list[Observation]:
        """Process one frame; returns the observations it produced (0 or 1)."""
        frame = self._read_frame()
        if frame is None:
            self.mode = TrackState.FAULT
            return []
        self.counters["frames"] += 1
        if self.monitor.check(frame):
            self._frozen(frame.t_capture_us)
            return []  # a stale image says nothing about now
        self._frozen_episode = False
        t_us = frame.t_capture_us
        detections = self.tracker.step(frame.image_bgr)
        angle, fresh = self.encoder.angle_at(t_us)
        detected, ambiguous, offsets = self.screen.locate(self.tracker, detections, angle,
                                                          fresh=fresh, t_us=t_us,
                                                          image=frame.image_bgr)
        if self.current is None:
            self.current = self.scheduler.choose(t_us)
            self._reset_visit(t_us)
        state = self.targets[self.current]
        if self.scheduler.timed_out(t_us):
            self._end_visit(t_us, False, "visit timed out")
            return []
        if self.current in offsets and angle is not None \
                and self.screen.proved_false(angle + offsets[self.current]):
            del offsets[self.current]  # the false pair again: keep searching elsewhere
        if self.current in offsets:
            self.mode = TrackState.TRACK
            if angle is None:
                return []
            return self._aim_and_measure(state, detected, ambiguous, alpha=offsets[self.current],
                                         angle=angle, fresh=fresh, t_us=t_us)
        self.mode = TrackState.SEARCH
        other = self.scheduler.opportunity(offsets, ambiguous, fresh=fresh, t_us=t_us)
        if other is not None:  # searching, and another due target is in view: measure it
            self.counters["switches"] += 1
            self.current = other
            self._reset_visit(t_us)
            return []
        det = detections[self.order.index(self.current)]
        self.search.step(state, angle, float(getattr(det, "hit_fraction", 0.0)) > 0.0)
        if all(state.swept_ends.values()):
            self._end_visit(t_us, False, "not found")
            self.mode = TrackState.LOST
        return []

    def _aim_and_measure(self, state: TargetState, detected: dict, ambiguous: set, *,
                         alpha: float, angle: float, fresh: bool, t_us: int):
        """Turn towards the current target; once centred, measure it."""
        if not self.aim.centred(alpha, angle, state.last_range_m):
            return []
        if not fresh:
            return []  # centred, but no encoder reading to stamp the bearing with
        give_up = self.scheduler.attempted()
        rivals_v = [float(d.v) for t, d in detected.items()
                    if t != self.current and t in ambiguous]
        if rivals_v and self.ranging.params.transition_dz_m is None:
            self.counters["ambiguous"] += 1  # no geometry to tell them apart
            if give_up:
                self._end_visit(t_us, False, "ambiguous: another pair in the same column")
            return []
        obs = self._measure(state, angle + alpha, t_us, v_px=float(detected[self.current].v),
                            rivals_v=rivals_v, width_px=self.screen.widths.get(self.current),
                            aim_offset_rad=alpha)
        if obs is None:
            if give_up:
                self._end_visit(t_us, False, "lidar gave no valid range")
            return []
        self.latencies_us.append(self.clock() - t_us)
        self.encoder.dither(angle)
        if self.scheduler.measured_once():
            self._end_visit(t_us, True)
        return [obs]

    def _measure(self, state: TargetState, bearing_rad: float, t_capture_us: int, *,
                 v_px: float | None = None, rivals_v: list[float] = (),
                 width_px: float | None = None, aim_offset_rad: float = 0.0):
        """An Observation of ``state``'s target at ``bearing_rad``, or None (counted why)."""
        ranged = self.ranging.measure(self.lidar, v_px=v_px, rivals_v=rivals_v,
                                      width_px=width_px, aim_offset_rad=aim_offset_rad)
        if ranged.why is not None:
            if ranged.why != Ranged.NO_RETURN:
                self.screen.reject(bearing_rad)  # the pair at this bearing is not the target
            return None
        range_m = ranged.range_m
        var_bearing = float(self.bearing_table.sigma_at(range_m)) ** 2
        obs = Observation(observer_id=self.unit_id, target_id=state.target_id,
                          t_capture_us=int(t_capture_us), range_m=float(range_m),
                          bearing_rad=float(wrap_angle(bearing_rad)),
                          var_range_m2=float(ranged.var_range_m2), var_bearing_rad2=var_bearing)
        state.last_measured_us, state.last_range_m = t_capture_us, range_m
        state.measured_bearing_rad = obs.bearing_rad
        state.observations += 1
        state.status = "measured"
        self.counters["observations"] += 1
        return obs

    # -- health and shutdown ----------------------------------------------------------------

    def status(self) -> dict:
        """Health in COLLOC_UNIT_STATUS terms (``colloc.transport.bus.UnitStatus`` fields)."""
        c = self.counters
        return {
            "frames": c["frames"], "observations": c["observations"],
            "lidar_faults": c["lidar_bus_errors"] + c["lidar_no_signal"] + c["lidar_timeouts"],
            "servo_faults": c["servo_timeouts"] + c["servo_errors"],
            "camera_faults": c["camera_errors"] + c["camera_frozen"],
            "rejected": c["range_mismatch"] + c["ambiguous"] + c["false_detections"],
            "state": self.mode, "targets_tracked": self.scheduler.tracked(self.clock()),
        }

    def target_status(self) -> dict[int, dict]:
        """Per target: status, observation count, age of the last measurement."""
        return {tid: {"status": s.status, "observations": s.observations,
                      "failed_visits": s.failed_visits, "last_measured_us": s.last_measured_us}
                for tid, s in self.targets.items()}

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


def build_tracker(pairs: list[tuple[str, str]], particles: int, *, backend: str, seed: int,
                  colours=None):
    """One batched ``colloc.tracker.Tracker`` over every pair, with the unit's tunables;
    ``colours`` overrides or adds named HSV ranges (unit.toml's [colours])."""
    from colloc.tracker import Tracker

    return Tracker(pairs=pairs, particles=particles, backend=backend, seed=seed,
                   params=unit_pf_params(), colours=colours)

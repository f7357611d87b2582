"""UnitController: search -> track -> measure on the simulator's sensors, faults, scheduling."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from standin import Detection, StandinTracker

from colloc.base.errors import CameraError, DeviceTimeout
from colloc.base.noise import PAPER_BEARING, PAPER_RANGE
from colloc.sim.sensors import SimClock
from colloc.unit.loop import REJECTIONS_TO_IGNORE, UnitCalibration, UnitController, UnitDevices
from colloc.unit.params import UnitParams
from colloc.unit.runtime import build_sim_unit

PAIRS = [("blue", "yellow"), ("magenta", "green")]
TRUTH = {2: (math.hypot(3.0, 1.0), math.atan2(1.0, 3.0)),
         3: (math.hypot(-1.0, 2.5), math.atan2(2.5, -1.0))}
FRAME_US = 1e6 / 30


def _run(controller, clock, frames: int):
    out = []
    for _ in range(frames):
        out += controller.step()
        clock.advance(1 / 30)
    return out


def test_search_track_measure_gives_range_and_bearing(scene):
    controller, clock = build_sim_unit(str(scene()), 1, clock=SimClock(),
                                       tracker=StandinTracker(PAIRS))
    obs = _run(controller, clock, 240)
    assert {o.target_id for o in obs} == {2, 3}
    for o in obs:
        rng, brg = TRUTH[o.target_id]
        assert o.observer_id == 1
        assert o.range_m == pytest.approx(rng, abs=0.06)  # paper sensor 1 noise ~ 5-8 mm
        assert o.bearing_rad == pytest.approx(brg, abs=0.006)
        # stamped at the frame's capture time
        k = round(o.t_capture_us / FRAME_US)
        assert abs(o.t_capture_us - k * FRAME_US) <= 1
        # eq. 1-2: 3 lidar samples, variance sigma^2 / 3
        sigma = PAPER_RANGE[1].sigma_at(o.range_m - 0.053)
        assert o.var_range_m2 == pytest.approx(sigma**2 / 3, rel=0.05)
        assert o.var_bearing_rad2 == pytest.approx(PAPER_BEARING[1].sigma_at(o.range_m) ** 2)
    # the scheduler cycles: visits alternate between the two targets
    order = [o.target_id for o in obs]
    switches = sum(a != b for a, b in zip(order, order[1:], strict=False))
    assert switches >= 3
    assert controller.counters["visits_failed"] == 0
    assert controller.target_status()[2]["status"] == "measured"


def test_landmark_radius_is_added_to_the_surface_range(scene):
    results = {}
    for radius in (0.0, 0.053):
        controller, clock = build_sim_unit(str(scene()), 1, clock=SimClock(),
                                           tracker=StandinTracker(PAIRS))
        controller.landmark_radius_m = radius
        obs = _run(controller, clock, 60)
        results[radius] = np.mean([o.range_m for o in obs if o.target_id == 2])
    assert results[0.053] - results[0.0] == pytest.approx(0.053, abs=0.01)
    assert results[0.0] == pytest.approx(TRUTH[2][0] - 0.053, abs=0.03)


FAULTS = '''
[[fault]]
kind = "lidar_bus_error"
unit = 1
rate = 0.3
[[fault]]
kind = "lidar_no_signal"
unit = 1
rate = 0.2
[[fault]]
kind = "servo_timeout"
unit = 1
rate = 0.2
[[fault]]
kind = "camera_freeze"
unit = 1
t_s = [2.0, 3.0]
'''


def test_faults_keep_the_loop_alive_and_are_counted(scene):
    controller, clock = build_sim_unit(str(scene(FAULTS)), 1, clock=SimClock(),
                                       tracker=StandinTracker(PAIRS))
    obs = _run(controller, clock, 300)
    c = controller.counters
    assert c["frames"] == 300
    assert c["lidar_bus_errors"] > 10 and c["lidar_no_signal"] > 5
    assert c["servo_timeouts"] > 10
    assert c["frozen_frames"] >= 25 and c["camera_frozen"] == 1
    assert c["lidar_bus_errors"] == controller.lidar.counters["bus_errors"]
    # it still measured both targets, correctly, and nothing while the camera was frozen
    assert {o.target_id for o in obs} == {2, 3}
    for o in obs:
        assert o.range_m == pytest.approx(TRUTH[o.target_id][0], abs=0.06)
        assert o.bearing_rad == pytest.approx(TRUTH[o.target_id][1], abs=0.008)
    assert not [o for o in obs if 2.0e6 + 0.2e6 < o.t_capture_us < 3.0e6]


ABSENT = '''
[[fault]]
kind = "unit_absent"
unit = 3
t_s = [0.0, 10.0]
'''


def test_a_vanished_target_is_marked_lost_then_recovered(scene):
    controller, clock = build_sim_unit(str(scene(ABSENT)), 1, clock=SimClock(),
                                       tracker=StandinTracker(PAIRS))
    controller.scheduler.retry_lost_us = 1_000_000
    early = _run(controller, clock, 300)  # 10 s: unit 3 is gone
    assert {o.target_id for o in early} == {2}  # the other target is still measured
    assert controller.counters["targets_lost"] >= 1
    assert controller.targets[3].status == "lost"
    assert any(why == "not found" and tid == 3 for _, tid, why in controller.events)
    late = _run(controller, clock, 300)
    assert 3 in {o.target_id for o in late}
    assert controller.targets[3].status == "measured"


class _Still:
    """Minimal devices for scheduler/servo tests without rendering."""

    def __init__(self):
        self.goal = 0.0
        self.fail = False

    def set_goal_angle(self, a):
        self.goal = a

    def present_angle(self):
        if self.fail:
            raise DeviceTimeout("no reply")
        return self.goal, 0

    def is_moving(self):
        return False


class _BlankCamera:
    def __init__(self, fail_after=None):
        self.n = 0
        self.fail_after = fail_after

    def read(self):
        from colloc.drivers.interfaces import Frame

        self.n += 1
        if self.fail_after is not None and self.n > self.fail_after:
            raise CameraError("unplugged")
        image = np.full((8, 8, 3), self.n % 256, np.uint8)
        return Frame(image, self.n * 33_333, self.n)

    def close(self):
        pass


class _NoTracker:
    def __init__(self, k):
        self.k = k

    def step(self, image):
        return [Detection(False, 0, 0, 0, 0, 0)] * self.k


def _controller(targets, uncertainty=None, **settings):
    """A controller on still devices; ``settings`` are the parts' fields (UnitParams.of)."""
    return UnitController(1, _NoTracker(len(targets)),
                          UnitDevices(_Still(), None, _BlankCamera(), clock=lambda: 0),
                          targets=targets, calibration=UnitCalibration((100.0, 100.0, 4.0, 4.0)),
                          params=UnitParams.of(**settings), uncertainty=uncertainty)


def test_scheduler_prefers_never_measured_then_uncertain_then_stale():
    uncertain = {2: 0.0, 3: 0.0, 4: 0.5}
    ctl = _controller({2: ("a", "b"), 3: ("c", "d"), 4: ("e", "f")},
                      uncertainty=uncertain.get)
    for tid in (2, 3, 4):
        ctl.targets[tid].last_measured_us = 0
    ctl.targets[3].last_measured_us = None
    assert ctl.scheduler.choose(10_000_000) == 3  # never measured
    ctl.targets[3].last_measured_us = 0
    assert ctl.scheduler.choose(10_000_000) == 4  # equally stale, most uncertain
    uncertain[4] = 0.0
    ctl.targets[2].last_measured_us = -5_000_000
    assert ctl.scheduler.choose(10_000_000) == 2  # least recently measured
    ctl.scheduler.last_visited = 2
    assert ctl.scheduler.choose(10_000_000) != 2  # cycle: not the same twice in a row
    ctl.targets[3].retry_after_us = ctl.targets[4].retry_after_us = 20_000_000
    assert ctl.scheduler.choose(10_000_000) == 2  # only one is ready


def test_no_target_in_view_sweeps_the_whole_range_then_gives_up():
    ctl = _controller({2: ("a", "b")}, settle_frames=0, sweep_step_rad=0.5)
    goals = []
    for _ in range(40):
        ctl.step()
        goals.append(ctl.servo.goal)
    assert max(goals) == pytest.approx(math.pi - 0.01)
    assert min(goals) == pytest.approx(-(math.pi - 0.01))
    assert ctl.counters["targets_lost"] >= 1
    assert ctl.targets[2].status == "lost"


def test_camera_and_servo_failures_are_counted_not_raised():
    ctl = _controller({2: ("a", "b")})
    ctl.camera = _BlankCamera(fail_after=3)
    ctl.servo.fail = True
    for _ in range(6):
        assert ctl.step() == []
    assert ctl.counters["camera_errors"] == 3
    assert ctl.counters["servo_timeouts"] >= 3
    reopened = []
    ctl.camera_factory = lambda: reopened.append(1) or _BlankCamera()
    ctl.step()
    ctl.step()
    assert reopened and ctl.counters["camera_reopened"] == 1
    assert ctl.counters["frames"] == 4


def test_a_vanished_camera_is_reopened_at_most_once_per_interval():
    now = [0]
    ctl = _controller({2: ("a", "b")})
    ctl.clock = lambda: now[0]
    ctl.camera = _BlankCamera(fail_after=0)
    attempts = []

    def factory():
        attempts.append(now[0])
        if len(attempts) < 2:
            raise CameraError("still unplugged")
        return _BlankCamera()

    ctl.camera_factory = factory
    for _ in range(5):  # same instant: one attempt only
        ctl.step()
    assert attempts == [0]
    now[0] = 1_000_000  # one interval later: try again, and it is back
    ctl.step()
    assert attempts == [0, 1_000_000] and ctl.counters["camera_reopened"] == 1
    ctl.step()
    assert ctl.counters["frames"] == 1


def test_encoder_angle_is_interpolated_to_the_capture_time():
    ctl = _controller({2: ("a", "b")})
    ctl.encoder.history.extend([(0, 0.0), (100, 1.0)])
    ctl.servo.fail = True
    ctl.encoder.history.append((200, 3.0))
    assert ctl.encoder.angle_at(50) == (pytest.approx(0.5), False)  # not fresh: aim only
    assert ctl.encoder.interpolate(150) == pytest.approx(2.0)
    assert ctl.encoder.interpolate(500) == pytest.approx(3.0)
    # across the +-pi seam the interpolation goes the short way
    ctl.encoder.history.clear()
    ctl.encoder.history.extend([(0, 3.1), (100, -3.1)])
    assert abs(ctl.encoder.interpolate(50)) == pytest.approx(math.pi, abs=1e-6)
    ctl.servo.fail = False
    ctl.servo.goal = 0.7
    ctl.encoder.history.clear()
    assert ctl.encoder.angle_at(0) == (pytest.approx(0.7), True)


def test_bad_construction():
    with pytest.raises(ValueError, match="itself"):
        _controller({1: ("a", "b")})
    with pytest.raises(ValueError, match="target"):
        _controller({})
    with pytest.raises(ValueError, match="intrinsics"):
        UnitController(1, _NoTracker(1), UnitDevices(_Still(), None, _BlankCamera()),
                       targets={2: ("a", "b")}, calibration=UnitCalibration((0.0, 1.0, 1.0, 1.0)))
    with pytest.raises(ValueError, match="range table and a bearing table"):
        UnitCalibration((100.0, 100.0, 4.0, 4.0), PAPER_BEARING[1], PAPER_RANGE[1])
    with pytest.raises(ValueError, match="lidar_samples >= 1"):
        UnitParams.of(lidar_samples=0)
    with pytest.raises(TypeError, match="unexpected keyword 'sweep_step'"):
        UnitParams.of(sweep_step=0.5)


class _Scripted:
    """A tracker whose detections the test sets: {target_id: (u, v)}."""

    def __init__(self, order):
        self.order = order
        self.now = {}

    def step(self, image):
        return [Detection(True, *self.now[t], 1.0, 10.0, 0.2) if t in self.now
                else Detection(False, 0, 0, 0, 0, 0) for t in self.order]


class _FixedLidar:
    def __init__(self, range_m):
        self.range_m = range_m
        self.reads = 0

    def read(self):
        from colloc.drivers.interfaces import RangeReading

        self.reads += 1
        return RangeReading(self.range_m, 0)


def _scripted_controller(range_m=3.0, dz=None):
    targets = {2: ("a", "b"), 3: ("c", "d")}
    tracker = _Scripted([2, 3])
    ctl = UnitController(1, tracker,
                         UnitDevices(_Still(), _FixedLidar(range_m), _BlankCamera(), lambda: 0),
                         targets=targets,
                         calibration=UnitCalibration((500.0, 500.0, 320.0, 240.0)),
                         params=UnitParams.of(landmark_radius_m=0.0, transition_dz_m=dz,
                                              measurements_per_visit=100))
    ctl.current = 2
    return ctl, tracker


def test_row_check_keeps_a_range_only_on_the_landmarks_row():
    ctl, tracker = _scripted_controller(range_m=3.0, dz=0.15)
    v_true = 240 - 500 * 0.15 / 3.0  # 215
    tracker.now = {2: (320.0, v_true)}
    assert len(ctl.step()) == 1
    tracker.now = {2: (320.0, v_true - 15)}  # a beam echo that cannot come from this landmark
    assert ctl.step() == []
    assert ctl.counters["range_mismatch"] == 1


def test_same_column_pairs_resolved_by_the_row_or_skipped():
    # without geometry: neither is measured, the lidar is not even fired
    ctl, tracker = _scripted_controller(range_m=3.0, dz=None)
    tracker.now = {2: (320.0, 200.0), 3: (321.0, 215.0)}
    assert ctl.step() == [] and ctl.lidar.reads == 0
    assert ctl.counters["ambiguous"] == 1
    # with geometry: the current target (2) is the false pair above 3's landmark
    ctl, tracker = _scripted_controller(range_m=3.0, dz=0.15)
    tracker.now = {2: (320.0, 200.0), 3: (321.0, 215.0)}
    assert ctl.step() == []
    assert ctl.counters["range_mismatch"] == 1
    # ... and once it failed 3 times, that bearing is ignored for target 2 for the rest of the
    # visit (a single failure is also what the true landmark gives now and then far away)
    for _ in range(REJECTIONS_TO_IGNORE - 1):
        assert ctl.step() == []
    assert ctl.counters["range_mismatch"] == REJECTIONS_TO_IGNORE
    reads = ctl.lidar.reads
    assert ctl.step() == [] and ctl.lidar.reads == reads
    # the genuine one is measured when it is the current target
    ctl, tracker = _scripted_controller(range_m=3.0, dz=0.15)
    ctl.current = 3
    tracker.now = {2: (320.0, 200.0), 3: (320.5, 215.0)}
    (obs,) = ctl.step()
    assert obs.target_id == 3 and obs.range_m == pytest.approx(3.0)


def test_detection_far_from_a_fresh_measurement_is_false():
    ctl, tracker = _scripted_controller(range_m=3.0, dz=0.15)
    tracker.now = {2: (320.0, 215.0)}
    assert len(ctl.step()) == 1  # measured at bearing 0
    ctl.current = 3
    tracker.now = {2: (20.0, 215.0), 3: (500.0, 215.0)}  # 2 "jumped" by 0.54 rad in 33 ms
    ctl.step()
    assert ctl.counters["false_detections"] == 1
    assert ctl.targets[2].last_bearing_rad == pytest.approx(0.0)


def test_status_summarises_health_for_the_unit_status_message(scene):
    controller, clock = build_sim_unit(str(scene(FAULTS)), 1, clock=SimClock(),
                                       tracker=StandinTracker(PAIRS))
    assert controller.status()["state"] == 0  # idle before the first frame
    _run(controller, clock, 120)
    health = controller.status()
    c = controller.counters
    assert health["frames"] == 120
    assert health["lidar_faults"] == c["lidar_bus_errors"] + c["lidar_no_signal"]
    assert health["servo_faults"] == c["servo_timeouts"] > 0
    assert health["state"] in (1, 2, 3, 4)
    assert 1 <= health["targets_tracked"] <= 2


class _SeqLidar:
    def __init__(self, ranges):
        self.ranges = list(ranges)

    def read(self):
        from colloc.drivers.interfaces import RangeReading

        return RangeReading(self.ranges.pop(0), 0)


def test_background_echoes_are_dropped_from_the_average():
    ctl, _ = _scripted_controller()
    ctl.ranging.params = dataclasses.replace(ctl.ranging.params, lidar_samples=5)
    ctl.lidar = _SeqLidar([3.00, 3.01, 5.50, 3.005, 5.60])  # two readings off the wall behind
    obs = ctl._measure(ctl.targets[2], 0.0, 0)
    assert obs.range_m == pytest.approx(3.005)
    assert obs.var_range_m2 == pytest.approx(PAPER_RANGE[1].sigma_at(3.005) ** 2 / 3)
    assert ctl.counters["lidar_outliers"] == 2
    ctl.lidar = _SeqLidar([3.0, 5.5, 5.6, 5.7, 8.0])  # mostly background: no range
    assert ctl._measure(ctl.targets[2], 0.0, 0) is None
    assert ctl.counters["mixed_returns"] == 1


def test_bearing_comes_from_the_landmarks_silhouette_not_the_particle_mean():
    import cv2

    from colloc.tracker import Tracker

    tracker = Tracker(pairs=[("blue", "yellow")], particles=64)
    image = np.zeros((120, 200, 3), np.uint8)
    cv2.rectangle(image, (100, 30), (139, 59), (200, 40, 0), -1)  # blue top half, x 100..139
    cv2.rectangle(image, (100, 60), (139, 89), (0, 220, 220), -1)  # yellow bottom half
    ctl = UnitController(1, tracker, UnitDevices(_Still(), None, _BlankCamera(), lambda: 0),
                         targets={2: ("blue", "yellow")},
                         calibration=UnitCalibration((100.0, 100.0, 100.0, 60.0)))
    off_axis = Detection(True, 108.3, 60.0, 1.0, 12.0, 0.2)  # particles settled left of centre
    axis, width = ctl.screen.silhouette(tracker, image, 2, det=off_axis)
    assert axis == pytest.approx(120.0) and width == 40.0  # pixels [100, 140)
    nowhere = Detection(True, 20.0, 60.0, 1.0, 12.0, 0.2)  # no colour run there: keep u
    axis, unconfirmed = ctl.screen.silhouette(tracker, image, 2, det=nowhere)
    assert axis == pytest.approx(20.0) and math.isnan(unconfirmed)
    # 40 px wide at fx = 100 px: a 53 mm landmark 0.27 m away, not 3 m
    assert ctl.ranging.consistency(0.27, 60.0, width, rivals_v=[]) is None
    assert ctl.ranging.consistency(3.0, 60.0, width, rivals_v=[]) == "size_mismatch"


def test_searching_switches_to_a_due_target_in_view():
    ctl, tracker = _scripted_controller(range_m=3.0, dz=0.15)
    ctl.targets[3].last_measured_us = None  # never measured
    tracker.now = {3: (300.0, 215.0)}  # 2 (current) not in view, 3 is
    ctl.step()
    assert ctl.current == 3 and ctl.counters["switches"] == 1
    ctl.targets[2].last_measured_us = 0
    ctl.current, ctl.targets[3].last_measured_us = 2, ctl.clock()  # 3 just measured: not due
    ctl._reset_visit(0)
    ctl.step()
    assert ctl.current == 2 and ctl.counters["switches"] == 1


def test_track_state_is_the_dialects_enum():
    """The unit's TrackState and the dialect's COLLOC_TRACK_STATE are one set of values."""
    import xml.etree.ElementTree as ET
    from pathlib import Path

    import colloc.mavlink
    from colloc.base.types import TrackState

    xml = Path(colloc.mavlink.__file__).with_name("colloc.xml")
    enum = ET.parse(xml).find(".//enum[@name='COLLOC_TRACK_STATE']")
    dialect = {e.get("name").removeprefix("COLLOC_TRACK_STATE_"): int(e.get("value"))
               for e in enum.findall("entry")}
    assert dialect == {s.name: s.value for s in TrackState}
    ctl = _controller({2: ("a", "b")})
    assert ctl.status()["state"] == TrackState.IDLE
    ctl.step()  # the blank camera shows nothing: searching
    assert ctl.mode is TrackState.SEARCH and ctl.status()["state"] == 1


def test_each_part_gets_its_parameters_with_the_defaults_written_once():
    """UnitParams holds one default object per part, and each part gets its own object."""
    from colloc.unit import params

    parts = {"scheduler": params.SchedulerParams, "screen": params.ScreenParams,
             "search": params.SearchParams, "aim": params.AimParams,
             "ranging": params.RangeParams, "encoder": params.EncoderParams,
             "camera": params.CameraParams}
    assert {f.name: f.default for f in dataclasses.fields(UnitParams)} == \
        {name: cls() for name, cls in parts.items()}
    names = [f.name for cls in parts.values() for f in dataclasses.fields(cls)]
    assert len(names) == len(set(names))  # UnitParams.of finds each field's one part
    ctl = _controller({2: ("a", "b")}, sweep_step_rad=0.25, lidar_samples=4, memory_s=1.5,
                      centre_tolerance_rad=0.002, dither_rad=0.0, reacquire_after_s=2.0,
                      history=8, rejections_to_ignore=2, frozen_limit=7)
    assert ctl.search.params.sweep_step_rad == 0.25
    assert ctl.ranging.params.lidar_samples == 4
    assert ctl.scheduler.memory_us == 1_500_000
    assert ctl.aim.tolerance(None) == 0.002
    assert ctl.encoder.params.dither_rad == 0.0
    assert ctl.screen.reacquire_us == 2_000_000
    assert ctl.encoder.params.history == 8 and ctl.screen.params.rejections_to_ignore == 2
    assert ctl.camera_params.frozen_limit == 7

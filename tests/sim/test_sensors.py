"""Simulated servo, lidar and camera against their interfaces and physics."""

import math

import numpy as np
import pytest
from simhelpers import static

from colloc.base.errors import BusError, CameraError, DeviceTimeout, MeasurementError
from colloc.base.noise import PAPER_RANGE
from colloc.drivers.interfaces import FrameSource, PanServo, Rangefinder
from colloc.sim.render import Renderer
from colloc.sim.scenario import FaultSpec, ServoSpec
from colloc.sim.sensors import SimCamera, SimClock, SimLidar, SimMount, SimServo
from colloc.sim.world import World

COUNT = 2 * math.pi / 4096


def test_clock_steps_and_refuses_to_go_back():
    c = SimClock(stepped=True)
    c.advance(0.25)
    c.sleep(0.25)
    assert c.now_s() == 0.5 and c.now_us() == 500_000 and c() == 500_000
    with pytest.raises(ValueError):
        c.advance(-1.0)


def test_servo_speed_limit_moving_flag_and_quantisation():
    clock = SimClock()
    s = SimServo(clock, ServoSpec(max_speed_rad_s=2.0, settle_sigma_counts=0.0))
    assert isinstance(s, PanServo)
    s.set_goal_angle(1.0)
    clock.advance(0.1)
    assert s.true_angle() == pytest.approx(0.2)  # 2 rad/s for 0.1 s
    assert s.is_moving()
    angle, t_us = s.present_angle()
    assert t_us == 100_000
    assert angle / COUNT == pytest.approx(round(angle / COUNT), abs=1e-9)  # whole counts
    assert abs(angle - 0.2) <= COUNT / 2
    clock.advance(1.0)
    assert not s.is_moving()
    assert abs(s.present_angle()[0] - 1.0) <= COUNT  # goal itself is a whole count
    s.set_goal_angle(-0.5)  # a new goal mid-way starts from where the shaft is
    clock.advance(0.25)
    assert s.true_angle() == pytest.approx(round(1.0 / COUNT) * COUNT - 0.5, abs=1e-9)


def test_servo_settles_off_the_goal_and_the_encoder_reads_it_in_whole_counts():
    clock = SimClock()
    s = SimServo(clock, ServoSpec(settle_sigma_counts=0.5), rng=np.random.default_rng(3))
    off, read_err = [], []
    for k in range(400):
        goal = 0.3 + 0.001 * k
        s.set_goal_angle(goal)
        clock.advance(1.0)
        assert not s.is_moving()
        goal_counts = round(goal / COUNT)
        off.append(s.true_angle() / COUNT - goal_counts)
        angle, _ = s.present_angle()
        assert angle / COUNT == pytest.approx(round(angle / COUNT), abs=1e-9)
        read_err.append((angle - s.true_angle()) / COUNT)
    assert np.std(off) == pytest.approx(0.5, rel=0.15)  # the settling error, in counts
    assert max(np.abs(read_err)) <= 0.5 + 1e-9  # the encoder rounds to the nearest count
    assert np.std(read_err) == pytest.approx(np.sqrt(1 / 12), rel=0.15)


def test_servo_lost_replies_raise_and_are_counted():
    clock = SimClock()
    s = SimServo(clock, faults=(FaultSpec("servo_timeout", 1, rate=0.5),),
                 rng=np.random.default_rng(1))
    fails = 0
    for _ in range(400):
        try:
            s.present_angle()
        except DeviceTimeout:
            fails += 1
    assert 150 < fails < 250 and s.counters["timeouts"] == fails


def _lidar_world(make_scenario, d, wall_x=15.0, lateral=0.0):
    sc = make_scenario([static(1, 0.0, 0.0), static(2, d, lateral, top="blue", bottom="yellow")],
                       area={"x_m": [-1.0, wall_x], "y_m": [-5.0, 5.0]})
    w, clock = World(sc), SimClock()
    servo = SimServo(clock)
    return sc, w, clock, servo


def test_lidar_noise_follows_the_table(make_scenario):
    sc, w, clock, servo = _lidar_world(make_scenario, 4.0)
    lidar = SimLidar(SimMount(w, 1, servo, clock), PAPER_RANGE[1], sc.lidar,
                     rng=np.random.default_rng(2))
    assert isinstance(lidar, Rangefinder)
    r = np.array([lidar.read().range_m for _ in range(4000)])
    assert r.mean() == pytest.approx(4.0 - sc.landmark.radius_m, abs=0.002)  # the surface
    assert r.std() == pytest.approx(PAPER_RANGE[1].sigma_at(4.0), rel=0.05)
    assert lidar.counters["background"] == 0


def test_background_leaks_in_past_the_beam_width(make_scenario):
    shares = {}
    for d in (6.0, 8.0, 11.0, 14.0):
        sc, w, clock, servo = _lidar_world(make_scenario, d, wall_x=20.0)
        lidar = SimLidar(SimMount(w, 1, servo, clock), PAPER_RANGE[2], sc.lidar,
                         rng=np.random.default_rng(3))
        r = np.array([lidar.read().range_m for _ in range(3000)])
        shares[d] = np.mean(r > d + 1.0)  # readings from the wall at 20 m
        assert lidar.counters["background"] == int(np.sum(r > d + 1.0))
    onset = sc.lidar.full_return_width_m / sc.lidar.divergence_rad
    assert 8.3 <= onset <= 10.0
    assert shares[6.0] == 0.0 and shares[8.0] == 0.0
    assert 0.05 < shares[11.0] < shares[14.0]
    # the expected share off the echoing strip: 1 - width / (divergence * d)
    assert shares[14.0] == pytest.approx(1 - sc.lidar.full_return_width_m / (0.008 * 14), abs=0.03)


def test_aim_off_the_landmark_sees_the_wall(make_scenario):
    sc, w, clock, servo = _lidar_world(make_scenario, 5.0, wall_x=12.0, lateral=0.5)
    lidar = SimLidar(SimMount(w, 1, servo, clock), PAPER_RANGE[1], sc.lidar,
                     rng=np.random.default_rng(4))
    assert lidar.read().range_m == pytest.approx(12.0, abs=0.2)
    servo.set_goal_angle(math.atan2(0.5, 5.0))
    clock.advance(1.0)
    assert lidar.read().range_m == pytest.approx(math.hypot(5.0, 0.5) - 0.053, abs=0.05)


def test_no_return_within_range_is_a_measurement_error(make_scenario):
    sc, w, clock, servo = _lidar_world(make_scenario, 5.0, wall_x=60.0, lateral=2.0)
    lidar = SimLidar(SimMount(w, 1, servo, clock), PAPER_RANGE[1], sc.lidar)
    with pytest.raises(MeasurementError):
        lidar.read()


def test_lidar_bus_faults(make_scenario):
    sc, w, clock, servo = _lidar_world(make_scenario, 3.0)
    lidar = SimLidar(SimMount(w, 1, servo, clock), PAPER_RANGE[1], sc.lidar,
                     rng=np.random.default_rng(5),
                     faults=(FaultSpec("lidar_bus_error", 1, rate=0.1),))
    errors = 0
    for _ in range(1000):
        try:
            lidar.read()
        except BusError:
            errors += 1
    assert 60 < errors < 140 and lidar.counters["bus_errors"] == errors


def test_camera_renders_at_the_clock_time_and_freezes(make_scenario):
    sc = make_scenario([static(1, 0.0, 0.0), static(2, 3.0, 0.0, top="blue", bottom="yellow")],
                       camera={"noise_sigma": 2.0})
    w, clock = World(sc), SimClock()
    servo = SimServo(clock)
    r = Renderer(sc.camera, sc.landmark, {u.id: (u.top, u.bottom) for u in sc.units})
    cam = SimCamera(SimMount(w, 1, servo, clock), r,
                    faults=(FaultSpec("camera_freeze", 1, t_s=(1.0, 2.0)),),
                    rng=np.random.default_rng(0))
    assert isinstance(cam, FrameSource)
    f0 = cam.read()
    assert f0.image_bgr.shape == (480, 640, 3) and f0.t_capture_us == 0 and f0.index == 1
    clock.advance(1.2)
    f1 = cam.read()
    clock.advance(0.1)
    f2 = cam.read()
    assert f2.index == 3 and f2.t_capture_us == 1_300_000
    # frozen from 1 s: the last picture again, with a fresh index and stamp
    assert np.array_equal(f0.image_bgr, f1.image_bgr) and np.array_equal(f1.image_bgr,
                                                                         f2.image_bgr)
    assert cam.counters["frozen"] == 2
    clock.advance(1.0)
    assert not np.array_equal(cam.read().image_bgr, f2.image_bgr)
    cam.close()
    with pytest.raises(CameraError):
        cam.read()

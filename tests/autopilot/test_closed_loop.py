"""colloc demo --autopilot ardupilot: the World's external trajectory, the real unit pipeline
in real time on a fed pose (no SITL, ~6 s), the fast measurement model and the scoring, and the
whole closed loop on ArduPilot Rover SITL, with the unit pipeline and with the fast model (about
50 s each: only with COLLOC_SITL_LONG=1, to keep the suite's SITL time under 90 s)."""

from __future__ import annotations

import math
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import sitl as sitl_mod

from colloc.apps import autopilot_demo as demo
from colloc.base.errors import ConfigError
from colloc.base.types import Pose2
from colloc.fusion.engine import FusionEngine
from colloc.hub.swarm import anchor_estimate
from colloc.sim import scenario as scenario_mod
from colloc.sim.world import World

SITL_LONG = pytest.mark.skipif(os.environ.get("COLLOC_SITL_LONG") != "1",
                               reason="the closed loop takes ~50 s of SITL: set "
                               "COLLOC_SITL_LONG=1")
NO_SITL = pytest.mark.skipif(sitl_mod.binary() is None, reason="ArduPilot Rover SITL not found "
                             "(COLLOC_ARDUPILOT_SITL)")


def _world() -> World:
    return World(demo.demo_scenario(), seed=1)


def test_external_pose_interpolates_extrapolates_then_holds():
    w = _world()
    assert w.pose(demo.ROBOT, 5.0) == Pose2(0.0, 0.0, math.pi / 2)  # before any sample
    w.set_pose(demo.ROBOT, 1.0, Pose2(1.0, 2.0, 3.0))
    w.set_pose(demo.ROBOT, 1.1, Pose2(1.1, 2.0, -3.0))  # heading across +-pi
    p = w.pose(demo.ROBOT, 1.05)
    assert (p.x_m, p.y_m) == pytest.approx((1.05, 2.0))
    assert abs(math.remainder(p.phi_rad - math.pi, 2 * math.pi)) < 0.15  # the short way round
    assert w.pose(demo.ROBOT, 1.15).x_m == pytest.approx(1.15)  # on at the last velocity
    assert w.pose(demo.ROBOT, 9.0).x_m == pytest.approx(1.1 + 0.1 * 0.2 / 0.1)  # then held
    assert w.pose(demo.ROBOT, 0.5).x_m == pytest.approx(1.0)  # before the first: the first
    # truth and beam hits see the fed pose: anchor 1 -> robot
    rng_m, _ = w.truth(1, demo.ROBOT, 1.1)
    ax, ay, _ = demo.ANCHORS[1]
    assert rng_m == pytest.approx(math.hypot(1.1 - ax, 2.0 - ay))


def test_external_pose_errors_are_clear():
    w = _world()
    w.set_pose(demo.ROBOT, 2.0, Pose2(0.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match="older than the last"):
        w.set_pose(demo.ROBOT, 1.0, Pose2(0.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match="no external trajectory"):
        w.set_pose(1, 3.0, Pose2(0.0, 0.0, 0.0))  # an anchor is static
    bad = {"name": "x", "area": {"x_m": [0.0, 1.0], "y_m": [0.0, 1.0]},
           "unit": [{"id": 1, "top": "red", "bottom": "blue",
                     "trajectory": {"kind": "external", "pose": [0.0, 0.0]}}]}
    with pytest.raises(ConfigError, match="pose"):
        scenario_mod.parse(bad, Path("bad.toml"))


def test_external_pose_is_safe_to_feed_while_units_read():
    w = _world()
    stop, seen = threading.Event(), []

    def reader():
        while not stop.is_set():
            seen.append(w.pose(demo.ROBOT, 1e9).x_m)

    th = threading.Thread(target=reader)
    th.start()
    for k in range(3000):  # more than the kept history: old samples fall off
        w.set_pose(demo.ROBOT, k * 0.01, Pose2(k * 0.001, 0.0, 0.0))
    stop.set()
    th.join()
    assert seen and all(0.0 <= x <= 3.1 for x in seen)  # 3.0 + 0.2 s carried on
    assert w.pose(demo.ROBOT, 29.99).x_m == pytest.approx(2.999)


def test_pipeline_units_measure_a_fed_robot_in_real_time():
    """The anchors' and the robot's own UnitControllers on the simulator's hardware, real time,
    observing a robot fed as SIMSTATE would: the engine places it (no SITL needed)."""
    units = demo.PipelineUnits(seed=5, fps=15.0, particles=256)
    engine = FusionEngine([demo.ROBOT, *demo.ANCHORS],
                          {u: anchor_estimate(u, x, y, phi_rad=p, sigma_xy_m=0.01,
                                              sigma_phi_rad=0.005)
                           for u, (x, y, p) in demo.ANCHORS.items()},
                          reorder_lag_s=demo.REORDER_LAG_S)
    north, east, yaw = 2.0, 3.0, 0.4
    errors, t0 = [], time.monotonic()
    units.start()
    try:
        # until 2 s of valid estimates (~6 s here), or 40 s on a loaded machine
        while time.monotonic() - t0 < 40.0 and len(errors) < 40:
            units.feed(north, east, yaw)
            for obs in units.drain():
                engine.add_observation(obs)
            est = engine.estimate(demo.ROBOT, time.time_ns() // 1000)
            if est is not None and est.valid:
                errors.append((math.hypot(est.pose.x_m - east, est.pose.y_m - north),
                               abs(math.remainder(est.pose.phi_rad - (math.pi / 2 - yaw),
                                                  2 * math.pi))))
            time.sleep(0.05)
    finally:
        units.stop()
    r = units.report()
    assert not r["errors"]
    assert all(u["fps"] > 0 for u in r["units"].values())
    # observations of the robot from the anchors and of the anchors from the robot
    assert {o for o, c in units.units.items() if c.counters["observations"]} >= {demo.ROBOT}
    assert errors, f"no valid estimate in 40 s: {r} {engine.counters}"
    pos, phi = errors[-1]
    assert pos < 0.1 and phi < 0.05
    assert "unit pipeline" in demo.describe_measurement(r)


def test_cross_track_is_the_distance_to_the_segment():
    assert demo.cross_track((1.0, 0.3), (0.0, 0.0), (5.0, 0.0)) == pytest.approx(0.3)
    assert demo.cross_track((6.0, 0.0), (0.0, 0.0), (5.0, 0.0)) == pytest.approx(1.0)  # beyond b
    assert demo.cross_track((2.0, 2.0), (0.0, 0.0), (0.0, 0.0)) == pytest.approx(math.sqrt(8))


def test_truth_units_measure_what_the_engine_turns_back_into_the_pose():
    units = demo.TruthUnits(seed=3)
    anchors = {u: anchor_estimate(u, x, y, phi_rad=p, sigma_xy_m=0.01, sigma_phi_rad=0.005)
               for u, (x, y, p) in demo.ANCHORS.items()}
    engine = FusionEngine([demo.ROBOT, *demo.ANCHORS], anchors)
    north, east, yaw = 2.0, 3.0, 0.4  # NED truth: the robot faces 0.4 rad east of north
    for k in range(60):
        engine.add_observation(units.measure(1_000_000 + 50_000 * k, north_m=north, east_m=east,
                                             yaw_rad=yaw))
    est = engine.estimate(demo.ROBOT, 1_000_000 + 50_000 * 60)
    assert est is not None and est.valid
    # a swapped axis or sign would be metres off
    assert math.hypot(est.pose.x_m - east, est.pose.y_m - north) < 0.06
    assert abs(math.remainder(est.pose.phi_rad - (math.pi / 2 - yaw), 2 * math.pi)) < 0.01


def test_summary_scores_the_square():
    corners = [(0.0, 0.0), (4.0, 0.0), (4.0, 4.0), (0.0, 4.0)]
    leg = [(0, n, 0.1) for n in np.linspace(0, 4, 41)]
    leg += [(1, 4.0, e) for e in np.linspace(0, 4, 41)]
    rec = {"truth": [], "ekf": [(0, 1.0, 1.0, 1.0, 1.05)], "colloc": [(0, 0, 0, 0.02, 0)],
           "leg": leg, "colloc_yaw": [(0.01, 0.1), (0.03, 0.6)]}  # (error, sigma), rad
    r = demo.summarise(rec, corners, [5.0, 10.0], n_legs=4)
    assert r["corners_reached"] == 2 and r["lap_s"] is None
    assert r["autopilot_vs_truth"]["median_m"] == pytest.approx(0.05)
    assert r["cross_track_all"]["max_m"] == pytest.approx(0.1)
    assert "not closed" in demo.table(r)
    h = r["colloc_heading_vs_truth"]
    assert h["median_deg"] == pytest.approx(math.degrees(0.02))
    assert h["uncertain_fraction"] == pytest.approx(0.5)  # one of two sent above 0.5 rad


@pytest.mark.slow
@NO_SITL
@SITL_LONG
@pytest.mark.parametrize("measure,odometry", [("unit", False), ("unit", True), ("fast", False)])
def test_rover_drives_the_square_on_colloc_alone(tmp_path, measure, odometry):
    """The headline: the unit pipeline (runs here: colloc p95 0.04 m, EKF3 p95 0.05 m,
    cross-track p95 0.16 m, ~30 fps per unit), with wheel odometry (heading p95 ~5 deg instead
    of ~90 deg after the pivots); the fast model for comparison."""
    r = demo.run(tmp_path, demo.ClosedLoopOptions(side_m=5.0, measure=measure,
                                                  odometry=odometry), log=print)
    print(demo.table(r))
    assert r["lap_s"] is not None, r["sitl_log_tail"]
    assert r["measurement"]["model"] == measure
    assert r["colloc_vs_truth"]["p95_m"] <= 0.15
    assert r["autopilot_vs_truth"]["p95_m"] <= 0.15
    assert r["cross_track_all"]["p95_m"] <= 0.3  # the target
    if measure == "unit":
        assert not r["measurement"]["errors"]
    if odometry or measure == "fast":  # without odometry the pivots outrun the heading
        assert r["colloc_heading_vs_truth"]["p95_deg"] <= 15.0


def test_odometry_needs_the_unit_pipeline():
    with pytest.raises(ConfigError, match="odometry"):
        demo.ClosedLoopOptions(measure="fast", odometry=True)
    with pytest.raises(ConfigError, match="measure"):
        demo.ClosedLoopOptions(measure="oracle")

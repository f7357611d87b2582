"""colloc demo --autopilot ardupilot: its measurement model and scoring (fast), and the whole
closed loop on ArduPilot Rover SITL (about 60 s: only with COLLOC_SITL_LONG=1, to keep the
suite's SITL time under 90 s)."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import sitl as sitl_mod

from colloc.apps import autopilot_demo as demo
from colloc.fusion.engine import FusionEngine
from colloc.hub.swarm import anchor_estimate


def test_cross_track_is_the_distance_to_the_segment():
    assert demo.cross_track((1.0, 0.3), (0.0, 0.0), (5.0, 0.0)) == pytest.approx(0.3)
    assert demo.cross_track((6.0, 0.0), (0.0, 0.0), (5.0, 0.0)) == pytest.approx(1.0)  # beyond b
    assert demo.cross_track((2.0, 2.0), (0.0, 0.0), (0.0, 0.0)) == pytest.approx(math.sqrt(8))


def test_truth_units_measure_what_the_engine_turns_back_into_the_pose():
    units = demo.TruthUnits(seed=3)
    anchors = {u: anchor_estimate(u, x, y, p, 0.01, 0.005) for u, (x, y, p) in
               demo.ANCHORS.items()}
    engine = FusionEngine([demo.ROBOT, *demo.ANCHORS], anchors)
    north, east, yaw = 2.0, 3.0, 0.4  # NED truth: the robot faces 0.4 rad east of north
    for k in range(60):
        engine.add_observation(units.measure(1_000_000 + 50_000 * k, north, east, yaw))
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
           "leg": leg}
    r = demo.summarise(rec, corners, [5.0, 10.0], 4)
    assert r["corners_reached"] == 2 and r["lap_s"] is None
    assert r["autopilot_vs_truth"]["median_m"] == pytest.approx(0.05)
    assert r["cross_track_all"]["max_m"] == pytest.approx(0.1)
    assert "not closed" in demo.table(r)


@pytest.mark.slow
@pytest.mark.skipif(sitl_mod.binary() is None, reason="ArduPilot Rover SITL not found "
                    "(COLLOC_ARDUPILOT_SITL)")
@pytest.mark.skipif(os.environ.get("COLLOC_SITL_LONG") != "1",
                    reason="the closed loop takes ~60 s of SITL: set COLLOC_SITL_LONG=1")
def test_rover_drives_the_square_on_colloc_alone(tmp_path):
    r = demo.run(tmp_path, side_m=5.0, log=print)
    print(demo.table(r))
    assert r["lap_s"] is not None, r["sitl_log_tail"]
    assert r["autopilot_vs_truth"]["p95_m"] <= 0.15
    assert r["cross_track_all"]["p95_m"] <= 0.3  # the target (runs here: 0.16-0.18)

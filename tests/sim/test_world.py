"""The world is a pure function of (scenario, seed, time), the same in every process."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from colloc.sim.scenario import load
from colloc.sim.world import World

_TIMES = [0.0, 0.5, 7.25, 33.3, 61.0, 119.9]


def _poses(world, times):
    return {str(u): [world.pose(u, t).as_array().tolist() for t in times] for u in world.unit_ids}


def test_same_world_in_another_process():
    mine = _poses(World(load("swarm"), seed=7), _TIMES)
    code = ("import json; from colloc.sim.scenario import load; from colloc.sim.world import World;"
            f"w = World(load('swarm'), seed=7); t = {_TIMES!r};"
            "print(json.dumps({str(u): [w.pose(u, x).as_array().tolist() for x in t]"
            " for u in w.unit_ids}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout) == mine


def test_pose_does_not_depend_on_query_order():
    a, b = World(load("swarm"), seed=3), World(load("swarm"), seed=3)
    late_first = [b.pose(4, t) for t in reversed(_TIMES)][::-1]
    assert [a.pose(4, t) for t in _TIMES] == late_first


def test_seed_changes_random_waypoints_only():
    a, b = World(load("swarm"), seed=1), World(load("swarm"), seed=2)
    assert a.pose(4, 50.0) != b.pose(4, 50.0)
    assert a.pose(1, 50.0) == b.pose(1, 50.0)  # static anchor


def test_waypoints_stay_inside_the_margin():
    w = World(load("swarm"), seed=5)
    xy = np.array([[w.pose(4, t).x_m, w.pose(4, t).y_m] for t in np.arange(0, 300, 0.7)])
    assert xy.min() >= 1.5 - 1e-9 and xy.max() <= 8.5 + 1e-9


def test_zigzag_moves_at_its_speed_and_faces_its_motion():
    w = World(load("paper-zigzag"), seed=0)
    speeds = []
    for t in np.arange(1.0, 170.0, 1.0):
        a, b = w.pose(3, t), w.pose(3, t + 0.2)
        d = math.hypot(b.x_m - a.x_m, b.y_m - a.y_m)
        if d > 1e-9 and a.phi_rad == b.phi_rad:  # driving, not turning at a corner
            speeds.append(d / 0.2)
            assert math.atan2(b.y_m - a.y_m, b.x_m - a.x_m) == pytest.approx(a.phi_rad, abs=1e-6)
    assert len(speeds) > 100
    assert np.allclose(speeds, 0.1, atol=1e-6)
    ys = {round(w.pose(3, t).y_m, 6) for t in np.arange(0, 180, 0.5)}
    assert min(ys) == pytest.approx(0.5) and max(ys) == pytest.approx(2.5)


def test_stations_hold_each_position_for_the_dwell():
    sc = load("paper-stationary")
    w = World(sc, seed=0)
    assert w.station_count(3) == 90
    assert w.pose(3, 0.1) == w.pose(3, 1.9)
    assert w.pose(3, 2.1) != w.pose(3, 1.9)
    # placed by hand: a few mm off each mark, the same placement for the whole dwell
    assert (w.pose(3, 1e6).x_m, w.pose(3, 1e6).y_m) == pytest.approx((10.0, 2.75), abs=0.015)
    offsets = np.array([[w.pose(3, 2.0 * k + 1).x_m - m[0], w.pose(3, 2.0 * k + 1).y_m - m[1]]
                        for k, m in enumerate(sc.unit(3).trajectory["positions"])])
    assert np.std(offsets) == pytest.approx(sc.landmark.placement_sigma_m, rel=0.25)


def test_truth_and_twist():
    w = World(load("paper-zigzag"), seed=0)
    rng, brg = w.truth(1, 3, 0.0)  # unit 1 at (0, 0.3) facing +x, landmark at (1, 0.5)
    assert rng == pytest.approx(math.hypot(1.0, 0.2))
    assert brg == pytest.approx(math.atan2(0.2, 1.0))
    v, _ = w.twist(3, 5.0)
    assert v == pytest.approx(0.1, abs=1e-6)


def test_absent_unit_and_walls():
    w = World(load("swarm"), seed=0)
    assert not w.present(7, 65.0) and w.present(7, 59.0) and w.present(7, 70.0)
    assert w.wall_distance(5.0, 5.0, 0.0) == pytest.approx(5.0)
    assert w.wall_distance(5.0, 5.0, math.pi / 4) == pytest.approx(5.0 * math.sqrt(2))


def test_scripted_keyframes_interpolate_and_hold(tmp_path):
    from pathlib import Path

    from colloc.sim.scenario import parse

    sc = parse({"area": {"x_m": [0.0, 10.0], "y_m": [0.0, 10.0]}, "unit": [
        {"id": 1, "top": "green", "bottom": "red", "trajectory": {
            "kind": "scripted", "keyframes": [[0.0, 1.0, 1.0, 3.0], [10.0, 3.0, 5.0, -3.0]]}}]},
        Path("<t>"))
    w = World(sc)
    mid = w.pose(1, 5.0)
    assert (mid.x_m, mid.y_m) == pytest.approx((2.0, 3.0))
    # heading goes the short way through +-pi, not through 0
    assert abs(mid.phi_rad) == pytest.approx(math.pi, abs=1e-9)
    assert w.pose(1, 99.0).as_array() == pytest.approx([3.0, 5.0, -3.0])

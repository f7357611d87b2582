"""paper-stationary (Figs. 7-9), the zig-zag track, inter-calibration and the swarm runner."""

import numpy as np
import pytest

from colloc.experiments.dynamic import SwarmOptions, run_swarm, run_track
from colloc.experiments.intercal import run_intercal
from colloc.experiments.stationary import run_stationary
from colloc.sim.scenario import load


@pytest.fixture(scope="module")
def stationary():
    return run_stationary(load("paper-stationary"), seed=1, trials=8, samples=5)


def test_collaboration_beats_both_units_within_8_3_m(stationary):
    s = stationary["summary"]
    assert s["positions"] >= 60  # of the 90, those within the reliable range
    assert s["collaborative_better_share"] >= 0.8
    assert s["collaborative_max_m"] < min(s["individual_max_m"])
    # sensor 2 (the smaller range sigma) is the better one, as in the paper
    assert s["individual_mean_m"][1] < s["individual_mean_m"][0]
    # single placements are single draws: the two units, 0.6 m apart, see the landmark from
    # nearly one direction, so their errors line up and the fused one beats both in a minority
    # of the draws, though it is better in expectation (the RMS share above)
    assert 0.05 < s["collaborative_better_share_single"] < s["collaborative_better_share"]
    # what each unit reports is what it makes
    assert 0.8 <= s["observation_nees_range"] <= 1.25
    assert 0.8 <= s["observation_nees_bearing"] <= 1.25


def test_error_grows_past_8_3_m(stationary):
    # past 8.3 m the beam outgrows the landmark: readings off the background come in (the unit
    # drops the mixed ones) and the errors grow, as in the paper's Figs. 8-9
    rows = stationary["positions"]
    near = [max(p["individual_error_m"]) for p in rows if max(p["distance_m"]) < 7.0]
    far = [max(p["individual_error_m"]) for p in rows if max(p["distance_m"]) > 9.0]
    assert np.mean(far) > 1.5 * np.mean(near)
    assert all(c["lidar_outliers"] + c["mixed_returns"] > 0
               for c in stationary["counters"].values())
    assert stationary["summary"]["beyond_positions"] == 90 - stationary["summary"]["positions"]


def test_same_seed_same_numbers():
    a = run_stationary(load("paper-stationary"), seed=4, trials=2, samples=3)
    b = run_stationary(load("paper-stationary"), seed=4, trials=2, samples=3)
    assert a["summary"] == b["summary"]


def test_zigzag_track():
    r = run_track(load("paper-zigzag"), seed=0, duration_s=30.0)
    s = r["summary"]
    assert min(s["observations"]) > 100
    assert s["engine_rmse_m"] < 0.02 and max(s["individual_rmse_m"]) < 0.05
    assert s["collaborative_rmse_m"] < max(s["individual_rmse_m"])


def test_intercalibration_finds_the_heading():
    s = run_intercal(load("intercal"), seed=0, trials=6)["summary"]
    for key in ("eq10_12", "refined"):
        assert s[key]["heading_rmse_rad"] < 0.01
        assert s[key]["position_rmse_m"] < 0.02
        # consistent: errors of the size the estimator predicts
        assert 0.2 < s[key]["heading_rmse_rad"] / s[key]["predicted_heading_sd_rad"] < 3.0


def test_swarm_short_run_counts_faults():
    r = run_swarm(load("swarm"), SwarmOptions(seed=0, units_n=8, duration_s=66.0))
    s = r["summary"]
    assert r["units"] == 8 and s["observations"] > 300
    assert s["position_rmse_m"] < 0.1 and s["heading_rmse_rad"] < 0.1
    assert r["per_unit"]["4"]["counters"]["lidar_bus_errors"] > 0  # injected I2C errors
    assert r["per_unit"]["5"]["counters"]["servo_timeouts"] > 0  # lost servo replies
    # unit 7 disappears at 60 s: the others skip it (counted) and it skips nobody
    assert r["per_unit"]["1"]["counters"]["absent"] > 0
    assert r["per_unit"]["7"]["counters"]["absent"] == 0
    assert s["faults"] > 0

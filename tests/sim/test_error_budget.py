"""The simulated hardware's error budget: each term does what docs/error-budget.md says, and what
each unit reports is what it makes (its characterisation, as on the bench)."""

import math

import numpy as np
import pytest

from colloc.experiments.stationary import run_stationary
from colloc.sim.rig import build_rigs, characterise_range
from colloc.sim.scenario import load
from colloc.sim.sensors import SimClock
from colloc.sim.world import World


@pytest.fixture(scope="module")
def rigs():
    sc = load("paper-stationary")
    return sc, build_rigs(World(sc, 0), SimClock(), 0, cameras=False)


def test_each_unit_draws_its_own_constant_errors_within_the_spec(rigs):
    sc, r = rigs
    biases = [r[u].lidar.bias_m for u in r]
    assert all(abs(b) <= sc.lidar.bias_max_m for b in biases)
    assert len(set(biases)) == len(biases)  # per unit, not one for all
    again = build_rigs(World(sc, 0), SimClock(), 0, cameras=False)
    assert [again[u].lidar.bias_m for u in again] == biases  # seeded
    other = build_rigs(World(sc, 1), SimClock(), 1, cameras=False)
    assert [other[u].lidar.bias_m for u in other] != biases


def test_lidar_reads_whole_centimetres_and_the_characterisation_finds_its_bias(rigs):
    sc, r = rigs
    lidar = r[1].lidar
    readings = np.array([lidar.noisy(4.237) for _ in range(2000)])
    steps = readings / sc.lidar.resolution_m
    assert np.allclose(steps, np.round(steps), atol=1e-9)
    # the unit's range table is its flat-panel characterisation: the bias it will subtract
    # is the one its lidar has (the device's Fig. 5 shape has none), to the bench's precision
    table = r[1].range_table
    for d in (2.0, 5.0, 8.0):
        assert float(table.bias_at(d)) == pytest.approx(lidar.bias_m, abs=0.002)
    assert float(np.mean(readings)) - 4.237 == pytest.approx(lidar.bias_m, abs=0.002)
    # sigma includes the register's steps (uniform, q^2 / 12 on top of the noise)
    sigma_device = float(lidar.table.sigma_at(4.0))
    assert float(table.sigma_at(4.0)) == pytest.approx(
        math.sqrt(sigma_device**2 + sc.lidar.resolution_m**2 / 12), rel=0.1)


def test_a_second_characterisation_agrees_with_the_first(rigs):
    _, r = rigs
    a = r[2].range_table
    b = characterise_range(r[2].lidar, seed=99)
    assert np.allclose(a.sigma, b.sigma, rtol=0.12)
    assert np.allclose(a.bias, b.bias, atol=0.0015)


@pytest.fixture(scope="module")
def stationary_oracle():
    return run_stationary(load("paper-stationary"), seed=2, trials=6, samples=10)


def test_survey_gives_the_observer_poses_within_their_covariance(stationary_oracle):
    for uid, s in stationary_oracle["survey"].items():
        cov = np.array(s["cov"])
        e = s["error"]
        assert abs(e["heading_rad"]) < 4 * math.sqrt(cov[2, 2]), uid
        assert e["position_m"] < 4 * math.sqrt(cov[0, 0] + cov[1, 1]), uid
        assert s["marks"] == 6


def test_reported_noise_is_the_noise_made(stationary_oracle):
    s = stationary_oracle["summary"]
    assert s["positions_measured"] == s["positions_total"] == 90
    assert 0.8 <= s["observation_nees_range"] <= 1.25
    assert 0.8 <= s["observation_nees_bearing"] <= 1.25
    assert 1.6 <= s["individual_nees_mean"] <= 2.6
    assert 1.6 <= s["collaborative_nees_mean"] <= 2.6


def test_the_shipped_bearing_table_is_what_the_unit_pipeline_measures():
    # colloc/sim/tables/unit-bearing.json came from colloc characterize bearing --sim
    # --pipeline unit; a fresh, smaller characterisation with another seed agrees with it
    from colloc.experiments.unit_tables import bearing_errors
    from colloc.sim.rig import unit_bearing_table

    shipped = unit_bearing_table()
    assert shipped.sensor == "sim:unit-pipeline"
    for d in (3.0, 7.0):
        e = bearing_errors(d, 40, seed=11)
        assert e.size >= 36  # the unit measures (nearly) every placement
        assert float(np.std(e, ddof=1)) == pytest.approx(float(shipped.sigma_at(d)), rel=0.3)

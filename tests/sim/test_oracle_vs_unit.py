"""The oracle is a fast model of the unit, not another instrument: on the same placements, the
rendered-camera + tracker + servo + lidar pipeline and the oracle make errors of one size."""

import tomllib
from dataclasses import replace

import numpy as np
import pytest

from colloc.experiments.stationary import run_stationary
from colloc.sim.scenario import SCENARIO_DIR, parse


def _small_paper_stationary():
    """paper-stationary's hall, units and budget, on 12 of its positions (2-8 m)."""
    path = SCENARIO_DIR / "paper-stationary.toml"
    data = tomllib.loads(path.read_text())
    for u in data["unit"]:
        if u["id"] == 3:
            u["trajectory"]["grid"] = {"x_m": [2.0, 8.0, 4], "y_m": [0.5, 2.5, 3]}
    return parse(data, path)


def _errors(result):
    """Per observation within 8.3 m: range error, and the bearing error less each unit's
    constant (its mean, which the survey absorbs); per position and unit: the RMS error."""
    r = np.array([x for x in result["residuals"] if x[1] <= 8.3])
    bearing = np.concatenate([r[r[:, 0] == u, 3] - r[r[:, 0] == u, 3].mean()
                              for u in result["observers"]])
    rms = [e for p in result["positions"] for e in p["individual_error_m"] if e is not None]
    return r[:, 2], bearing, np.array(rms)


@pytest.fixture(scope="module")
def both():
    sc = _small_paper_stationary()
    sc = replace(sc, evaluation=replace(sc.evaluation, trials=6))
    return {mode: run_stationary(sc, seed=3, mode=mode) for mode in ("oracle", "unit")}


def test_every_position_is_measured_in_both_modes(both):
    for mode, res in both.items():
        assert res["summary"]["positions_measured"] == 12, mode


def test_oracle_and_unit_make_errors_of_one_size(both):
    (r_o, b_o, p_o), (r_u, b_u, p_u) = _errors(both["oracle"]), _errors(both["unit"])
    assert np.std(r_u) / np.std(r_o) == pytest.approx(1.0, abs=0.35)
    assert np.std(b_u) / np.std(b_o) == pytest.approx(1.0, abs=0.35)
    assert np.median(p_u) / np.median(p_o) == pytest.approx(1.0, abs=0.5)


def test_both_report_the_noise_they_make(both):
    for mode, res in both.items():
        s = res["summary"]
        assert 0.7 <= s["observation_nees_range"] <= 1.4, mode
        assert 0.7 <= s["observation_nees_bearing"] <= 1.4, mode
        assert 1.2 <= s["individual_nees_mean"] <= 3.0, mode

"""Eq. 1-7: exact values, a finite-difference Jacobian, Monte-Carlo NEES, bad input."""

import numpy as np
import pytest
from scipy.stats import chi2

from colloc.errors import EstimationError
from colloc.fusion.gaussian import measurement_from_samples, polar_to_position
from colloc.fusion.noise import NoiseTable


def test_eq6_exact_values():
    xy, cov = polar_to_position(2.0, np.pi / 2, 1e-4, 1e-6, [1.0, -1.0], np.pi / 2)
    # facing +y and looking 90 deg left: the target lies 2 m along -x
    np.testing.assert_allclose(xy, [-1.0, -1.0], atol=1e-12)
    # along -x the range error is in x, the bearing error (rho^2 var) in y
    np.testing.assert_allclose(cov, [[1e-4, 0.0], [0.0, 4.0 * 1e-6]], atol=1e-15)


def test_eq7_observer_terms_and_radius():
    s_cov = np.array([[0.01, 0.002], [0.002, 0.02]])
    xy, cov = polar_to_position(3.0, 0.0, 1e-4, 1e-6, [0.0, 0.0], 0.0, s_cov, 4e-6, 0.053)
    np.testing.assert_allclose(xy, [3.053, 0.0])
    expected = np.diag([1e-4, 3.053**2 * (1e-6 + 4e-6)]) + s_cov
    np.testing.assert_allclose(cov, expected, rtol=1e-12)


def test_jacobian_matches_finite_difference():
    rho, th, phi = 4.0, 0.7, -0.4
    h = 1e-6

    def f(r, a):
        return polar_to_position(r, a - phi, 1, 1, [0.5, 0.2], phi)[0]

    jac = np.column_stack([(f(rho + h, th + phi) - f(rho - h, th + phi)) / (2 * h),
                           (f(rho, th + phi + h) - f(rho, th + phi - h)) / (2 * h)])
    vr, vb = 3e-4, 2e-5
    _, cov = polar_to_position(rho, th, vr, vb, [0.5, 0.2], phi)
    np.testing.assert_allclose(cov, jac @ np.diag([vr, vb]) @ jac.T, rtol=1e-6)


def test_vectorised_matches_loop():
    rng = np.random.default_rng(3)
    r = rng.uniform(0.5, 8, 7)
    b = rng.uniform(-np.pi, np.pi, 7)
    s = rng.normal(size=(7, 2))
    phi = rng.uniform(-np.pi, np.pi, 7)
    xy, cov = polar_to_position(r, b, 1e-3, 1e-4, s, phi)
    assert xy.shape == (7, 2) and cov.shape == (7, 2, 2)
    for k in range(7):
        xk, ck = polar_to_position(r[k], b[k], 1e-3, 1e-4, s[k], phi[k])
        np.testing.assert_allclose(xy[k], xk)
        np.testing.assert_allclose(cov[k], ck)


def test_array_range_with_scalar_bearing_broadcasts():
    xy, cov = polar_to_position([1.0, 2.0], 0.0, 1e-4, 1e-6, [0.0, 0.0], 0.0)
    np.testing.assert_allclose(xy, [[1.0, 0.0], [2.0, 0.0]])
    np.testing.assert_allclose(cov[:, 1, 1], [1e-6, 4e-6])


def test_monte_carlo_nees_in_95_band():
    # 500 seeded trials, observer pose uncertain too: NEES sum ~ chi2(2 * 500)
    rng = np.random.default_rng(20260101)
    n = 500
    true_s, true_phi = np.array([1.0, 2.0]), 0.3
    target = np.array([5.0, 4.5])
    d = target - true_s
    true_r, true_b = np.hypot(*d), np.arctan2(d[1], d[0]) - true_phi
    vr, vb, vphi = 0.03**2, 0.01**2, 0.008**2
    s_cov = np.diag([0.02**2, 0.03**2])
    r = true_r + rng.normal(0, np.sqrt(vr), n)
    b = true_b + rng.normal(0, np.sqrt(vb), n)
    s = true_s + rng.multivariate_normal([0, 0], s_cov, n)
    phi = true_phi + rng.normal(0, np.sqrt(vphi), n)
    xy, cov = polar_to_position(r, b, vr, vb, s, phi, np.broadcast_to(s_cov, (n, 2, 2)), vphi)
    err = xy - target
    nees = np.einsum("ki,kij,kj->k", err, np.linalg.inv(cov), err)
    lo, hi = chi2.ppf([0.025, 0.975], 2 * n)
    assert lo <= nees.sum() <= hi


def test_measurement_from_samples_eq1_2():
    table = NoiseTable("range", np.array([1.0, 3.0]), np.array([0.01, 0.03]),
                       np.zeros(2), np.zeros(2, int))
    mean, var = measurement_from_samples([1.9, 2.0, 2.1, 2.0], table)
    assert mean == pytest.approx(2.0)
    assert var == pytest.approx(0.02**2 / 4)
    with pytest.raises(EstimationError):
        measurement_from_samples([], table)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"range_m": np.nan},
        {"range_m": -1.0},
        {"bearing_rad": np.inf},
        {"var_range_m2": 0.0},
        {"var_bearing_rad2": -1e-3},
        {"observer_xy": [0.0, 0.0, 0.0]},
        {"observer_var_phi_rad2": -1.0},
        {"observer_cov_xy": [[1.0, 0.5], [0.0, 1.0]]},
        {"observer_cov_xy": [[-1.0, 0.0], [0.0, 1.0]]},
        {"landmark_radius_m": -0.05},
        {"range_m": [1.0, 2.0, 3.0], "observer_xy": np.zeros((4, 2))},
        {"range_m": [1.0, 2.0], "observer_cov_xy": np.tile(np.eye(2), (3, 1, 1))},
    ],
)
def test_bad_input_raises(kwargs):
    args = dict(range_m=2.0, bearing_rad=0.1, var_range_m2=1e-4, var_bearing_rad2=1e-5,
                observer_xy=[0.0, 0.0], observer_phi_rad=0.0)
    args.update(kwargs)
    with pytest.raises(EstimationError):
        polar_to_position(**args)

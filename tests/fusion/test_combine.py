"""Eq. 8-9 and covariance intersection: exact values, Monte-Carlo NEES, bad input."""

import numpy as np
import pytest
from scipy.stats import chi2

from colloc.base.errors import EstimationError
from colloc.fusion.combine import covariance_intersection, information_fusion


def test_eq8_9_scalar_like_case():
    means = np.array([[1.0, 0.0], [3.0, 0.0]])
    covs = np.array([np.diag([1.0, 4.0]), np.diag([3.0, 4.0])])
    x, p = information_fusion(means, covs)
    # per axis: 1/(1/1 + 1/3) = 0.75, mean 0.75 (1/1 + 3/3) = 1.5; y: 2
    np.testing.assert_allclose(x, [1.5, 0.0])
    np.testing.assert_allclose(p, np.diag([0.75, 2.0]))


def test_single_estimate_is_identity():
    c = np.array([[2.0, 0.3], [0.3, 1.0]])
    x, p = information_fusion([[1.0, 2.0]], [c])
    np.testing.assert_allclose(x, [1.0, 2.0])
    np.testing.assert_allclose(p, c)


def test_monte_carlo_nees_eq8_9():
    rng = np.random.default_rng(11)
    truth = np.array([2.0, -1.0])
    covs = np.array([[[0.04, 0.01], [0.01, 0.02]], [[0.01, -0.004], [-0.004, 0.05]],
                     [[0.09, 0.0], [0.0, 0.01]]])
    n = 500
    total = 0.0
    for _ in range(n):
        means = np.array([rng.multivariate_normal(truth, c) for c in covs])
        x, p = information_fusion(means, covs)
        e = x - truth
        total += e @ np.linalg.solve(p, e)
    lo, hi = chi2.ppf([0.025, 0.975], 2 * n)
    assert lo <= total <= hi


def test_ci_weights_minimise_det_and_trace():
    covs = np.array([np.diag([1.0, 9.0]), np.diag([9.0, 1.0])])
    means = np.array([[0.0, 0.0], [1.0, 1.0]])
    for crit, fn in (("det", np.linalg.det), ("trace", np.trace)):
        x, p, w = covariance_intersection(means, covs, criterion=crit, return_weights=True)
        np.testing.assert_allclose(w, [0.5, 0.5], atol=1e-6)
        for a in np.linspace(0.05, 0.95, 19):
            pa = np.linalg.inv(a * np.linalg.inv(covs[0]) + (1 - a) * np.linalg.inv(covs[1]))
            assert fn(p) <= fn(pa) + 1e-9
        # P = 1.8 I; x = 0.9 diag(1/9, 1) [1, 1]
        np.testing.assert_allclose(x, [0.1, 0.9], atol=1e-6)


def test_ci_picks_the_dominant_estimate():
    # one estimate is better in every direction: CI keeps it alone
    covs = np.array([np.eye(2) * 0.1, np.eye(2) * 1.0])
    x, p, w = covariance_intersection([[1.0, 1.0], [5.0, 5.0]], covs, return_weights=True)
    np.testing.assert_allclose(w, [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(x, [1.0, 1.0], atol=1e-5)


def test_ci_three_inputs_on_simplex_and_consistent_when_correlated():
    # two fully correlated copies plus an independent one: eq. 8-9 is overconfident, CI is not
    rng = np.random.default_rng(5)
    truth = np.zeros(2)
    c1, c2 = np.diag([0.04, 0.01]), np.diag([0.01, 0.04])
    n, nees_if, nees_ci = 300, 0.0, 0.0
    for _ in range(n):
        shared = rng.multivariate_normal(truth, c1)
        means = np.array([shared, shared, rng.multivariate_normal(truth, c2)])
        covs = np.array([c1, c1, c2])
        x, p = information_fusion(means, covs)
        nees_if += x @ np.linalg.solve(p, x)
        xc, pc, w = covariance_intersection(means, covs, return_weights=True)
        assert w.min() >= 0 and w.sum() == pytest.approx(1.0)
        nees_ci += xc @ np.linalg.solve(pc, xc)
    assert nees_if / n > 2.3  # overconfident: chi2(2) mean is 2
    assert nees_ci / n < 2.0


@pytest.mark.parametrize(
    "means,covs",
    [
        ([[0.0, np.nan]], [np.eye(2)]),
        ([[0.0, 0.0]], [np.full((2, 2), np.inf)]),
        ([[0.0, 0.0]], [np.zeros((2, 2))]),
        ([[0.0, 0.0]], [[[1.0, 0.0], [0.5, 1.0]]]),
        ([[0.0, 0.0], [1.0, 1.0]], [np.eye(2)]),
        ([0.0, 0.0], [np.eye(2)]),
        (np.zeros((0, 2)), np.zeros((0, 2, 2))),
    ],
)
def test_bad_input_raises(means, covs):
    with pytest.raises(EstimationError):
        information_fusion(means, covs)
    with pytest.raises(EstimationError):
        covariance_intersection(means, covs)


def test_bad_criterion():
    with pytest.raises(EstimationError):
        covariance_intersection([[0.0, 0.0], [1.0, 0.0]], [np.eye(2)] * 2, criterion="max")


@pytest.mark.parametrize("crit,fn", [("det", np.linalg.det), ("trace", np.trace)])
def test_ci_three_inputs_beat_every_simplex_sample(crit, fn):
    rng = np.random.default_rng(9)
    covs = []
    for _ in range(3):
        a = rng.normal(size=(2, 2))
        covs.append(a @ a.T + 0.1 * np.eye(2))
    covs = np.array(covs)
    _, p, w = covariance_intersection(np.zeros((3, 2)), covs, criterion=crit,
                                      return_weights=True)
    info = np.linalg.inv(covs)
    for ws in rng.dirichlet(np.ones(3), 300):
        assert fn(p) <= fn(np.linalg.inv(np.tensordot(ws, info, axes=1))) * (1 + 1e-7)

"""Eq. 1-7: exact values, a finite-difference Jacobian, Monte-Carlo NEES, bad input."""

import numpy as np
import pytest
from scipy.stats import chi2

from colloc.base.errors import EstimationError
from colloc.base.noise import NoiseTable
from colloc.fusion.gaussian import ObserverPose, measurement_from_samples, polar_to_position


def test_eq6_exact_values():
    xy, cov = polar_to_position(2.0, np.pi / 2, var_range_m2=1e-4, var_bearing_rad2=1e-6,
                                observer=ObserverPose([1.0, -1.0], np.pi / 2))
    # facing +y and looking 90 deg left: the target lies 2 m along -x
    np.testing.assert_allclose(xy, [-1.0, -1.0], atol=1e-12)
    # along -x the range error is in x, the bearing error (rho^2 var) in y
    np.testing.assert_allclose(cov, [[1e-4, 0.0], [0.0, 4.0 * 1e-6]], atol=1e-15)


def test_eq7_observer_terms_and_radius():
    s_cov = np.array([[0.01, 0.002], [0.002, 0.02]])
    xy, cov = polar_to_position(3.0, 0.0, var_range_m2=1e-4, var_bearing_rad2=1e-6,
                                observer=ObserverPose([0.0, 0.0], 0.0, s_cov, 4e-6),
                                landmark_radius_m=0.053)
    np.testing.assert_allclose(xy, [3.053, 0.0])
    expected = np.diag([1e-4, 3.053**2 * (1e-6 + 4e-6)]) + s_cov
    np.testing.assert_allclose(cov, expected, rtol=1e-12)


def test_jacobian_matches_finite_difference():
    rho, th, phi = 4.0, 0.7, -0.4
    h = 1e-6

    def f(r, a):
        return polar_to_position(r, a - phi, var_range_m2=1, var_bearing_rad2=1,
                                 observer=ObserverPose([0.5, 0.2], phi))[0]

    jac = np.column_stack([(f(rho + h, th + phi) - f(rho - h, th + phi)) / (2 * h),
                           (f(rho, th + phi + h) - f(rho, th + phi - h)) / (2 * h)])
    vr, vb = 3e-4, 2e-5
    _, cov = polar_to_position(rho, th, var_range_m2=vr, var_bearing_rad2=vb,
                               observer=ObserverPose([0.5, 0.2], phi))
    np.testing.assert_allclose(cov, jac @ np.diag([vr, vb]) @ jac.T, rtol=1e-6)


def test_vectorised_matches_loop():
    rng = np.random.default_rng(3)
    r = rng.uniform(0.5, 8, 7)
    b = rng.uniform(-np.pi, np.pi, 7)
    s = rng.normal(size=(7, 2))
    phi = rng.uniform(-np.pi, np.pi, 7)
    xy, cov = polar_to_position(r, b, var_range_m2=1e-3, var_bearing_rad2=1e-4,
                                observer=ObserverPose(s, phi))
    assert xy.shape == (7, 2) and cov.shape == (7, 2, 2)
    for k in range(7):
        xk, ck = polar_to_position(r[k], b[k], var_range_m2=1e-3, var_bearing_rad2=1e-4,
                                   observer=ObserverPose(s[k], phi[k]))
        np.testing.assert_allclose(xy[k], xk)
        np.testing.assert_allclose(cov[k], ck)


def test_array_range_with_scalar_bearing_broadcasts():
    xy, cov = polar_to_position([1.0, 2.0], 0.0, var_range_m2=1e-4, var_bearing_rad2=1e-6,
                                observer=ObserverPose([0.0, 0.0], 0.0))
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
    xy, cov = polar_to_position(r, b, var_range_m2=vr, var_bearing_rad2=vb,
                                observer=ObserverPose(s, phi, np.broadcast_to(s_cov, (n, 2, 2)),
                                                      vphi))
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
        {"xy": [0.0, 0.0, 0.0]},
        {"xy": [np.nan, 0.0]},
        {"phi_rad": np.inf},
        {"var_phi_rad2": -1.0},
        {"cov_xy": [[1.0, 0.5], [0.0, 1.0]]},
        {"cov_xy": [[-1.0, 0.0], [0.0, 1.0]]},
        {"landmark_radius_m": -0.05},
        {"range_m": [1.0, 2.0, 3.0], "xy": np.zeros((4, 2))},
        {"range_m": [1.0, 2.0], "cov_xy": np.tile(np.eye(2), (3, 1, 1))},
    ],
)
def test_bad_input_raises(kwargs):
    args = dict(range_m=2.0, bearing_rad=0.1, var_range_m2=1e-4, var_bearing_rad2=1e-5)
    pose = dict(xy=[0.0, 0.0], phi_rad=0.0)
    for k, v in kwargs.items():
        (pose if k in ("xy", "phi_rad", "var_phi_rad2", "cov_xy") else args)[k] = v
    with pytest.raises(EstimationError):
        polar_to_position(observer=ObserverPose(**pose), **args)


# --- eq. 7 with the full 3x3 observer pose covariance (position-heading cross terms) ----------
def _pose_jacobian_fd(rho, th, pose, h=1e-6):
    """d xy / d (u, v, phi) by central differences."""
    cols = []
    for k in range(3):
        dp = np.zeros(3)
        dp[k] = h
        hi = polar_to_position(rho, th, var_range_m2=1, var_bearing_rad2=1,
                               observer=ObserverPose(pose[:2] + dp[:2], pose[2] + dp[2]))[0]
        lo = polar_to_position(rho, th, var_range_m2=1, var_bearing_rad2=1,
                               observer=ObserverPose(pose[:2] - dp[:2], pose[2] - dp[2]))[0]
        cols.append((hi - lo) / (2 * h))
    return np.column_stack(cols)


def test_full_pose_covariance_is_first_order_with_cross_terms():
    rng = np.random.default_rng(5)
    pose = np.array([0.5, -1.0, 0.9])
    a = rng.normal(size=(3, 3)) * np.array([0.03, 0.02, 0.01])
    p_s = a @ a.T  # correlated position and heading
    rho, th, vr, vb = 4.0, -0.6, 1e-4, 2e-6
    _, cov = polar_to_position(rho, th, var_range_m2=vr, var_bearing_rad2=vb,
                               observer=ObserverPose(pose[:2], pose[2], cov_pose=p_s))
    j_s = _pose_jacobian_fd(rho, th, pose)
    _, meas_only = polar_to_position(rho, th, var_range_m2=vr, var_bearing_rad2=vb,
                                     observer=ObserverPose(pose[:2], pose[2]))
    np.testing.assert_allclose(cov, j_s @ p_s @ j_s.T + meas_only, rtol=1e-7, atol=1e-14)
    # zero cross terms: exactly the paper's form (2x2 position + heading variance)
    blk = p_s.copy()
    blk[:2, 2] = blk[2, :2] = 0.0
    _, full = polar_to_position(rho, th, var_range_m2=vr, var_bearing_rad2=vb,
                                observer=ObserverPose(pose[:2], pose[2], cov_pose=blk))
    _, paper = polar_to_position(rho, th, var_range_m2=vr, var_bearing_rad2=vb,
                                 observer=ObserverPose(pose[:2], pose[2], blk[:2, :2], blk[2, 2]))
    np.testing.assert_allclose(full, paper, rtol=1e-12, atol=1e-16)
    # broadcasting over a batch of observers, each with its own pose covariance
    _, batch = polar_to_position(np.full(4, rho), th, var_range_m2=vr, var_bearing_rad2=vb,
                                 observer=ObserverPose(np.tile(pose[:2], (4, 1)), pose[2],
                                              cov_pose=np.stack([p_s, blk, p_s, blk])))
    np.testing.assert_allclose(batch[0], cov)
    np.testing.assert_allclose(batch[3], paper, rtol=1e-12, atol=1e-16)


@pytest.mark.parametrize("kwargs", [
    {"cov_pose": np.eye(3), "cov_xy": np.eye(2)},
    {"cov_pose": np.eye(3), "var_phi_rad2": 1e-4},
    {"cov_pose": np.eye(2)},
    {"cov_pose": np.diag([1.0, 1.0, -1.0])},
    {"cov_pose": [[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]},
    {"cov_pose": np.full((3, 3), np.nan)},
])
def test_bad_pose_covariance_raises(kwargs):
    with pytest.raises(EstimationError):
        polar_to_position(2.0, 0.1, var_range_m2=1e-4, var_bearing_rad2=1e-5,
                          observer=ObserverPose([0.0, 0.0], 0.0, **kwargs))


def test_observer_pose_covariance_that_does_not_broadcast_raises():
    with pytest.raises(EstimationError, match=r"ObserverPose.cov_pose does not broadcast"):
        polar_to_position([1.0, 2.0], 0.1, var_range_m2=1e-4, var_bearing_rad2=1e-5,
                          observer=ObserverPose([0.0, 0.0], 0.0,
                                                cov_pose=np.tile(np.eye(3), (3, 1, 1))))


def test_calibrated_observer_cross_range_sigma_matches_monte_carlo():
    """A unit calibrated on landmark positions ahead of it (colloc calibrate-pose) has its
    lateral position and heading strongly correlated: a heading error swings the points it
    saw, so the fit shifts the position to compensate. Monte-Carlo over whole calibrations:
    the full 3x3 form gives the cross-range sigma of a later fix within a few %, ahead of and
    behind the unit; the paper's form (cross terms dropped) is far off both ways."""
    from colloc.base.types import wrap_angle
    from colloc.fusion.calibrate import calibrate_pose

    true = np.array([1.0, 2.0, 0.3])
    vr, vb = 0.02**2, 0.004**2
    c, s = np.cos(true[2]), np.sin(true[2])
    ahead = np.array([[2.0, -0.6], [2.5, 0.0], [2.0, 0.6], [3.0, 0.8], [3.0, -0.8]])
    pts = true[:2] + ahead @ np.array([[c, s], [-s, c]])  # surveyed positions, world frame
    d = pts - true[:2]
    r_true = np.hypot(d[:, 0], d[:, 1])
    b_true = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - true[2])
    _, p_s = calibrate_pose(pts, r_true, b_true, var_range_m2=vr, var_bearing_rad2=vb)
    assert abs(p_s[1, 2]) / np.sqrt(p_s[1, 1] * p_s[2, 2]) > 0.5  # strongly correlated
    rng = np.random.default_rng(11)
    n = 1200
    poses = np.array([calibrate_pose(pts, r_true + rng.normal(0, np.sqrt(vr), 5),
                                     b_true + rng.normal(0, np.sqrt(vb), 5), var_range_m2=vr,
                                     var_bearing_rad2=vb)[0]
                      for _ in range(n)])
    for bearing, rho, full_lo, full_hi, paper_off in ((0.0, 5.0, 0.95, 1.05, 1.4),
                                                      (np.pi, 3.0, 0.95, 1.05, 1 / 1.25)):
        ang = true[2] + bearing
        tgt = true[:2] + rho * np.array([np.cos(ang), np.sin(ang)])
        xy, _ = polar_to_position(rho + rng.normal(0, np.sqrt(vr), n),
                                  bearing + rng.normal(0, np.sqrt(vb), n), var_range_m2=vr,
                                  var_bearing_rad2=vb,
                                  observer=ObserverPose(poses[:, :2], poses[:, 2]))
        across = np.array([-np.sin(ang), np.cos(ang)])
        mc = np.std((xy - tgt) @ across)
        _, full = polar_to_position(rho, bearing, var_range_m2=vr, var_bearing_rad2=vb,
                                    observer=ObserverPose(true[:2], true[2], cov_pose=p_s))
        _, paper = polar_to_position(rho, bearing, var_range_m2=vr, var_bearing_rad2=vb,
                                     observer=ObserverPose(true[:2], true[2], p_s[:2, :2],
                                                           p_s[2, 2]))
        assert full_lo < np.sqrt(across @ full @ across) / mc < full_hi, bearing
        ratio = np.sqrt(across @ paper @ across) / mc
        assert ratio > paper_off if paper_off > 1 else ratio < paper_off, (bearing, ratio)

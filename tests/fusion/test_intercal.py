"""Eq. 10-12 (corrected) and the inter-calibration convenience: exact values, Monte Carlo."""

import numpy as np
import pytest
from scipy.stats import chi2

from colloc.base.errors import EstimationError
from colloc.base.types import Observation, Pose2, PoseEstimate
from colloc.fusion import montecarlo as mc
from colloc.fusion.intercal import (
    fuse_mutual_range,
    fuse_orientations,
    intercalibrate,
    orientation_from_mutual,
)

VR, VB = 0.02**2, 0.008**2


def test_eq10_geometry_and_variance_sum():
    # i at the origin facing +x sees C straight ahead; C, facing +y, sees i at +90 deg (left)
    phi, var = orientation_from_mutual(0.0, 1e-4, theta_ic_rad=0.0, var_theta_ic_rad2=2e-4,
                                       theta_ci_rad=np.pi / 2, var_theta_ci_rad2=3e-4)
    assert phi == pytest.approx(np.pi / 2)
    assert var == pytest.approx(6e-4)


def test_eq10_vectorised_and_wrapped():
    phi, var = orientation_from_mutual(np.array([3.0, -3.0]), 0.0, theta_ic_rad=0.2,
                                       var_theta_ic_rad2=1e-4, theta_ci_rad=-0.1,
                                       var_theta_ci_rad2=1e-4)
    assert np.all(np.abs(phi) <= np.pi)
    np.testing.assert_allclose(np.cos(phi), np.cos(np.pi + np.array([3.0, -3.0]) + 0.3))
    np.testing.assert_allclose(var, 2e-4)


def test_fused_orientation_variance_is_reciprocal_of_sum():
    phi, var = fuse_orientations([0.1, 0.2], [1e-4, 3e-4])
    assert var == pytest.approx(1.0 / (1e4 + 1e4 / 3))
    assert phi == pytest.approx((0.1 * 1e4 + 0.2 * 1e4 / 3) / (1e4 + 1e4 / 3))


def test_fused_orientation_across_pi():
    phi, _ = fuse_orientations([np.pi - 0.05, -np.pi + 0.05], [1e-3, 1e-3])
    assert abs(abs(phi) - np.pi) < 1e-12


def test_eq11_12_uses_both_ranges():
    rho, var = fuse_mutual_range(5.0, 1e-4, rho_ji_m=5.3, var_ji_m2=3e-4)
    assert rho == pytest.approx((5.0 / 1e-4 + 5.3 / 3e-4) / (1 / 1e-4 + 1 / 3e-4))
    assert var == pytest.approx(1.0 / (1 / 1e-4 + 1 / 3e-4))
    r, v = fuse_mutual_range(np.array([1.0, 2.0]), 1e-2, rho_ji_m=np.array([1.0, 2.2]),
                             var_ji_m2=1e-2)
    np.testing.assert_allclose(r, [1.0, 2.1])
    np.testing.assert_allclose(v, [5e-3, 5e-3])


@pytest.mark.parametrize(
    "call",
    [
        lambda: fuse_mutual_range(-1.0, 1.0, rho_ji_m=1.0, var_ji_m2=1.0),
        lambda: fuse_mutual_range(1.0, 0.0, rho_ji_m=1.0, var_ji_m2=1.0),
        lambda: fuse_mutual_range(np.nan, 1.0, rho_ji_m=1.0, var_ji_m2=1.0),
        lambda: fuse_orientations([], []),
        lambda: fuse_orientations([0.1, 0.2], [1e-3]),
        lambda: fuse_orientations([0.1], [-1e-3]),
        lambda: orientation_from_mutual(0.0, -1.0, theta_ic_rad=0.0, var_theta_ic_rad2=1e-3,
                                        theta_ci_rad=0.0, var_theta_ci_rad2=1e-3),
        lambda: orientation_from_mutual(0.0, 0.0, theta_ic_rad=np.inf, var_theta_ic_rad2=1e-3,
                                        theta_ci_rad=0.0, var_theta_ci_rad2=1e-3),
        lambda: orientation_from_mutual(0.0, 0.0, theta_ic_rad=0.0, var_theta_ic_rad2=0.0,
                                        theta_ci_rad=0.0, var_theta_ci_rad2=1e-3),
    ],
)
def test_bad_input(call):
    with pytest.raises(EstimationError):
        call()


def _scene(seed):
    rng = np.random.default_rng(seed)
    p = mc.random_poses(rng, 4, side_m=8.0, min_sep_m=1.5)
    return rng, {k + 1: p[k] for k in range(4)}


def test_intercalibrate_unrefined_and_refined_agree_on_noise_free_data():
    _, poses = _scene(1)
    obs = mc.observe(np.random.default_rng(0), poses, mc.all_pairs(poses), var_range_m2=1e-18,
                     var_bearing_rad2=1e-18)
    obs = [Observation(o.observer_id, o.target_id, 7, o.range_m, o.bearing_rad, VR, VB)
           for o in obs]
    known = {u: PoseEstimate(u, 0, Pose2(*poses[u]), np.diag([1e-4, 1e-4, 1e-5]))
             for u in (1, 2, 3)}
    for refine in (False, True):
        est = intercalibrate(4, obs, known, refine=refine)
        assert est.unit_id == 4 and est.t_us == 7
        np.testing.assert_allclose(mc.pose_error(est.pose.as_array(), poses[4]), 0, atol=1e-7)
        assert np.all(np.linalg.eigvalsh(est.cov) > 0)


def test_intercalibrate_monte_carlo_nees():
    rng, poses = _scene(2)
    pairs = [p for p in mc.all_pairs(poses) if 4 in p]
    k_cov = np.diag([0.01**2, 0.01**2, 0.005**2])
    trials, nees = 400, 0.0
    for _ in range(trials):
        known = {u: mc.noisy_anchor(rng, u, poses[u], cov=k_cov) for u in (1, 2, 3)}
        est = intercalibrate(4, mc.observe(rng, poses, pairs, var_range_m2=VR, var_bearing_rad2=VB),
                             known)
        e = mc.pose_error(est.pose.as_array(), poses[4])
        nees += e @ np.linalg.solve(est.cov, e)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * trials)
    assert lo <= nees <= hi


def test_intercalibrate_errors():
    _, poses = _scene(3)
    obs = mc.observe(np.random.default_rng(0), poses, [(1, 2), (2, 1)], var_range_m2=VR,
                     var_bearing_rad2=VB)
    known = {1: PoseEstimate(1, 0, Pose2(*poses[1]), np.zeros((3, 3)))}
    with pytest.raises(EstimationError):
        intercalibrate(4, obs, known)  # nothing links unit 4 to unit 1
    with pytest.raises(EstimationError):
        intercalibrate(1, obs, known)  # already known
    only_in = mc.observe(np.random.default_rng(0), poses, [(1, 2)], var_range_m2=VR,
                         var_bearing_rad2=VB)
    with pytest.raises(EstimationError):
        intercalibrate(2, only_in, known, refine=False)  # no mutual pair for eq. 10

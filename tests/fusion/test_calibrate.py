"""Unit pose calibration (Taylor-series / Gauss-Newton): exactness, NEES, refusals."""

import numpy as np
import pytest
from scipy.stats import chi2

from colloc.base.errors import EstimationError
from colloc.base.types import wrap_angle
from colloc.fusion.calibrate import CalibrationOptions, calibrate_pose

TRUE = np.array([1.5, -0.5, 0.7])
GRID = np.array([[3.0, 1.0], [4.0, 3.0], [2.0, 4.0], [0.0, 3.5], [5.0, 0.0]])
VR, VB = 0.02**2, 0.01**2


def _measure(pose, pts, rng=None, radius=0.0):
    d = pts - pose[:2]
    r = np.hypot(d[:, 0], d[:, 1]) - radius
    b = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - pose[2])
    if rng is not None:
        r = r + rng.normal(0, np.sqrt(VR), len(r))
        b = b + rng.normal(0, np.sqrt(VB), len(b))
    return r, b


def test_noise_free_recovery_and_radius():
    r, b = _measure(TRUE, GRID, radius=0.053)
    pose, cov = calibrate_pose(GRID, r, b, var_range_m2=VR, var_bearing_rad2=VB,
                               options=CalibrationOptions(landmark_radius_m=0.053))
    np.testing.assert_allclose(pose, TRUE, atol=1e-9)
    assert cov.shape == (3, 3) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_converges_from_a_poor_initial_guess():
    r, b = _measure(TRUE, GRID)
    pose, _ = calibrate_pose(GRID, r, b, var_range_m2=VR, var_bearing_rad2=VB,
                             initial=[0.0, 0.0, 0.0])
    np.testing.assert_allclose(pose, TRUE, atol=1e-8)


def test_covariance_is_inverse_information():
    r, b = _measure(TRUE, GRID)
    _, cov = calibrate_pose(GRID, r, b, var_range_m2=VR, var_bearing_rad2=VB)
    d = GRID - TRUE[:2]
    q = np.sum(d * d, axis=1)
    jr = np.column_stack([-d[:, 0], -d[:, 1], np.zeros(5)]) / np.sqrt(q)[:, None]
    jb = np.column_stack([d[:, 1] / q, -d[:, 0] / q, -np.ones(5)])
    info = jr.T @ jr / VR + jb.T @ jb / VB
    np.testing.assert_allclose(cov, np.linalg.inv(info), rtol=1e-6)


def test_monte_carlo_nees_in_95_band():
    rng = np.random.default_rng(42)
    trials, total = 500, 0.0
    for _ in range(trials):
        r, b = _measure(TRUE, GRID, rng)
        pose, cov = calibrate_pose(GRID, r, b, var_range_m2=VR, var_bearing_rad2=VB)
        e = pose - TRUE
        e[2] = wrap_angle(e[2])
        total += e @ np.linalg.solve(cov, e)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * trials)
    assert lo <= total <= hi


def test_too_few_points_and_degenerate_geometry():
    r, b = _measure(TRUE, GRID)
    with pytest.raises(EstimationError, match=">= 2"):
        calibrate_pose(GRID[:1], r[:1], b[:1], var_range_m2=VR, var_bearing_rad2=VB)
    # the landmark never moved: the unit could be anywhere on a circle around it
    same = np.repeat(GRID[:1], 4, axis=0)
    r1, b1 = _measure(TRUE, same)
    with pytest.raises(EstimationError, match="ill-conditioned"):
        calibrate_pose(same, r1, b1, var_range_m2=VR, var_bearing_rad2=VB)
    # moved by a millimetre: still refused
    near = same + np.array([[0, 0], [1e-3, 0], [0, 1e-3], [1e-3, 1e-3]])
    r2, b2 = _measure(TRUE, near)
    with pytest.raises(EstimationError, match="ill-conditioned"):
        calibrate_pose(near, r2, b2, var_range_m2=VR, var_bearing_rad2=VB,
                       options=CalibrationOptions(max_condition=1e5))


@pytest.mark.parametrize(
    "mutate",
    [
        lambda a: a.update(range_m=np.r_[np.nan, a["range_m"][1:]]),
        lambda a: a.update(range_m=-a["range_m"]),
        lambda a: a.update(var_range_m2=0.0),
        lambda a: a.update(var_bearing_rad2=-1.0),
        lambda a: a.update(landmark_xy=a["landmark_xy"][:, :1]),
        lambda a: a.update(bearing_rad=a["bearing_rad"][:3]),
        lambda a: a.update(initial=[0.0, 0.0]),
    ],
)
def test_bad_input(mutate):
    r, b = _measure(TRUE, GRID)
    args = dict(landmark_xy=GRID, range_m=r, bearing_rad=b, var_range_m2=VR, var_bearing_rad2=VB)
    mutate(args)
    with pytest.raises(EstimationError):
        calibrate_pose(**args)


@pytest.mark.parametrize("radius_m", [-0.01, np.nan, np.inf])
def test_bad_landmark_radius(radius_m):
    with pytest.raises(EstimationError, match="landmark_radius_m"):
        CalibrationOptions(landmark_radius_m=radius_m)

"""Unit pose calibration: the paper's "Taylor-series estimation" (Foy 1976, paper VI).

A landmark is placed at K known positions; the unit measures range and bearing to each. The
unit's pose (u, v, phi) is the weighted least-squares fit, found by Gauss-Newton (with
Levenberg damping) from a closed-form start (2-D rigid alignment of the measured points onto
the known ones); its covariance is (J^T W J)^-1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colloc.base.errors import EstimationError
from colloc.base.types import wrap_angle

DEFAULT_MAX_CONDITION = 1e8


@dataclass(frozen=True)
class CalibrationOptions:
    """How ``calibrate_pose`` reads its measurements and fits.

    landmark_radius_m : added to the ranges when they were read on the landmark's surface
        (0: centre to centre); finite and >= 0
    max_condition : refuse geometry whose (Jacobi-scaled) information matrix has a larger
        condition number
    max_iterations : Gauss-Newton's iteration cap
    """

    landmark_radius_m: float = 0.0
    max_condition: float = DEFAULT_MAX_CONDITION
    max_iterations: int = 50

    def __post_init__(self):
        if not (np.isfinite(self.landmark_radius_m) and self.landmark_radius_m >= 0.0):
            raise EstimationError("landmark_radius_m must be finite and >= 0")


@dataclass(frozen=True)
class _Sightings:
    """Validated measurements of the landmark at K known positions."""

    landmark_xy: np.ndarray  # (K, 2)
    range_m: np.ndarray  # (K,) centre to centre
    bearing_rad: np.ndarray  # (K,)
    sigma_range_m: np.ndarray  # (K,)
    sigma_bearing_rad: np.ndarray  # (K,)


def _inputs(landmark_xy, range_m, bearing_rad, *, var_range_m2, var_bearing_rad2):
    p = np.asarray(landmark_xy, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise EstimationError(f"landmark_xy must have shape (K, 2), got {p.shape}")
    k = p.shape[0]
    try:
        r = np.broadcast_to(np.asarray(range_m, dtype=float), (k,))
        b = np.broadcast_to(np.asarray(bearing_rad, dtype=float), (k,))
        vr = np.broadcast_to(np.asarray(var_range_m2, dtype=float), (k,))
        vb = np.broadcast_to(np.asarray(var_bearing_rad2, dtype=float), (k,))
    except ValueError as exc:
        raise EstimationError(f"measurements must have shape (K,) = ({k},): {exc}") from exc
    if np.ndim(range_m) != 1 or np.ndim(bearing_rad) != 1:
        raise EstimationError("range_m and bearing_rad must be 1-D arrays of length K")
    for name, a in (("landmark_xy", p), ("range_m", r), ("bearing_rad", b),
                    ("var_range_m2", vr), ("var_bearing_rad2", vb)):
        if not np.all(np.isfinite(a)):
            raise EstimationError(f"{name} holds a non-finite value")
    if np.any(r < 0.0):
        raise EstimationError("range_m must be >= 0")
    if np.any(vr <= 0.0) or np.any(vb <= 0.0):
        raise EstimationError("variances must be > 0")
    if k < 2:
        raise EstimationError(
            f"calibration needs the landmark at >= 2 known positions (3 unknowns), got {k}"
        )
    return p, r, b, vr, vb


def _closed_form(p, r, b, *, w):
    """Rigid 2-D alignment of the unit-frame points r (cos b, sin b) onto p (weights w)."""
    q = r[:, None] * np.column_stack([np.cos(b), np.sin(b)])
    pc = p - np.average(p, axis=0, weights=w)
    qc = q - np.average(q, axis=0, weights=w)
    # rotation angle maximising sum w <pc, R qc>
    phi = np.arctan2(np.sum(w * (qc[:, 0] * pc[:, 1] - qc[:, 1] * pc[:, 0])),
                     np.sum(w * (qc[:, 0] * pc[:, 0] + qc[:, 1] * pc[:, 1])))
    rot = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    s = np.average(p, axis=0, weights=w) - rot @ np.average(q, axis=0, weights=w)
    return np.array([s[0], s[1], phi])


def _residuals(x, seen: _Sightings):
    """Whitened residuals (2K,) and their Jacobian (2K, 3) at pose ``x``."""
    p, r, b = seen.landmark_xy, seen.range_m, seen.bearing_rad
    sr, sb = seen.sigma_range_m, seen.sigma_bearing_rad
    d = p - x[:2]
    q = np.maximum(np.sum(d * d, axis=1), 1e-18)
    rh = np.sqrt(q)
    e = np.concatenate([(rh - r) / sr, wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - x[2] - b) / sb])
    # d range / d (u, v, phi) and d bearing / d (u, v, phi)
    j_r = np.column_stack([-d[:, 0] / rh, -d[:, 1] / rh, np.zeros_like(rh)]) / sr[:, None]
    j_b = np.column_stack([d[:, 1] / q, -d[:, 0] / q, -np.ones_like(rh)]) / sb[:, None]
    return e, np.vstack([j_r, j_b])


def _start(initial, seen: _Sightings, weights: np.ndarray) -> np.ndarray:
    """The caller's (u, v, phi), else the closed-form rigid alignment."""
    if initial is None:
        return _closed_form(seen.landmark_xy, seen.range_m, seen.bearing_rad, w=weights)
    x = np.asarray(initial, dtype=float)
    if x.shape != (3,) or not np.all(np.isfinite(x)):
        raise EstimationError("initial must be 3 finite numbers (u, v, phi)")
    return x


def _gauss_newton(x: np.ndarray, seen: _Sightings, max_iterations: int):
    """Levenberg-damped Gauss-Newton from ``x``; (pose, Jacobian at the pose)."""
    e, jac = _residuals(x, seen)
    cost, lam = float(e @ e), 1e-6
    for _ in range(max_iterations):
        h = jac.T @ jac
        step = -np.linalg.lstsq(h + lam * np.diag(np.diag(h)), jac.T @ e, rcond=None)[0]
        trial = x + step
        trial[2] = wrap_angle(trial[2])
        e_t, j_t = _residuals(trial, seen)
        c_t = float(e_t @ e_t)
        if c_t <= cost:
            done = np.max(np.abs(step)) < 1e-12 or cost - c_t <= 1e-14 * max(cost, 1e-30)
            x, e, jac, cost, lam = trial, e_t, j_t, c_t, max(lam * 0.1, 1e-12)
            if done:
                break
        else:
            lam *= 10.0
            if lam > 1e10:
                break
    return x, jac


def _covariance(jac: np.ndarray, max_condition: float) -> np.ndarray:
    """(J^T W J)^-1, refusing geometry that does not (or barely) constrain the pose."""
    h = jac.T @ jac
    d = np.sqrt(np.diag(h))
    if np.any(d <= 0.0):
        raise EstimationError("calibration geometry does not constrain the pose")
    # Jacobi scaling makes the test independent of metres vs radians
    cond = np.linalg.cond(h / np.outer(d, d))
    if not np.isfinite(cond) or cond > max_condition:
        raise EstimationError(
            f"calibration geometry is ill-conditioned (condition number {cond:.3g} > "
            f"{max_condition:.3g}): spread the landmark positions out"
        )
    cov = np.linalg.inv(h)
    return 0.5 * (cov + cov.T)


def calibrate_pose(
    landmark_xy,
    range_m,
    bearing_rad,
    *,
    var_range_m2,
    var_bearing_rad2,
    initial=None,
    options: CalibrationOptions | None = None,
):
    """Unit pose from range/bearing to a landmark at K known positions.

    Parameters
    ----------
    landmark_xy : array_like, shape (K, 2)
        Known landmark positions (m), K >= 2.
    range_m, bearing_rad : array_like, shape (K,)
        Measured range (centre to centre unless ``options.landmark_radius_m`` > 0) and
        bearing relative to the unit's heading.
    var_range_m2, var_bearing_rad2 : float or array_like, shape (K,)
        Measurement variances, > 0.
    initial : array_like, shape (3,), optional
        Starting (u, v, phi); default the closed-form rigid alignment.
    options : CalibrationOptions, optional
        Landmark radius, the condition number refused, the iteration cap.

    Returns
    -------
    pose : ndarray, shape (3,)
        (u_m, v_m, phi_rad), phi wrapped to (-pi, pi].
    cov : ndarray, shape (3, 3)
        (J^T W J)^-1 at the solution.

    Raises
    ------
    EstimationError
        Fewer than two positions, ill-conditioned geometry, or bad input.
    """
    opts = options or CalibrationOptions()
    p, r, b, vr, vb = _inputs(landmark_xy, range_m, bearing_rad, var_range_m2=var_range_m2,
                              var_bearing_rad2=var_bearing_rad2)
    seen = _Sightings(p, r + opts.landmark_radius_m, b, np.sqrt(vr), np.sqrt(vb))
    x, jac = _gauss_newton(_start(initial, seen, 1.0 / vr), seen, opts.max_iterations)
    return x, _covariance(jac, opts.max_condition)

"""The paper's single-observer estimators (eq. 1-7): a range/bearing to a position Gaussian.

Everything here is a pure, vectorised function of numpy arrays: leading dimensions broadcast,
so one call converts a whole batch of observations.
"""

from __future__ import annotations

import numpy as np

from colloc.errors import EstimationError
from colloc.fusion.noise import NoiseTable


def _finite(name: str, a: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(a)):
        raise EstimationError(f"{name} holds a non-finite value")
    return a


def _positive(name: str, a: np.ndarray) -> np.ndarray:
    _finite(name, a)
    if np.any(a <= 0.0):
        raise EstimationError(f"{name} must be > 0")
    return a


def measurement_from_samples(samples, table: NoiseTable) -> tuple[float, float]:
    """Eq. 1-2: mean of N repeated readings and the variance of that mean.

    Parameters
    ----------
    samples : array_like, shape (N,)
        Repeated readings of one quantity (metres for range, radians for bearing).
    table : NoiseTable
        Characterisation table giving sigma_m at the mean (Figs. 5-6).

    Returns
    -------
    mean : float
    var : float
        sigma_m(mean)^2 / N, in the square of the samples' unit.
    """
    try:
        return table.mean_and_variance(samples)
    except ValueError as exc:
        raise EstimationError(str(exc)) from exc


def polar_to_position(
    range_m,
    bearing_rad,
    var_range_m2,
    var_bearing_rad2,
    observer_xy,
    observer_phi_rad,
    observer_cov_xy=None,
    observer_var_phi_rad2=0.0,
    landmark_radius_m: float = 0.0,
):
    """Eq. 3-7: a target's position and first-order covariance from one observer.

    Parameters
    ----------
    range_m : array_like, shape (...)
        Measured range. Centre to centre, unless ``landmark_radius_m`` > 0 says it was read
        on the landmark's surface (the radius is then added, paper V.A).
    bearing_rad : array_like, shape (...)
        Bearing, counter-clockwise from the observer's heading.
    var_range_m2, var_bearing_rad2 : array_like, shape (...)
        Measurement variances, > 0.
    observer_xy : array_like, shape (..., 2)
        Observer position (u, v) in metres.
    observer_phi_rad : array_like, shape (...)
        Observer heading phi.
    observer_cov_xy : array_like, shape (..., 2, 2), optional
        Covariance Sigma_s of the observer position (m^2); None for a known position.
    observer_var_phi_rad2 : array_like, shape (...), optional
        Variance of the observer heading, >= 0.
    landmark_radius_m : float
        Landmark cylinder radius added to the range (0.053 m in the paper).

    Returns
    -------
    xy : ndarray, shape (..., 2)
        Target position in metres (eq. 6).
    cov : ndarray, shape (..., 2, 2)
        Its covariance in m^2 (eq. 7).
    """
    rng = _finite("range_m", np.asarray(range_m, dtype=float))
    brg = _finite("bearing_rad", np.asarray(bearing_rad, dtype=float))
    var_r = _positive("var_range_m2", np.asarray(var_range_m2, dtype=float))
    var_b = _positive("var_bearing_rad2", np.asarray(var_bearing_rad2, dtype=float))
    s = _finite("observer_xy", np.asarray(observer_xy, dtype=float))
    phi = _finite("observer_phi_rad", np.asarray(observer_phi_rad, dtype=float))
    var_phi = _finite("observer_var_phi_rad2", np.asarray(observer_var_phi_rad2, dtype=float))
    radius = float(landmark_radius_m)
    if not np.isfinite(radius) or radius < 0.0:
        raise EstimationError(f"landmark_radius_m must be finite and >= 0, got {radius}")
    if np.any(rng < 0.0):
        raise EstimationError("range_m must be >= 0")
    if np.any(var_phi < 0.0):
        raise EstimationError("observer_var_phi_rad2 must be >= 0")
    if s.shape[-1:] != (2,):
        raise EstimationError(f"observer_xy must have shape (..., 2), got {s.shape}")

    try:
        np.broadcast_shapes(rng.shape, brg.shape, var_r.shape, var_b.shape, s.shape[:-1],
                            phi.shape, var_phi.shape)
    except ValueError as exc:
        raise EstimationError(f"input shapes do not broadcast: {exc}") from exc
    # paper V.A: the lidar reads the cylinder's surface; its axis lies one radius further
    rho = rng + radius
    ang = brg + phi
    rho, ang = np.broadcast_arrays(rho, ang)
    c, sn = np.cos(ang), np.sin(ang)
    # eq. 6: x = rho cos(phi + theta) + u, y = rho sin(phi + theta) + v
    xy = s + rho[..., None] * np.stack([c, sn], axis=-1)
    # J_g of eq. 7, (..., 2, 2): columns d/d rho and d/d (phi + theta)
    jac = np.stack(
        [np.stack([c, -rho * sn], axis=-1), np.stack([sn, rho * c], axis=-1)], axis=-2
    )
    var_ang = var_b + var_phi
    # eq. 7: Sigma = J diag(var_rho, var_theta + var_phi) J^T + Sigma_s
    cov = (jac[..., :, 0, None] * jac[..., None, :, 0]) * np.asarray(var_r)[..., None, None]
    cov = cov + (jac[..., :, 1, None] * jac[..., None, :, 1]) * np.asarray(var_ang)[..., None, None]
    if observer_cov_xy is not None:
        sig = _finite("observer_cov_xy", np.asarray(observer_cov_xy, dtype=float))
        if sig.shape[-2:] != (2, 2):
            raise EstimationError(f"observer_cov_xy must have shape (..., 2, 2), got {sig.shape}")
        if np.any(np.abs(sig - np.swapaxes(sig, -1, -2)) > 1e-9 * (1.0 + np.abs(sig))):
            raise EstimationError("observer_cov_xy must be symmetric")
        if np.any(np.linalg.eigvalsh(sig) < -1e-12):
            raise EstimationError("observer_cov_xy must be positive semi-definite")
        try:
            cov = cov + sig
        except ValueError as exc:
            raise EstimationError(f"observer_cov_xy does not broadcast: {exc}") from exc
    lead = np.broadcast_shapes(xy.shape[:-1], cov.shape[:-2])
    return (
        np.array(np.broadcast_to(xy, lead + (2,))),
        np.array(np.broadcast_to(cov, lead + (2, 2))),
    )

"""The paper's single-observer estimators (eq. 1-7): a range/bearing to a position Gaussian.

Everything here is a pure, vectorised function of numpy arrays: leading dimensions broadcast,
so one call converts a whole batch of observations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colloc.base.errors import EstimationError
from colloc.base.noise import NoiseTable


def _finite(name: str, a: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(a)):
        raise EstimationError(f"{name} holds a non-finite value")
    return a


def _positive(name: str, a: np.ndarray) -> np.ndarray:
    _finite(name, a)
    if np.any(a <= 0.0):
        raise EstimationError(f"{name} must be > 0")
    return a


def _covariance(name: str, a, d: int) -> np.ndarray:
    """A finite, symmetric, positive semi-definite (..., d, d) array, or EstimationError."""
    sig = _finite(name, np.asarray(a, dtype=float))
    if sig.shape[-2:] != (d, d):
        raise EstimationError(f"{name} must have shape (..., {d}, {d}), got {sig.shape}")
    if np.any(np.abs(sig - np.swapaxes(sig, -1, -2)) > 1e-9 * (1.0 + np.abs(sig))):
        raise EstimationError(f"{name} must be symmetric")
    # relative tolerance: a calibrated pose's cov mixes m^2 and rad^2 scales
    scale = np.max(np.abs(sig), axis=(-1, -2), keepdims=True)[..., 0]
    if np.any(np.linalg.eigvalsh(sig) < -1e-12 - 1e-9 * scale):
        raise EstimationError(f"{name} must be positive semi-definite")
    return sig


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


@dataclass(frozen=True, eq=False)
class ObserverPose:
    """The observer's pose s = (u, v), phi for eq. 6-7 and its uncertainty, validated.

    The uncertainty is given either the paper's way (``cov_xy`` 2x2 plus ``var_phi_rad2``:
    position and heading independent) or as the full 3x3 pose covariance ``cov_pose`` over
    (u, v, phi), cross terms included. A pose calibrated from landmarks (``calibrate_pose``)
    has strong position-heading correlation; dropping it makes the cross-range sigma too large
    ahead of the unit and too small behind it. Fields are stored as float arrays; leading
    dimensions broadcast with the measurement's (a batch of observers).

    Parameters
    ----------
    xy : array_like, shape (..., 2)
        Observer position (u, v) in metres.
    phi_rad : array_like, shape (...)
        Observer heading phi.
    cov_xy : array_like, shape (..., 2, 2), optional
        Covariance Sigma_s of the observer position (m^2); None for a known position.
    var_phi_rad2 : array_like, shape (...), optional
        Variance of the observer heading, >= 0.
    cov_pose : array_like, shape (..., 3, 3), optional
        Full covariance P_s of the observer pose (u_m, v_m, phi_rad), in m^2, m rad, rad^2;
        then Sigma = J_s P_s J_s^T + J_r diag(var_rho, var_theta) J_r^T. Excludes ``cov_xy``
        and a non-zero ``var_phi_rad2`` (the paper's form is its special case with zero cross
        terms).
    """

    xy: np.ndarray
    phi_rad: np.ndarray
    cov_xy: np.ndarray | None = None
    var_phi_rad2: np.ndarray = 0.0
    cov_pose: np.ndarray | None = None

    def __post_init__(self):
        xy = _finite("ObserverPose.xy", np.asarray(self.xy, dtype=float))
        phi = _finite("ObserverPose.phi_rad", np.asarray(self.phi_rad, dtype=float))
        var_phi = _finite("ObserverPose.var_phi_rad2", np.asarray(self.var_phi_rad2, dtype=float))
        if np.any(var_phi < 0.0):
            raise EstimationError("ObserverPose.var_phi_rad2 must be >= 0")
        if xy.shape[-1:] != (2,):
            raise EstimationError(f"ObserverPose.xy must have shape (..., 2), got {xy.shape}")
        cov_pose = None
        if self.cov_pose is not None:
            if self.cov_xy is not None or np.any(var_phi != 0.0):
                raise EstimationError("ObserverPose: give cov_pose (3x3) or cov_xy and "
                                      "var_phi_rad2 (the paper's form), not both")
            cov_pose = _covariance("ObserverPose.cov_pose", self.cov_pose, 3)
        cov_xy = None if self.cov_xy is None else _covariance("ObserverPose.cov_xy", self.cov_xy, 2)
        for name, value in (("xy", xy), ("phi_rad", phi), ("var_phi_rad2", var_phi),
                            ("cov_xy", cov_xy), ("cov_pose", cov_pose)):
            object.__setattr__(self, name, value)


def polar_to_position(range_m, bearing_rad, *, var_range_m2, var_bearing_rad2,
                      observer: ObserverPose, landmark_radius_m: float = 0.0):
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
    observer : ObserverPose
        The observer's pose and its covariance (the paper's form or the full 3x3).
    landmark_radius_m : float
        Landmark cylinder radius added to the range (0.053 m in the paper).

    Returns
    -------
    xy : ndarray, shape (..., 2)
        Target position in metres (eq. 6).
    cov : ndarray, shape (..., 2, 2)
        Its covariance in m^2 (eq. 7).
    """
    rng, brg, var_r, var_b = _measurement(range_m, bearing_rad, var_range_m2=var_range_m2,
                                          var_bearing_rad2=var_bearing_rad2)
    radius = float(landmark_radius_m)
    if not np.isfinite(radius) or radius < 0.0:
        raise EstimationError(f"landmark_radius_m must be finite and >= 0, got {radius}")
    s, phi, var_phi = observer.xy, observer.phi_rad, observer.var_phi_rad2
    try:
        np.broadcast_shapes(rng.shape, brg.shape, var_r.shape, var_b.shape, s.shape[:-1],
                            phi.shape, var_phi.shape)
    except ValueError as exc:
        raise EstimationError(f"input shapes do not broadcast: {exc}") from exc
    # paper V.A: the lidar reads the cylinder's surface; its axis lies one radius further
    xy, jac = _eq6(rng + radius, brg + phi, s)
    # eq. 7: Sigma = J diag(var_rho, var_theta + var_phi) J^T + Sigma_s
    cov = (jac[..., :, 0, None] * jac[..., None, :, 0]) * np.asarray(var_r)[..., None, None]
    var_ang = var_b + var_phi
    cov = cov + (jac[..., :, 1, None] * jac[..., None, :, 1]) * np.asarray(var_ang)[..., None, None]
    cov = _add_observer_cov(cov, jac, observer)
    lead = np.broadcast_shapes(xy.shape[:-1], cov.shape[:-2])
    return (
        np.array(np.broadcast_to(xy, lead + (2,))),
        np.array(np.broadcast_to(cov, lead + (2, 2))),
    )


def _measurement(range_m, bearing_rad, *, var_range_m2, var_bearing_rad2):
    """The measurement as float arrays: finite, range >= 0, variances > 0."""
    rng = _finite("range_m", np.asarray(range_m, dtype=float))
    brg = _finite("bearing_rad", np.asarray(bearing_rad, dtype=float))
    var_r = _positive("var_range_m2", np.asarray(var_range_m2, dtype=float))
    var_b = _positive("var_bearing_rad2", np.asarray(var_bearing_rad2, dtype=float))
    if np.any(rng < 0.0):
        raise EstimationError("range_m must be >= 0")
    return rng, brg, var_r, var_b


def _eq6(rho, ang, s):
    """Eq. 6 at range ``rho`` and world angle ``ang`` = phi + theta from the observer at ``s``:
    the position (..., 2) and J_g of eq. 7 (..., 2, 2), columns d/d rho and d/d ang."""
    rho, ang = np.broadcast_arrays(rho, ang)
    c, sn = np.cos(ang), np.sin(ang)
    # eq. 6: x = rho cos(phi + theta) + u, y = rho sin(phi + theta) + v
    xy = s + rho[..., None] * np.stack([c, sn], axis=-1)
    jac = np.stack(
        [np.stack([c, -rho * sn], axis=-1), np.stack([sn, rho * c], axis=-1)], axis=-2
    )
    return xy, jac


def _add_observer_cov(cov, jac, observer: ObserverPose):
    """Eq. 7's observer terms: + Sigma_s (the paper's form; its heading variance is already in
    the bearing term) or + J_s P_s J_s^T (the full pose covariance)."""
    if observer.cov_xy is not None:
        try:
            cov = cov + observer.cov_xy
        except ValueError as exc:
            raise EstimationError(f"ObserverPose.cov_xy does not broadcast: {exc}") from exc
    if observer.cov_pose is not None:
        # J_s = d x / d (u, v, phi) = [I | J_g[:, 1]]: the heading column is the bearing one
        j_s = np.concatenate([np.broadcast_to(np.eye(2), jac.shape), jac[..., 1:]], axis=-1)
        try:
            cov = cov + j_s @ observer.cov_pose @ np.swapaxes(j_s, -1, -2)
        except ValueError as exc:
            raise EstimationError(f"ObserverPose.cov_pose does not broadcast: {exc}") from exc
    return cov

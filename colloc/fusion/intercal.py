"""Collaborative inter-calibration (paper V.B, eq. 10-12, corrected: docs/architecture.md).

A unit C of unknown pose and R units of known pose observe each other. C's position comes from
the known units' observations of it (eq. 6-9), its heading from each mutual pair of bearings
(eq. 10), fused over the R units; a joint refinement then uses every observation at once.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from colloc.base.errors import EstimationError
from colloc.base.types import Observation, Pose2, PoseEstimate, wrap_angle
from colloc.fusion.combine import information_fusion
from colloc.fusion.gaussian import ObserverPose, polar_to_position
from colloc.fusion.joint import solve_swarm


def _arrays(*pairs):
    out = []
    for name, value, positive in pairs:
        a = np.asarray(value, dtype=float)
        if not np.all(np.isfinite(a)):
            raise EstimationError(f"{name} holds a non-finite value")
        if positive and np.any(a <= 0.0):
            raise EstimationError(f"{name} must be > 0")
        out.append(a)
    return out


def orientation_from_mutual(
    phi_i_rad, var_phi_i_rad2, *, theta_ic_rad, var_theta_ic_rad2, theta_ci_rad, var_theta_ci_rad2
):
    """Eq. 10: heading of unit C from unit i's heading and the two mutual bearings.

    Parameters
    ----------
    phi_i_rad, var_phi_i_rad2 : array_like, shape (...)
        Known unit i's heading and its variance (>= 0).
    theta_ic_rad, var_theta_ic_rad2 : array_like, shape (...)
        Bearing of C measured by i, and its variance (> 0).
    theta_ci_rad, var_theta_ci_rad2 : array_like, shape (...)
        Bearing of i measured by C, and its variance (> 0).

    Returns
    -------
    phi_c : ndarray or float, shape (...), wrapped to (-pi, pi]
    var : ndarray or float, shape (...), rad^2
    """
    phi_i, vphi, t_ic, v_ic, t_ci, v_ci = _arrays(
        ("phi_i_rad", phi_i_rad, False), ("var_phi_i_rad2", var_phi_i_rad2, False),
        ("theta_ic_rad", theta_ic_rad, False), ("var_theta_ic_rad2", var_theta_ic_rad2, True),
        ("theta_ci_rad", theta_ci_rad, False), ("var_theta_ci_rad2", var_theta_ci_rad2, True),
    )
    if np.any(vphi < 0.0):
        raise EstimationError("var_phi_i_rad2 must be >= 0")
    # eq. 10: phi_C = pi + phi_i + theta_<i,C> - theta_<C,i>
    phi_c = wrap_angle(np.pi + phi_i + t_ic - t_ci)
    # its variance is the sum of the three
    var = vphi + v_ic + v_ci
    return phi_c, (float(var) if np.ndim(var) == 0 else var)


def fuse_orientations(phis_rad, vars_rad2) -> tuple[float, float]:
    """Inverse-variance fusion of R headings of one unit, on wrapped residuals.

    phi = ref + sum(wrap(phi_k - ref) / s_k^2) / sum(1 / s_k^2) about the circular mean ref;
    var = 1 / sum(1 / s_k^2) (the paper prints the sum without the reciprocal: a typo).

    Parameters
    ----------
    phis_rad : array_like, shape (R,)
    vars_rad2 : array_like, shape (R,), > 0

    Returns
    -------
    phi : float, wrapped to (-pi, pi]
    var : float, rad^2
    """
    phi, var = _arrays(("phis_rad", phis_rad, False), ("vars_rad2", vars_rad2, True))
    if phi.ndim != 1 or phi.size == 0 or var.shape != phi.shape:
        raise EstimationError("phis_rad and vars_rad2 must be 1-D, non-empty, of equal length")
    w = 1.0 / var
    # averaging raw angles fails across +-pi: weigh residuals about a circular reference
    ref = np.arctan2(np.sum(w * np.sin(phi)), np.sum(w * np.cos(phi)))
    fused = ref + np.sum(w * wrap_angle(phi - ref)) / w.sum()
    return float(wrap_angle(fused)), float(1.0 / w.sum())


def fuse_mutual_range(rho_ij_m, var_ij_m2, *, rho_ji_m, var_ji_m2):
    """Eq. 11-12 (corrected): fuse the two units' ranges of the same baseline.

    rho = (rho_ij / s_ij^2 + rho_ji / s_ji^2) / (1 / s_ij^2 + 1 / s_ji^2),
    var = 1 / (1 / s_ij^2 + 1 / s_ji^2). Vectorised over leading dimensions.
    """
    r1, v1, r2, v2 = _arrays(("rho_ij_m", rho_ij_m, False), ("var_ij_m2", var_ij_m2, True),
                             ("rho_ji_m", rho_ji_m, False), ("var_ji_m2", var_ji_m2, True))
    if np.any(r1 < 0.0) or np.any(r2 < 0.0):
        raise EstimationError("ranges must be >= 0")
    # eq. 12
    var = 1.0 / (1.0 / v1 + 1.0 / v2)
    # eq. 11, with the second range the paper's print drops
    rho = var * (r1 / v1 + r2 / v2)
    if np.ndim(rho) == 0:
        return float(rho), float(var)
    return rho, var


def _direction_mean(obs: list[Observation]) -> tuple[float, float, float, float]:
    """Inverse-variance mean of repeated readings of one direction: (rho, var, theta, var)."""
    r = np.array([o.range_m for o in obs])
    vr = np.array([o.var_range_m2 for o in obs])
    b = np.array([o.bearing_rad for o in obs])
    vb = np.array([o.var_bearing_rad2 for o in obs])
    var_r = 1.0 / np.sum(1.0 / vr)
    theta, var_b = fuse_orientations(b, vb)
    return float(var_r * np.sum(r / vr)), float(var_r), theta, var_b


def intercalibrate(
    unit_id: int,
    observations: Sequence[Observation],
    known: Mapping[int, PoseEstimate],
    *,
    refine: bool = True,
) -> PoseEstimate:
    """Pose of unit ``unit_id`` from mutual observations with units of known pose.

    Position by eq. 6-7 from every known unit's observation of C (range replaced by the
    eq. 11-12 fusion where C measured the same baseline back), fused by eq. 8-9; heading by
    eq. 10 per mutual pair, fused over the R pairs. With ``refine`` a joint least-squares solve
    (known units as priors with their covariance) polishes the result and gives the full 3x3
    covariance; without it the covariance is block-diagonal (position, heading).

    Observations not between C and a known unit are ignored.

    Raises
    ------
    EstimationError
        No known unit observes C (and no refinement can place it), no mutual pair for the
        heading, or bad input.
    """
    if unit_id in known:
        raise EstimationError(f"unit {unit_id} is already known")
    out_c = {i: [] for i in known}
    in_c = {i: [] for i in known}
    for o in observations:
        if o.target_id == unit_id and o.observer_id in known:
            in_c[o.observer_id].append(o)
        elif o.observer_id == unit_id and o.target_id in known:
            out_c[o.target_id].append(o)
    used = [o for i in known for o in in_c[i] + out_c[i]]
    if not used:
        raise EstimationError(f"no observations between unit {unit_id} and the known units")
    t_us = max(o.t_capture_us for o in used)

    means, covs, phis, phi_vars = [], [], [], []
    for i, est in known.items():
        if not in_c[i]:
            continue
        s, cov_s = est.pose.as_array(), np.asarray(est.cov, dtype=float)
        rho, v_rho, th_ic, v_ic = _direction_mean(in_c[i])
        if out_c[i]:
            rho_ci, v_ci, th_ci, vb_ci = _direction_mean(out_c[i])
            rho, v_rho = fuse_mutual_range(rho, v_rho, rho_ji_m=rho_ci, var_ji_m2=v_ci)
            phi, vphi = orientation_from_mutual(s[2], cov_s[2, 2], theta_ic_rad=th_ic,
                                                var_theta_ic_rad2=v_ic, theta_ci_rad=th_ci,
                                                var_theta_ci_rad2=vb_ci)
            phis.append(phi)
            phi_vars.append(vphi)
        # the known unit's full pose covariance: a calibrated pose's position-heading cross
        # terms change the cross-range spread (eq. 7 with J_s P_s J_s^T)
        xy, cxy = polar_to_position(rho, th_ic, var_range_m2=v_rho, var_bearing_rad2=v_ic,
                                    observer=ObserverPose(s[:2], s[2], cov_pose=cov_s))
        means.append(xy)
        covs.append(cxy)
    if not refine and not (means and phis):
        raise EstimationError(
            f"unit {unit_id}: eq. 6-10 need a known unit observing it and a mutual pair"
        )
    initial = None
    if means and phis:
        xy, cxy = information_fusion(np.array(means), np.array(covs))
        phi, vphi = fuse_orientations(phis, phi_vars)
        if not refine:
            cov = np.zeros((3, 3))
            cov[:2, :2], cov[2, 2] = cxy, vphi
            return PoseEstimate(unit_id, t_us, Pose2(float(xy[0]), float(xy[1]), phi), cov)
        initial = {unit_id: Pose2(float(xy[0]), float(xy[1]), phi)}
    anchors = {i: est for i, est in known.items() if in_c[i] or out_c[i]}
    sol = solve_swarm(used, anchors, initial)
    if not sol.heading_observed[unit_id]:
        raise EstimationError(f"unit {unit_id} observes no known unit: its heading is unknown")
    return sol.estimate(unit_id, t_us)

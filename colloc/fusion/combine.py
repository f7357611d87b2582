"""Fusing several Gaussian estimates of one quantity (eq. 8-9, covariance intersection).

``information_fusion`` is the paper's collaborative estimate: exact when the inputs are
independent, overconfident when they share information (for instance two estimates computed
from the same observer pose). ``covariance_intersection`` stays consistent for any unknown
correlation, at the price of a larger covariance.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize, minimize_scalar

from colloc.base.errors import EstimationError


def _check(means, covs) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(means, dtype=float)
    p = np.asarray(covs, dtype=float)
    if x.ndim != 2 or x.shape[0] < 1:
        raise EstimationError(f"means must have shape (K, d) with K >= 1, got {x.shape}")
    k, d = x.shape
    if p.shape != (k, d, d):
        raise EstimationError(f"covs must have shape {(k, d, d)}, got {p.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(p))):
        raise EstimationError("means/covs hold a non-finite value")
    if np.any(np.abs(p - np.swapaxes(p, 1, 2)) > 1e-9 * (1.0 + np.abs(p))):
        raise EstimationError("covariances must be symmetric")
    if np.any(np.linalg.eigvalsh(p)[:, 0] <= 0.0):
        raise EstimationError("covariances must be positive definite")
    return x, p


def information_fusion(means, covs) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 8-9: information-weighted mean of K independent estimates.

    Parameters
    ----------
    means : array_like, shape (K, d)
        Individual estimates x_i (d = 2 for positions, in metres).
    covs : array_like, shape (K, d, d)
        Their covariances Sigma_i, positive definite.

    Returns
    -------
    mean : ndarray, shape (d,)
    cov : ndarray, shape (d, d)
    """
    x, p = _check(means, covs)
    info = np.linalg.inv(p)
    # eq. 9: Sigma = (sum Sigma_i^-1)^-1
    cov = np.linalg.inv(info.sum(axis=0))
    # eq. 8: x = Sigma sum Sigma_i^-1 x_i
    mean = cov @ np.einsum("kij,kj->i", info, x)
    return mean, 0.5 * (cov + cov.T)


def _ci_objective(info: np.ndarray, criterion: str):
    """f(w) and its gradient for weights w (K,) over information matrices info (K, d, d)."""
    if criterion not in ("det", "trace"):
        raise EstimationError(f"criterion must be 'det' or 'trace', got {criterion!r}")

    def f(w):
        m = np.tensordot(w, info, axes=1)
        sign, logdet = np.linalg.slogdet(m)
        if sign <= 0:
            return np.inf, np.zeros_like(w)
        p = np.linalg.inv(m)
        if criterion == "det":
            # det(P) minimal <=> log det(sum w_i I_i) maximal (concave in w)
            return -logdet, -np.einsum("ij,kji->k", p, info)
        # d trace(P) / d w_k = -trace(P I_k P)
        return float(np.trace(p)), -np.einsum("ij,kjl,li->k", p, info, p)

    return f


def covariance_intersection(
    means, covs, criterion: str = "det", return_weights: bool = False
):
    """Covariance intersection of K estimates whose cross-correlation is unknown.

    P^-1 = sum w_i P_i^-1, x = P sum w_i P_i^-1 x_i with w on the simplex, chosen to minimise
    det(P) (``criterion="det"``) or trace(P) (``"trace"``). Both criteria are convex in w, so
    the optimum is unique.

    Parameters
    ----------
    means : array_like, shape (K, d)
    covs : array_like, shape (K, d, d)
    criterion : {"det", "trace"}
    return_weights : bool
        Also return the weights w, shape (K,).

    Returns
    -------
    mean : ndarray, shape (d,)
    cov : ndarray, shape (d, d)
    weights : ndarray, shape (K,)
        Only with ``return_weights``.
    """
    x, p = _check(means, covs)
    info = np.linalg.inv(p)
    f = _ci_objective(info, criterion)
    k = x.shape[0]
    if k == 1:
        w = np.ones(1)
    elif k == 2:
        res = minimize_scalar(
            lambda a: f(np.array([a, 1.0 - a]))[0], bounds=(0.0, 1.0), method="bounded",
            options={"xatol": 1e-10},
        )
        # the bounded search never evaluates the end points: compare them explicitly
        cands = [(res.fun, res.x), (f(np.array([1.0, 0.0]))[0], 1.0),
                 (f(np.array([0.0, 1.0]))[0], 0.0)]
        a = min(cands, key=lambda c: c[0])[1]
        w = np.array([a, 1.0 - a])
    else:
        # convex in w on the simplex: SLSQP with the analytic gradient
        res = minimize(f, np.full(k, 1.0 / k), jac=True, method="SLSQP",
                       bounds=[(0.0, 1.0)] * k,
                       constraints=[{"type": "eq", "fun": lambda w: w.sum() - 1.0,
                                     "jac": lambda w: np.ones_like(w)}],
                       options={"ftol": 1e-12, "maxiter": 200})
        w = np.clip(res.x, 0.0, None)
        w = w / w.sum()
    cov = np.linalg.inv(np.tensordot(w, info, axes=1))
    mean = cov @ np.einsum("k,kij,kj->i", w, info, x)
    cov = 0.5 * (cov + cov.T)
    if return_weights:
        return mean, cov, w
    return mean, cov

"""Joint swarm estimator: every unit's (x, y, phi) from all mutual observations in a window.

Beyond the paper's pairwise eq. 6-10, this solves the whole graph at once by weighted least
squares (Levenberg-Marquardt on Gauss-Newton normal equations), so that every observation
constrains every pose it touches, and gives marginal covariances from the inverse
information. ``crlb`` returns the Cramer-Rao bound (inverse Fisher information) for a geometry,
for validating the solver.

Measurement model for an observation of target j by observer i (units m, rad)::

    range   = |p_j - p_i|                                  + n_r,  n_r ~ N(0, var_range)
    bearing = wrap(atan2(y_j - y_i, x_j - x_i) - phi_i)    + n_b,  n_b ~ N(0, var_bearing)

The frame is fixed by anchors (units of known pose, as priors with their covariance or held
fixed); with no anchors, the lowest unit id is held fixed at its initial pose (or the origin,
heading 0) and reported as ``JointSolution.gauge_unit``: every other pose and covariance is then
relative to that unit. The units are assumed static over the window; choose the window so.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg

from colloc.base.errors import EstimationError
from colloc.base.types import Observation, Pose2, PoseEstimate, wrap_angle
from colloc.fusion.joint_init import UnplacedUnits, initial_poses

# variance reported for a heading no observation constrains (uniform on the circle)
UNOBSERVED_HEADING_VAR_RAD2 = np.pi**2 / 3.0
_LOSSES = ("l2", "huber", "cauchy")
_DENSE_MAX_PARAMS = 1500


@dataclass(frozen=True)
class SolveOptions:
    """How ``solve_swarm`` solves (the problem itself is its arguments).

    anchor_mode : "prior" (each anchor a prior with its covariance) or "fixed"
    loss : "l2", "huber" or "cauchy", on each observation's whitened norm; ``loss_scale`` is
        its knee in sigmas
    max_iterations, tol : Levenberg-Marquardt's iteration cap and relative cost tolerance
    solver : "auto" (dense up to 1500 parameters), "dense" or "sparse"
    partial : leave out units not connected to the anchors/gauge instead of raising
    """

    anchor_mode: str = "prior"
    loss: str = "l2"
    loss_scale: float = 3.0
    max_iterations: int = 50
    tol: float = 1e-10
    solver: str = "auto"
    partial: bool = False

    def validate(self) -> None:
        """EstimationError naming the first option out of range."""
        if self.anchor_mode not in ("prior", "fixed"):
            raise EstimationError(f"anchor_mode must be 'prior' or 'fixed', got "
                                  f"{self.anchor_mode!r}")
        if self.loss not in _LOSSES:
            raise EstimationError(f"loss must be one of {_LOSSES}, got {self.loss!r}")
        if not (np.isfinite(self.loss_scale) and self.loss_scale > 0.0):
            raise EstimationError(f"loss_scale must be > 0, got {self.loss_scale}")
        if self.solver not in ("auto", "dense", "sparse"):
            raise EstimationError(
                f"solver must be 'auto', 'dense' or 'sparse', got {self.solver!r}")


@dataclass(frozen=True)
class JointSolution:
    """Result of ``solve_swarm``.

    poses: unit id -> (3,) array (x_m, y_m, phi_rad); covs: unit id -> (3, 3) marginal
    covariance (zeros for the gauge unit; the given covariance for anchors held fixed).
    heading_observed: False for a unit that observes nobody (its heading is then unconstrained:
    phi = 0, var UNOBSERVED_HEADING_VAR_RAD2). weights: per-observation robust weight (1 = inlier
    in the L2 sense), in input order (0 for observations dropped with ``partial``).
    undetermined: with ``partial=True``, the units no chain of observations connects to the
    anchors/gauge; they and their observations were left out.
    """

    poses: dict[int, np.ndarray]
    covs: dict[int, np.ndarray]
    iterations: int
    cost: float
    converged: bool = True
    gauge_unit: int | None = None
    heading_observed: dict[int, bool] = field(default_factory=dict)
    weights: np.ndarray = field(default_factory=lambda: np.ones(0))
    undetermined: list[int] = field(default_factory=list)

    def estimate(self, unit_id: int, t_us: int = 0) -> PoseEstimate:
        """The solution for one unit as a PoseEstimate."""
        p = self.poses[unit_id]
        return PoseEstimate(unit_id, t_us, Pose2(*map(float, p)), self.covs[unit_id].copy())


@dataclass
class _Problem:
    ids: list[int]
    oi: np.ndarray  # (M,) observer index into ids
    oj: np.ndarray  # (M,) target index
    range_m: np.ndarray
    bearing_rad: np.ndarray
    w_r: np.ndarray  # 1 / sigma_range
    w_b: np.ndarray
    col: np.ndarray  # (N, 3) parameter index, -1 where held fixed
    prior_k: list[int]  # unit index of each prior anchor
    prior_mean: np.ndarray  # (A, 3)
    prior_info: np.ndarray  # (A, 3, 3)
    n_params: int = 0
    cols5: np.ndarray = field(default=None)  # (M, 5) columns touched by each observation
    flat: np.ndarray = field(default=None)  # flattened (row*n + col) of valid 5x5 entries
    mask: np.ndarray = field(default=None)  # (M, 5, 5) bool
    free_full: np.ndarray = field(default=None)  # (n_params,) index into the 3N unit columns
    at_i: tuple | None = None  # moving anchors: ((M, 3) poses, (M,) mask) for the observer
    at_j: tuple | None = None  # ... and for the target


def _check_anchor(uid: int, est: PoseEstimate) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(est, PoseEstimate):
        raise EstimationError(f"anchor {uid} must be a PoseEstimate, got {type(est).__name__}")
    mean = est.pose.as_array()
    cov = np.asarray(est.cov, dtype=float)
    if cov.shape != (3, 3):
        raise EstimationError(f"anchor {uid} covariance must be 3x3, got {cov.shape}")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise EstimationError(f"anchor {uid} holds a non-finite value")
    if np.any(np.abs(cov - cov.T) > 1e-9 * (1.0 + np.abs(cov))):
        raise EstimationError(f"anchor {uid} covariance must be symmetric")
    if np.linalg.eigvalsh(cov)[0] < -1e-12:
        raise EstimationError(f"anchor {uid} covariance must be positive semi-definite")
    return mean, cov


@dataclass(frozen=True)
class _Observations:
    """A window's observations as arrays, shape (M,) each, in input order."""

    observer: np.ndarray  # int64 unit id
    target: np.ndarray  # int64 unit id
    range_m: np.ndarray
    bearing_rad: np.ndarray
    var_range_m2: np.ndarray
    var_bearing_rad2: np.ndarray
    t_us: np.ndarray  # int64 capture time

    def subset(self, keep: np.ndarray) -> _Observations:
        return _Observations(*(getattr(self, f.name)[keep] for f in fields(self)))


def _obs_arrays(observations: Sequence[Observation]) -> _Observations:
    if len(observations) == 0:
        raise EstimationError("no observations to solve from")
    try:
        flat = [v for o in observations for v in (o.observer_id, o.target_id, o.range_m,
                                                   o.bearing_rad, o.var_range_m2,
                                                   o.var_bearing_rad2)]
        a = np.array(flat, dtype=float).reshape(-1, 6)
        t_us = np.array([o.t_capture_us for o in observations], dtype=np.int64)
    except (AttributeError, TypeError, ValueError) as exc:
        raise EstimationError(f"observations must be Observation objects: {exc}") from exc
    ids = a[:, :2]
    if not np.all(np.isfinite(ids)) or np.any(ids != np.round(ids)):
        raise EstimationError("observation unit ids must be integers")
    ids = ids.astype(np.int64)
    return _Observations(ids[:, 0], ids[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5], t_us)


def _check_observations(obs: _Observations) -> None:
    arrays = (obs.range_m, obs.bearing_rad, obs.var_range_m2, obs.var_bearing_rad2)
    if not all(np.all(np.isfinite(a)) for a in arrays):
        raise EstimationError("observations hold a non-finite value")
    if np.any(obs.range_m < 0.0):
        raise EstimationError("observation ranges must be >= 0")
    if np.any(obs.var_range_m2 <= 0.0) or np.any(obs.var_bearing_rad2 <= 0.0):
        raise EstimationError("observation variances must be > 0")
    if np.any(obs.observer == obs.target):
        raise EstimationError("a unit cannot observe itself")


def _units(obs: _Observations, anchors: dict, unit_ids) -> list[int]:
    """Sorted ids of every unit the observations or anchors name (all within ``unit_ids``)."""
    seen = set(np.unique(np.concatenate([obs.observer, obs.target])).tolist()) | set(anchors)
    if unit_ids is not None:
        known = {int(u) for u in unit_ids}
        unknown = sorted(seen - known)
        if unknown:
            raise EstimationError(f"unknown unit id(s) {unknown}: not in unit_ids")
    return sorted(int(u) for u in seen)


def _split_anchors(anchors: dict, index: dict[int, int], anchor_mode: str):
    """Anchors held fixed ({unit index: (mean, cov)}) and priors (unit indices, means, infos)."""
    fixed = {}
    prior_k, prior_mean, prior_info = [], [], []
    for uid, est in anchors.items():
        mean, cov = _check_anchor(uid, est)
        if anchor_mode == "prior" and np.linalg.eigvalsh(cov)[0] > 0.0:
            prior_k.append(index[uid])
            prior_mean.append(mean)
            prior_info.append(np.linalg.inv(cov))
        else:
            fixed[index[uid]] = (mean, cov)
    return fixed, prior_k, prior_mean, prior_info


def _build(obs: _Observations, anchors, *, anchor_mode: str, unit_ids, gauge_pose):
    """Validate and index one problem; returns (_Problem, fixed poses, gauge id).

    Without anchors the lowest id is the gauge, held fixed at ``gauge_pose(id)``.
    """
    if anchor_mode not in ("prior", "fixed"):
        raise EstimationError(f"anchor_mode must be 'prior' or 'fixed', got {anchor_mode!r}")
    _check_observations(obs)
    anchors = dict(anchors or {})
    ids = _units(obs, anchors, unit_ids)
    n = len(ids)
    fixed, prior_k, prior_mean, prior_info = _split_anchors(
        anchors, {u: k for k, u in enumerate(ids)}, anchor_mode)
    gauge = None
    if not anchors:
        gauge = ids[0]
        fixed[0] = (np.asarray(gauge_pose(gauge), dtype=float), np.zeros((3, 3)))
    col = np.full((n, 3), -1, dtype=np.int64)
    k = 0
    for u in range(n):
        if u not in fixed:
            col[u] = (k, k + 1, k + 2)
            k += 3
    ida = np.asarray(ids)
    oi, oj = np.searchsorted(ida, obs.observer), np.searchsorted(ida, obs.target)
    prob = _Problem(
        ids, oi, oj, obs.range_m, obs.bearing_rad, 1.0 / np.sqrt(obs.var_range_m2),
        1.0 / np.sqrt(obs.var_bearing_rad2), col, prior_k, np.array(prior_mean).reshape(-1, 3),
        np.array(prior_info).reshape(-1, 3, 3),
    )
    prob.n_params = k
    return prob, fixed, gauge


def _hold_unobserved_headings(prob: _Problem, observed: Mapping[int, bool]) -> list[int]:
    """Hold fixed each free heading no observation constrains; the unit indices held."""
    held = []
    for k, u in enumerate(prob.ids):
        if not observed[u] and prob.col[k, 2] >= 0:
            prob.col[k, 2] = -1
            held.append(k)
    return held


def _renumber_free(prob: _Problem) -> None:
    """Number the parameters still free 0.. in order, after some were held fixed."""
    free = np.sort(prob.col[prob.col >= 0])
    remap = np.full(max(prob.n_params, 1), -1)
    remap[free] = np.arange(free.size)
    prob.col = np.where(prob.col >= 0, remap[np.maximum(prob.col, 0)], -1)
    prob.n_params = int(free.size)


def _structure(prob: _Problem, sparse: bool) -> None:
    """Precompute where each observation's 5x5 block lands (the pattern never changes)."""
    c = prob.col
    # full (3 per unit) index of each free parameter, in parameter order
    prob.free_full = np.flatnonzero(c.ravel() >= 0)
    prob.cols5 = np.column_stack(
        [c[prob.oi, 0], c[prob.oi, 1], c[prob.oi, 2], c[prob.oj, 0], c[prob.oj, 1]]
    )
    if not sparse:
        return  # the dense path sums per-unit blocks and needs no flat index
    valid = prob.cols5 >= 0
    prob.mask = valid[:, :, None] & valid[:, None, :]
    flat = prob.cols5[:, :, None] * prob.n_params + prob.cols5[:, None, :]
    prob.flat = flat[prob.mask]


def _moving_anchors(prob, anchors, *, anchor_at, obs: _Observations) -> None:
    """Per-observation poses of the anchors at capture time, (M, 3) with NaN elsewhere."""
    t_us = obs.t_us
    for side, ids_side in (("at_i", obs.observer), ("at_j", obs.target)):
        out = np.full((ids_side.size, 3), np.nan)
        for uid in anchors:
            sel = np.flatnonzero(ids_side == uid)
            if sel.size:
                p = np.asarray(anchor_at(uid, t_us[sel]), dtype=float)
                if p.shape != (sel.size, 3) or not np.all(np.isfinite(p)):
                    raise EstimationError(
                        f"anchor_at({uid}, t) must give {(sel.size, 3)} finite poses")
                out[sel] = p
        setattr(prob, side, (out, ~np.isnan(out[:, 0])))


def _residuals(prob: _Problem, poses: np.ndarray, jacobian: bool):
    """Whitened residuals (pred - meas) / sigma, shape (M,) each; Jacobians (M, 5) each."""
    pi, pj = poses[prob.oi], poses[prob.oj]
    if prob.at_i is not None:
        # moving anchors: their pose at each observation's capture time
        pi = np.where(prob.at_i[1][:, None], prob.at_i[0], pi)
        pj = np.where(prob.at_j[1][:, None], prob.at_j[0], pj)
    dx, dy = pj[:, 0] - pi[:, 0], pj[:, 1] - pi[:, 1]
    q = np.maximum(dx * dx + dy * dy, 1e-18)  # coincident guesses: keep the Jacobian finite
    rh = np.sqrt(q)
    e_r = (rh - prob.range_m) * prob.w_r
    e_b = wrap_angle(np.arctan2(dy, dx) - pi[:, 2] - prob.bearing_rad) * prob.w_b
    if not jacobian:
        return e_r, e_b
    # d range / d (x_i, y_i, phi_i, x_j, y_j)
    ur, vr = dx / rh * prob.w_r, dy / rh * prob.w_r
    j_r = np.column_stack([-ur, -vr, np.zeros_like(ur), ur, vr])
    # d bearing / d (x_i, y_i, phi_i, x_j, y_j)
    ub, vb = dx / q * prob.w_b, dy / q * prob.w_b
    j_b = np.column_stack([vb, -ub, -prob.w_b, -vb, ub])
    return e_r, e_b, j_r, j_b


def _robust(s: np.ndarray, loss: str, c: float):
    """rho(s) and the IRLS weight rho'(s) for squared whitened norms s, shape (M,)."""
    if loss == "l2":
        return s, np.ones_like(s)
    if loss == "huber":
        root = np.sqrt(s)
        inl = root <= c
        rho = np.where(inl, s, 2.0 * c * root - c * c)
        return rho, np.where(inl, 1.0, c / np.maximum(root, 1e-300))
    rho = c * c * np.log1p(s / (c * c))
    return rho, 1.0 / (1.0 + s / (c * c))


def _prior_terms(prob: _Problem, poses: np.ndarray):
    if not prob.prior_k:
        return np.zeros((0, 3)), 0.0
    d = poses[prob.prior_k] - prob.prior_mean
    d[:, 2] = wrap_angle(d[:, 2])
    return d, float(np.einsum("ai,aij,aj->", d, prob.prior_info, d))


def _cost(prob, poses, *, loss, c):
    e_r, e_b = _residuals(prob, poses, jacobian=False)
    rho, _ = _robust(e_r * e_r + e_b * e_b, loss, c)
    return 0.5 * (float(rho.sum()) + _prior_terms(prob, poses)[1])


def _normal_equations(prob, poses, *, loss, c, sparse: bool):
    """H = J^T W J (+ priors), g = J^T W e and the cost at ``poses``, with IRLS weights."""
    e_r, e_b, j_r, j_b = _residuals(prob, poses, jacobian=True)
    rho, w = _robust(e_r * e_r + e_b * e_b, loss, c)
    d, prior_cost = _prior_terms(prob, poses)
    cost = 0.5 * (float(rho.sum()) + prior_cost)
    if sparse:
        h, g = _assemble_sparse(prob, w, e_r=e_r, e_b=e_b, j_r=j_r, j_b=j_b, d=d)
    else:
        h, g = _assemble_dense(prob, w, e_r=e_r, e_b=e_b, j_r=j_r, j_b=j_b, d=d)
    return h, g, cost, w


def _assemble_dense(prob, w, *, e_r, e_b, j_r, j_b, d):
    # sum the per-observation 5x5 blocks into per-unit 3x3 blocks with one bincount per
    # entry (observer-observer, target-target, observer-target), then drop fixed columns
    n_u = len(prob.ids)
    sw = np.sqrt(w)
    a, b = j_r * sw[:, None], j_b * sw[:, None]
    hf = np.zeros((n_u, 3, n_u, 3))
    diag = np.arange(n_u)
    pair = prob.oi * n_u + prob.oj
    for p in range(5):
        for q in range(p, 5):
            v = a[:, p] * a[:, q] + b[:, p] * b[:, q]
            if p < 3 and q < 3:  # both observer's columns
                s = np.bincount(prob.oi, weights=v, minlength=n_u)
                hf[diag, p, diag, q] += s
                if p != q:
                    hf[diag, q, diag, p] += s
            elif p >= 3:  # both target's columns (x_j, y_j)
                s = np.bincount(prob.oj, weights=v, minlength=n_u)
                hf[diag, p - 3, diag, q - 3] += s
                if p != q:
                    hf[diag, q - 3, diag, p - 3] += s
            else:  # observer column p, target column q - 3
                s = np.bincount(pair, weights=v, minlength=n_u * n_u).reshape(n_u, n_u)
                hf[:, p, :, q - 3] += s
                hf[:, q - 3, :, p] += s.T
    ev = a * (sw * e_r)[:, None] + b * (sw * e_b)[:, None]
    gf = np.zeros((n_u, 3))
    for p in range(3):
        gf[:, p] += np.bincount(prob.oi, weights=ev[:, p], minlength=n_u)
    for p in range(2):
        gf[:, p] += np.bincount(prob.oj, weights=ev[:, p + 3], minlength=n_u)
    for k_a, k in enumerate(prob.prior_k):
        hf[k, :, k, :] += prob.prior_info[k_a]
        gf[k] += prob.prior_info[k_a] @ d[k_a]
    free = prob.free_full
    h = hf.reshape(3 * n_u, 3 * n_u)[np.ix_(free, free)]
    return h, gf.ravel()[free]


def _assemble_sparse(prob, w, *, e_r, e_b, j_r, j_b, d):
    n = prob.n_params
    outer = j_r[:, :, None] * j_r[:, None, :] + j_b[:, :, None] * j_b[:, None, :]
    vals = (w[:, None, None] * outer)[prob.mask]
    gvec = w[:, None] * (j_r * e_r[:, None] + j_b * e_b[:, None])
    gmask = prob.cols5 >= 0
    g = np.bincount(prob.cols5[gmask], weights=gvec[gmask], minlength=n)
    rows, cols = np.divmod(prob.flat, n)
    pr, pc, pv = [rows], [cols], [vals]
    for a, k in enumerate(prob.prior_k):
        cc = prob.col[k]
        g[cc] += prob.prior_info[a] @ d[a]
        pr.append(np.repeat(cc, 3))
        pc.append(np.tile(cc, 3))
        pv.append(prob.prior_info[a].ravel())
    h = scipy.sparse.coo_matrix(
        (np.concatenate(pv), (np.concatenate(pr), np.concatenate(pc))), shape=(n, n)
    ).tocsc()
    return h, g


def _apply(prob, poses, delta):
    out = poses.copy()
    free = prob.col >= 0
    out[free] += delta[prob.col[free]]
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def _solve_step(h, g, lam, *, sparse):
    if sparse:
        diag = h.diagonal()
        a = (h + scipy.sparse.diags(lam * np.maximum(diag, 1e-12))).tocsc()
        try:
            return -scipy.sparse.linalg.splu(a).solve(g)
        except RuntimeError as exc:
            raise EstimationError(f"normal equations are singular: {exc}") from exc
    a = h + np.diag(lam * np.maximum(np.diag(h), 1e-12))
    try:
        return -scipy.linalg.cho_solve(scipy.linalg.cho_factor(a, check_finite=False), g)
    except np.linalg.LinAlgError as exc:
        raise EstimationError("normal equations are not positive definite") from exc


def _marginals(prob, h, sparse) -> np.ndarray:
    """(N, 3, 3) blocks of H^-1 per unit over its free columns (zeros where held fixed)."""
    n = prob.n_params
    cc = np.where(prob.col >= 0, prob.col, n)  # index n is a zero pad row/column
    if sparse:
        try:
            lu = scipy.sparse.linalg.splu(h.tocsc())
        except RuntimeError as exc:
            raise EstimationError(f"the information matrix is singular: {exc}") from exc
        out = np.zeros((len(prob.ids), 3, 3))
        per = 200  # units per batch of right-hand sides
        for s in range(0, len(prob.ids), per):
            sub = cc[s : s + per]
            want = np.unique(sub[sub < n])
            if want.size == 0:
                continue
            e = np.zeros((n, want.size))
            e[want, np.arange(want.size)] = 1.0
            x = np.zeros((n + 1, want.size + 1))
            x[:n, : want.size] = lu.solve(e)
            pos = np.full(n + 1, want.size)
            pos[want] = np.arange(want.size)
            out[s : s + per] = x[sub[:, :, None], pos[sub][:, None, :]]
        return out
    try:
        cf = scipy.linalg.cho_factor(h, check_finite=False)
    except np.linalg.LinAlgError as exc:
        raise EstimationError(
            "the geometry does not determine every pose (information matrix singular)"
        ) from exc
    inv = np.zeros((n + 1, n + 1))
    inv[:n, :n] = scipy.linalg.cho_solve(cf, np.eye(n), check_finite=False)
    return inv[cc[:, :, None], cc[:, None, :]]


def _conditioned(prob, blocks: np.ndarray) -> None:
    free = prob.col >= 0
    diag = np.diagonal(blocks, axis1=1, axis2=2)
    if not np.all(np.isfinite(blocks)) or np.any(diag[free] <= 0.0):
        raise EstimationError(
            "the geometry does not determine every pose (information matrix singular)"
        )


def _levenberg_marquardt(prob, poses, *, loss, c, sparse, max_iterations, tol):
    """Damped Gauss-Newton from ``poses``; returns (poses, H, cost, weights, iters, converged)."""
    lam, it, converged = 1e-6, 0, False
    h, g, cost, w = _normal_equations(prob, poses, loss=loss, c=c, sparse=sparse)
    while it < max_iterations:
        it += 1
        delta = _solve_step(h, g, lam, sparse=sparse)
        trial = _apply(prob, poses, delta)
        new_cost = _cost(prob, trial, loss=loss, c=c)
        if new_cost <= cost:
            small = np.max(np.abs(delta)) < 1e-9 or (cost - new_cost) <= tol * max(cost, 1e-30)
            poses = trial
            lam = max(lam * 0.1, 1e-12)
            h, g, cost, w = _normal_equations(prob, poses, loss=loss, c=c, sparse=sparse)
            if small:
                converged = True
                break
        else:
            lam *= 10.0
            if lam > 1e10:
                converged = True  # no descent direction left: at a minimum to precision
                break
    return poses, h, cost, w, it, converged


@dataclass(frozen=True)
class _Placed:
    """A problem whose every unit has a starting pose (see ``_place``)."""

    prob: _Problem
    fixed: dict  # unit index -> (mean, cov) held fixed
    gauge: int | None
    guesses: dict  # unit id -> (3,) starting pose
    observed: dict  # unit id -> whether anything constrains its heading
    obs: _Observations  # the observations kept
    kept: np.ndarray  # their indices in the input
    undetermined: list[int]


def _place(obs: _Observations, anchors, initial: dict, *, opts: SolveOptions,
           unit_ids) -> _Placed:
    """Build the problem and a starting pose for every unit, from the anchors outward.

    With ``opts.partial`` the units no chain of observations connects to the anchors/gauge
    are left out with their observations (listed in ``undetermined``); otherwise they raise.
    """

    def gauge_pose(uid):
        return initial[uid].as_array() if uid in initial else np.zeros(3)

    kept = np.arange(obs.observer.size)
    undetermined: list[int] = []
    while True:
        prob, fixed, gauge = _build(obs, anchors, anchor_mode=opts.anchor_mode, unit_ids=unit_ids,
                                    gauge_pose=gauge_pose)
        known = {prob.ids[k]: m for k, (m, _) in fixed.items()}
        known.update({prob.ids[k]: prob.prior_mean[a] for a, k in enumerate(prob.prior_k)})
        try:
            guesses, observed = initial_poses(
                prob.ids, obs.observer, obs.target, range_m=obs.range_m,
                bearing_rad=obs.bearing_rad, known=known,
                initial={u: p.as_array() for u, p in initial.items()},
            )
            return _Placed(prob, fixed, gauge, guesses, observed, obs, kept, undetermined)
        except UnplacedUnits as exc:
            if not opts.partial or undetermined:
                raise
            # placing never depends on an unplaced unit, so one pass removes them all
            undetermined = sorted(exc.units)
            keep = ~(np.isin(obs.observer, undetermined) | np.isin(obs.target, undetermined))
            if not keep.any():
                raise EstimationError(
                    f"no unit can be placed: {undetermined} are not connected to the anchors"
                ) from exc
            obs = obs.subset(keep)
            kept = kept[keep]


def _graduated(prob: _Problem, poses: np.ndarray, opts: SolveOptions, *, sparse: bool):
    """Levenberg-Marquardt through the loss stages; (poses, H, cost, weights, iters, converged).

    Robust losses are not convex: graduate from L2 through wide knees down to ``loss_scale``,
    so that a gross outlier in the initial guess does not pick the basin.
    """
    stages = [("l2", 1.0)]
    if opts.loss != "l2":
        c = opts.loss_scale
        stages += [(opts.loss, c * 16.0), (opts.loss, c * 4.0), (opts.loss, c)]
    it, converged = 0, False
    for stage_loss, scale in stages:
        poses, h, cost, w, used, converged = _levenberg_marquardt(
            prob, poses, loss=stage_loss, c=scale, sparse=sparse,
            max_iterations=opts.max_iterations, tol=opts.tol)
        it += used
    return poses, h, cost, w, it, converged


def _covariances(prob: _Problem, fixed: dict, blocks: np.ndarray, *,
                 observed: Mapping[int, bool]) -> dict[int, np.ndarray]:
    """Unit id -> symmetric 3x3 covariance: the marginal block, the fixed one, and an
    unconstrained heading reported as UNOBSERVED_HEADING_VAR_RAD2."""
    out = {}
    for k, u in enumerate(prob.ids):
        cov = fixed[k][1].copy() if k in fixed else blocks[k].copy()
        if not observed[u]:
            cov[2, :] = cov[:, 2] = 0.0
            cov[2, 2] = UNOBSERVED_HEADING_VAR_RAD2
        out[u] = 0.5 * (cov + cov.T)
    return out


def solve_swarm(
    observations: Sequence[Observation],
    anchors: Mapping[int, PoseEstimate] | None = None,
    initial: Mapping[int, Pose2] | None = None,
    *,
    options: SolveOptions | None = None,
    unit_ids: Sequence[int] | None = None,
    anchor_at=None,
    **option_overrides,
) -> JointSolution:
    """Every unit's pose from all mutual observations in a window (weighted least squares).

    Parameters
    ----------
    observations : sequence of Observation, length M
        Range/bearing between unit pairs; several of one pair are all used.
    anchors : mapping unit id -> PoseEstimate, optional
        Units of known pose. ``anchor_mode="prior"`` weighs each as a prior with its 3x3
        covariance (a singular covariance means fixed); ``"fixed"`` holds them all fixed.
        Without anchors the lowest unit id is held fixed (``gauge_unit``).
    initial : mapping unit id -> Pose2, optional
        Starting guesses; units without one are initialised from the anchors outward
        (eq. 6 positions, eq. 10 headings), so none is needed.
    options : SolveOptions, optional
        Anchor mode, robust loss (Huber/Cauchy down-weight gross outliers such as barcode
        mis-reads), iteration limits, solver, ``partial`` (units not connected to the
        anchors/gauge are listed in ``undetermined`` instead of raising: useful on short
        windows of real data). ``**option_overrides`` replace single fields of it
        (``loss="huber"``); an unknown name is a TypeError.
    unit_ids : sequence of int, optional
        The ids allowed; an observation or anchor naming another raises EstimationError.
    anchor_at : callable (unit_id, t_us (K,) int64) -> (K, 3) array, optional
        Moving anchors (``anchor_mode="fixed"`` only): each observation from or to an anchor
        uses the anchor's pose at its capture time instead of the static ``anchors`` pose
        (which still seeds the initial guess). The other units are still taken as static.

    Returns
    -------
    JointSolution
        Poses (x_m, y_m, phi_rad) and 3x3 marginal covariances (m^2, m rad, rad^2).

    Raises
    ------
    EstimationError
        Bad input (non-finite, negative range, non-positive variance, unknown id) or a
        geometry that does not determine every pose.
    """
    opts = replace(options or SolveOptions(), **option_overrides)
    opts.validate()
    initial = dict(initial or {})
    obs = _obs_arrays(observations)
    if anchor_at is not None and opts.anchor_mode != "fixed":
        raise EstimationError("anchor_at needs anchor_mode='fixed'")
    placed = _place(obs, anchors, initial, opts=opts, unit_ids=unit_ids)
    prob = placed.prob
    poses = np.array([placed.guesses[u] for u in prob.ids], dtype=float)
    # a heading no observation constrains is held at 0 and reported as unobserved
    poses[_hold_unobserved_headings(prob, placed.observed), 2] = 0.0
    _renumber_free(prob)
    if prob.n_params == 0:
        raise EstimationError("nothing to estimate: every unit is fixed")
    solver = opts.solver
    sparse = solver == "sparse" or (solver == "auto" and prob.n_params > _DENSE_MAX_PARAMS)
    _structure(prob, sparse)
    if anchor_at is not None:
        _moving_anchors(prob, anchors, anchor_at=anchor_at, obs=placed.obs)
    poses, h, cost, w, it, converged = _graduated(prob, poses, opts, sparse=sparse)
    blocks = _marginals(prob, h, sparse)
    _conditioned(prob, blocks)
    weights = np.zeros(len(observations))
    weights[placed.kept] = w
    return JointSolution(
        {u: poses[k].copy() for k, u in enumerate(prob.ids)},
        _covariances(prob, placed.fixed, blocks, observed=placed.observed), it, float(cost),
        converged, placed.gauge, {u: bool(placed.observed[u]) for u in prob.ids}, weights,
        placed.undetermined)


def crlb(
    poses: Mapping[int, Pose2 | Sequence[float]],
    pairs: Sequence[tuple[int, int]],
    noise: tuple,
    *,
    anchors: Mapping[int, PoseEstimate] | None = None,
    anchor_mode: str = "prior",
) -> dict[int, np.ndarray]:
    """Cramer-Rao bound of the joint problem: marginal blocks of the inverse Fisher information.

    Parameters
    ----------
    poses : mapping unit id -> Pose2 or (3,) (x_m, y_m, phi_rad)
        True poses of every unit in ``pairs`` (and of the anchors).
    pairs : sequence of (observer_id, target_id), length M
        One entry per observation (repeat a pair to count it several times).
    noise : (var_range_m2, var_bearing_rad2)
        Scalars or arrays of shape (M,).
    anchors : mapping unit id -> PoseEstimate, optional
        As in ``solve_swarm`` (only the covariances matter here); none means the lowest id is
        the gauge, held fixed.

    Returns
    -------
    dict unit id -> (3, 3) ndarray
        Lower bound on each unit's pose covariance (zeros for units held fixed). A unit whose
        heading nothing constrains gets UNOBSERVED_HEADING_VAR_RAD2 there.
    """
    pr = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if pr.shape[0] == 0:
        raise EstimationError("no observation pairs")
    truth = {}
    for u, p in poses.items():
        a = p.as_array() if isinstance(p, Pose2) else np.asarray(p, dtype=float)
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            raise EstimationError(f"pose of unit {u} must be 3 finite numbers")
        truth[int(u)] = a
    ids_needed = set(pr.ravel().tolist()) | set(anchors or {})
    missing = sorted(ids_needed - set(truth))
    if missing:
        raise EstimationError(f"unknown unit id(s) {missing}: no true pose given")
    m = pr.shape[0]
    try:
        var_r = np.broadcast_to(np.asarray(noise[0], dtype=float), (m,)).copy()
        var_b = np.broadcast_to(np.asarray(noise[1], dtype=float), (m,)).copy()
    except (ValueError, IndexError, TypeError) as exc:
        raise EstimationError(f"noise must be (var_range_m2, var_bearing_rad2): {exc}") from exc
    d = np.array([truth[j][:2] - truth[i][:2] for i, j in pr])
    r = np.hypot(d[:, 0], d[:, 1])
    b = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - np.array([truth[i][2] for i in pr[:, 0]]))
    obs = _Observations(pr[:, 0], pr[:, 1], r, np.atleast_1d(b), var_r, var_b,
                        np.zeros(m, dtype=np.int64))
    prob, fixed, _ = _build(obs, anchors, anchor_mode=anchor_mode, unit_ids=None,
                            gauge_pose=lambda u: truth[u])
    observed = {u: (k in fixed) or (u in (anchors or {})) or bool(np.any(prob.oi == k))
                for k, u in enumerate(prob.ids)}
    _hold_unobserved_headings(prob, observed)
    _renumber_free(prob)
    sparse = prob.n_params > _DENSE_MAX_PARAMS
    _structure(prob, sparse)
    p_true = np.array([truth[u] for u in prob.ids])
    h, _, _, _ = _normal_equations(prob, p_true, loss="l2", c=1.0, sparse=sparse)
    blocks = _marginals(prob, h, sparse)
    _conditioned(prob, blocks)
    return _covariances(prob, fixed, blocks, observed=observed)

"""Tracking filter: one unit's planar state from asynchronous range/bearing observations.

State ``s = [x_m, y_m, phi_rad, vx_mps, vy_mps]`` with covariance ``P`` (5x5), held as plain
Python floats (a list and a list of 5 lists): at this size tiny numpy calls cost more than the
arithmetic, and fusing one observation must stay within ~20 us through the Python API.

Pure functions do the Kalman algebra (``predict_cv``, ``predict_odometry``, ``update_rb``, and
covariance intersection for measurements relayed by another estimated unit); ``Track`` is the
thin stateful layer: initialisation, Mahalanobis gating with counters, re-initialisation
(``reset_counter``) after a jump (several consecutive, mutually consistent gated-out fixes) or
a long loss (no accepted update for ``loss_s``), and confirmation of a (re)start (``sources``).

Motion models
- constant velocity: x += vx dt, white acceleration of spectral density ``q_acc`` (m^2/s^3);
  heading is a random walk of density ``q_phi`` (rad^2/s).
- wheel odometry (unicycle): the unit's own forward speed v and yaw rate omega drive the pose;
  their errors are modelled as white noise of std ``k_v |v| + v0`` and ``k_w |omega| + w0``
  over a 1 s correlation time (so the variance added is independent of the sample rate), plus
  a systematic part ``k_sys`` per metre of path coasted since the last update (wheel radius and
  track width errors add up linearly). Without a known heading the position variance grows as
  the square of the path travelled blind.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence

_TWO_PI = 2.0 * math.pi
CHI2_2DOF_999 = 13.815510557964274  # 99.9% quantile of chi-square, 2 dof: the default gate
HEADING_UNKNOWN_VAR = math.pi**2  # stands for "no information" on phi (uniform-ish)


def wrap(a: float) -> float:
    """Wrap a float angle to (-pi, pi] (scalar fast path of colloc.base.types.wrap_angle)."""
    a = math.fmod(a + math.pi, _TWO_PI)
    if a <= 0.0:
        a += _TWO_PI
    return a - math.pi


def zeros5() -> list[list[float]]:
    return [[0.0] * 5 for _ in range(5)]


def predict_cv(s, P, dt_s: float, q_acc: float, q_phi: float):
    """Constant-velocity prediction by ``dt_s`` seconds (in place; returns s, P).

    F = I + dt E with E mapping (vx, vy) onto (x, y); P' = F P F^T + Q,
    Q per axis = q_acc [[dt^3/3, dt^2/2], [dt^2/2, dt]], Q_phi = q_phi dt."""
    if dt_s <= 0.0:
        return s, P
    dt = dt_s
    s[0] += s[3] * dt
    s[1] += s[4] * dt
    p3, p4 = P[3], P[4]
    # P + dt (E P + P E^T) + dt^2 E P E^T, written out for the two non-zero rows of E P
    a00 = P[0][0] + dt * (2.0 * p3[0]) + dt * dt * p3[3]
    a01 = P[0][1] + dt * (p3[1] + p4[0]) + dt * dt * p3[4]
    a11 = P[1][1] + dt * (2.0 * p4[1]) + dt * dt * p4[4]
    a02 = P[0][2] + dt * p3[2]
    a12 = P[1][2] + dt * p4[2]
    a03 = P[0][3] + dt * p3[3]
    a04 = P[0][4] + dt * p3[4]
    a13 = P[1][3] + dt * p4[3]
    a14 = P[1][4] + dt * p4[4]
    q3 = q_acc * dt * dt * dt / 3.0
    q2 = q_acc * dt * dt / 2.0
    q1 = q_acc * dt
    P[0][0] = a00 + q3
    P[1][1] = a11 + q3
    P[0][1] = P[1][0] = a01
    P[0][2] = P[2][0] = a02
    P[1][2] = P[2][1] = a12
    P[0][3] = P[3][0] = a03 + q2
    P[1][4] = P[4][1] = a14 + q2
    P[0][4] = P[4][0] = a04
    P[1][3] = P[3][1] = a13
    P[2][2] += q_phi * dt
    P[3][3] += q1
    P[4][4] += q1
    return s, P


def predict_odometry(s, P, d_local, v_end_mps: float, q, *, heading_known: bool = True,
                     blind_path_m: float = 0.0):
    """Apply a composed odometry increment (in place; returns s, P).

    ``d_local = (dx_m, dy_m, dphi_rad)`` is the motion in the unit's own frame at the start of
    the interval; ``v_end_mps`` the forward speed at its end (velocity states are derived from
    it and the heading). ``q = (q_xy_m2, q_phi_rad2, q_v_m2s2)`` are the process variances
    accumulated over the interval. Without a known heading the increment's direction is
    unknown: its length is added to the position variance instead (a conservative bound) and
    phi is not propagated."""
    dx_local_m, dy_local_m, dphi_rad = d_local
    q_xy_m2, q_phi_rad2, q_v_m2s2 = q
    phi = s[2]
    c, sn = math.cos(phi), math.sin(phi)
    dxg = c * dx_local_m - sn * dy_local_m
    dyg = sn * dx_local_m + c * dy_local_m
    if not heading_known:
        # a displacement of unknown direction: var grows by (L + d)^2 - L^2 with L the path
        # already travelled blind (errors of one unknown heading add up linearly, not as a walk)
        d = math.hypot(dx_local_m, dy_local_m)
        grow = (blind_path_m + d) ** 2 - blind_path_m**2 + q_xy_m2
        P[0][0] += grow
        P[1][1] += grow
        s[3] = s[4] = 0.0
        for i in range(5):
            P[3][i] = P[i][3] = P[4][i] = P[i][4] = 0.0
        P[3][3] = P[4][4] = v_end_mps * v_end_mps + q_v_m2s2
        return s, P
    # x' = x + R(phi) d: the Jacobian is I plus d(x', y')/d phi = (-dyg, dxg)
    s[0] += dxg
    s[1] += dyg
    s[2] = wrap(phi + dphi_rad)
    a, b = -dyg, dxg
    p02, p12, p22 = P[0][2], P[1][2], P[2][2]
    n00 = P[0][0] + 2.0 * a * p02 + a * a * p22 + q_xy_m2
    n11 = P[1][1] + 2.0 * b * p12 + b * b * p22 + q_xy_m2
    n01 = P[0][1] + a * p12 + b * p02 + a * b * p22
    n02 = p02 + a * p22
    n12 = p12 + b * p22
    n22 = p22 + q_phi_rad2
    # velocity = v_end (cos phi', sin phi'): a function of phi' alone
    c2, s2 = math.cos(s[2]), math.sin(s[2])
    s[3], s[4] = v_end_mps * c2, v_end_mps * s2
    j3, j4 = -v_end_mps * s2, v_end_mps * c2
    P[0][0], P[1][1], P[2][2] = n00, n11, n22
    P[0][1] = P[1][0] = n01
    P[0][2] = P[2][0] = n02
    P[1][2] = P[2][1] = n12
    for i, n in ((0, n02), (1, n12), (2, n22)):
        P[3][i] = P[i][3] = j3 * n
        P[4][i] = P[i][4] = j4 * n
    P[3][3] = j3 * j3 * n22 + q_v_m2s2
    P[4][4] = j4 * j4 * n22 + q_v_m2s2
    P[3][4] = P[4][3] = j3 * j4 * n22
    return s, P


def rb_jacobian(ox, oy, tx, ty):
    """Predicted (range, bearing-direction) and the Jacobian blocks of h = (range, bearing).

    Returns r, atan2 direction, H_obs (2x3 over observer x, y, phi), H_tgt (2x2 over target
    x, y). Bearing = direction - observer phi."""
    dx, dy = tx - ox, ty - oy
    r2 = dx * dx + dy * dy
    r = math.sqrt(r2)
    c, sn = dx / r, dy / r
    h_obs = ((-c, -sn, 0.0), (dy / r2, -dx / r2, -1.0))
    h_tgt = ((c, sn), (-dy / r2, dx / r2))
    return r, math.atan2(dy, dx), h_obs, h_tgt


def update_rb(s, P, nu, h, r_cov, gate):
    """Kalman update with a 2-D innovation ``nu = (nu0, nu1)`` whose Jacobian ``h`` (2 rows
    of 3) acts on state indices 0-2; measurement covariance ``[[r00, r01], [r01, r11]]`` given
    as ``r_cov = (r00, r01, r11)``.

    Returns the squared Mahalanobis distance d2. When ``d2 > gate`` nothing is changed (the
    caller counts the rejection); otherwise s and P are updated in place."""
    nu0, nu1 = nu
    r00, r01, r11 = r_cov
    h0, h1 = h
    pht = []
    for row in P:
        a, b, c = row[0], row[1], row[2]
        pht.append((a * h0[0] + b * h0[1] + c * h0[2], a * h1[0] + b * h1[1] + c * h1[2]))
    s00 = h0[0] * pht[0][0] + h0[1] * pht[1][0] + h0[2] * pht[2][0] + r00
    s01 = h0[0] * pht[0][1] + h0[1] * pht[1][1] + h0[2] * pht[2][1] + r01
    s11 = h1[0] * pht[0][1] + h1[1] * pht[1][1] + h1[2] * pht[2][1] + r11
    det = s00 * s11 - s01 * s01
    if not det > 0.0:
        return math.inf
    i00, i01, i11 = s11 / det, -s01 / det, s00 / det
    d2 = nu0 * (i00 * nu0 + i01 * nu1) + nu1 * (i01 * nu0 + i11 * nu1)
    if d2 > gate:
        return d2
    k = [(p0 * i00 + p1 * i01, p0 * i01 + p1 * i11) for p0, p1 in pht]
    for i in range(5):
        ki0, ki1 = k[i]
        s[i] += ki0 * nu0 + ki1 * nu1
        row = P[i]
        for j in range(i, 5):
            v = row[j] - (ki0 * pht[j][0] + ki1 * pht[j][1])
            row[j] = v
            P[j][i] = v
    s[2] = wrap(s[2])
    return d2


class OdometryLog:
    """Zero-order-hold log of one unit's wheel odometry (t_us, v_mps, omega_radps).

    ``increment(t0_us, t1_us)`` integrates it (midpoint heading per segment) into the motion
    in the frame at t0 and the process variances of that motion."""

    def __init__(self, *, k_v=0.1, v0_mps=0.01, k_w=0.1, w0_radps=0.01, tau_s=1.0, hold_s=1.0,
                 k_sys=0.0):
        self.k_v, self.v0, self.k_w, self.w0 = k_v, v0_mps, k_w, w0_radps
        self.k_sys = k_sys  # systematic position error per metre of path (used by Track)
        self.tau_s = tau_s
        self.hold_us = int(hold_s * 1e6)
        self.t: list[int] = []
        self.v: list[float] = []
        self.w: list[float] = []

    def append(self, t_us: int, v_mps: float, omega_radps: float) -> None:
        self.t.append(t_us)
        self.v.append(v_mps)
        self.w.append(omega_radps)

    def prune(self, before_us: int) -> None:
        """Forget samples no longer needed to integrate from ``before_us`` on."""
        i = bisect_right(self.t, before_us) - 1
        if i > 64:  # amortise: trim in chunks
            del self.t[:i], self.v[:i], self.w[:i]

    def increment(self, t0_us: int, t1_us: int):
        """Returns (dx, dy, dphi, v_end, q_xy, q_phi, q_v) for the motion over [t0, t1]."""
        t, v, w = self.t, self.v, self.w
        x = y = th = 0.0
        q_xy = q_phi = 0.0
        v_end = 0.0
        i = bisect_right(t, t0_us) - 1
        a = t0_us
        n = len(t)
        while a < t1_us:
            nxt = t[i + 1] if i + 1 < n else t1_us
            b = min(nxt, t1_us)
            if i < 0:
                vi = wi = 0.0
                sv, sw = self.v0 * 10.0, self.w0 * 10.0  # no odometry yet: motion unknown-ish
            elif a - t[i] > self.hold_us:
                vi = wi = 0.0  # stale: the robot may have stopped or the link dropped
                sv, sw = self.v0 * 10.0, self.w0 * 10.0
            else:
                vi, wi = v[i], w[i]
                sv = self.k_v * abs(vi) + self.v0
                sw = self.k_w * abs(wi) + self.w0
            dt = (b - a) * 1e-6
            mid = th + 0.5 * wi * dt
            x += vi * dt * math.cos(mid)
            y += vi * dt * math.sin(mid)
            th += wi * dt
            # white speed / yaw-rate errors over a correlation time tau: variance ~ sigma^2 tau dt;
            # a heading error also displaces the position sideways by ~v dt per unit angle
            q_xy += sv * sv * self.tau_s * dt
            q_phi += sw * sw * self.tau_s * dt
            v_end = vi
            a = b
            i += 1
        # lateral growth from heading noise integrated along the path (~ v^2 q_phi T^2 / 3)
        d = math.hypot(x, y)
        q_xy += q_phi * d * d / 3.0
        sv_end = self.k_v * abs(v_end) + self.v0
        return x, y, th, v_end, q_xy, q_phi, sv_end * sv_end


class Track:
    """One unit's tracking filter. Times are integer microseconds (capture time).

    Parameters
    ----------
    q_acc : float
        Constant-velocity white-acceleration density, m^2/s^3.
    q_phi : float
        Heading random-walk density, rad^2/s (constant-velocity model).
    gate : float
        Mahalanobis gate on the squared 2-dof innovation distance.
    loss_s : float
        After this long without an accepted update the next observation re-initialises.
    jump_count : int
        This many consecutive gated-out observations that agree with each other re-initialise.
    init_speed_var : float
        Velocity variance (m^2/s^2) at initialisation.
    odometry : OdometryLog | None
        When given, the unicycle odometry model replaces constant velocity.
    """

    def __init__(self, *, q_acc=0.05, q_phi=0.01, gate=CHI2_2DOF_999, loss_s=10.0, jump_count=4,
                 init_speed_var=0.25, odometry: OdometryLog | None = None):
        self.q_acc, self.q_phi, self.gate = q_acc, q_phi, gate
        self.loss_us = int(loss_s * 1e6)
        self.jump_count = jump_count
        self.init_speed_var = init_speed_var
        self.odometry = odometry
        self.s = [0.0] * 5
        self.P = zeros5()
        self.t_us: int | None = None  # time of the state (None = not initialised)
        self.t_update_us: int | None = None  # last accepted update
        self.heading_known = False
        self.reset_counter = 0
        self.accepted = 0
        self.gated = 0
        self.confirmed = 0  # accepted position fixes since the last (re)start
        self.agreed = 0  # accepted updates of any kind since then
        self.t_start_us: int | None = None  # time of the last (re)start
        self.sources: set[int] = set()  # known units whose observations agreed since then
        self.blind_path_m = 0.0  # odometry path travelled while the heading is unknown
        self.coast_path_m = 0.0  # odometry path travelled since the last accepted update
        self._rejected: list[tuple[int, float, float, float]] = []  # (t, x, y, var) gated-out

    # --- state management -------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        return self.t_us is not None

    def initialise(self, t_us: int, x: float, y: float, *, cov_xy: Sequence[Sequence[float]],
                   phi: float | None = None, var_phi: float = HEADING_UNKNOWN_VAR,
                   source: int | tuple[int, ...] | None = None,
                   cov_xy_phi: Sequence[float] = (0.0, 0.0)) -> None:
        """(Re)start the filter at a position fix; heading unknown unless ``phi`` is given.
        ``cov_xy_phi``: the covariance of (x, y) with that heading (a resection's position
        follows from its heading). A restart of an already running filter bumps
        ``reset_counter``."""
        if self.t_us is not None:
            self.reset_counter += 1
        self.s = [x, y, 0.0 if phi is None else wrap(phi), 0.0, 0.0]
        P = zeros5()
        P[0][0], P[0][1] = cov_xy[0][0], cov_xy[0][1]
        P[1][0], P[1][1] = cov_xy[1][0], cov_xy[1][1]
        P[2][2] = HEADING_UNKNOWN_VAR if phi is None else var_phi
        if phi is not None:
            P[0][2] = P[2][0] = float(cov_xy_phi[0])
            P[1][2] = P[2][1] = float(cov_xy_phi[1])
        P[3][3] = P[4][4] = self.init_speed_var
        self.P = P
        self.heading_known = phi is not None
        self.blind_path_m = self.coast_path_m = 0.0
        self.t_us = self.t_update_us = t_us
        self.confirmed = self.agreed = 0
        self.t_start_us = t_us
        self.sources = set() if source is None else set(
            source if isinstance(source, tuple) else (source,))
        self._rejected.clear()

    def set_heading(self, phi: float, var_phi: float,
                    grad_xy: Sequence[float] = (0.0, 0.0)) -> None:
        """Give a heading to a filter that had none. ``grad_xy``: d phi / d (x, y) when the
        heading was derived from the filter's own position (eq. 10 in position form: the
        direction to a known unit less the bearing), so that its error and the position's are
        correlated: cov(phi, s_i) = sum_j grad_j P[j][i] for every other state i.
        ``var_phi`` must include grad P grad^T (else the covariance is not PSD)."""
        self.s[2] = wrap(phi)
        g0, g1 = grad_xy
        P = self.P
        for i in range(5):
            if i != 2:
                P[2][i] = P[i][2] = g0 * P[0][i] + g1 * P[1][i]
        P[2][2] = var_phi
        self.heading_known = True

    def _propagate(self, s, P, t0_us: int, t1_us: int):
        if t1_us <= t0_us:
            return s, P
        if self.odometry is None:
            return predict_cv(s, P, (t1_us - t0_us) * 1e-6, self.q_acc, self.q_phi)
        dx, dy, dphi, v_end, q_xy, q_phi, q_v = self.odometry.increment(t0_us, t1_us)
        blind = self.blind_path_m
        d = math.hypot(dx, dy)
        # a systematic error (wheel radius, track width) grows with the path, not its root:
        # (k (L + d))^2 - (k L)^2 with L the path already coasted since the last update
        k, path = self.odometry.k_sys, self.coast_path_m
        q_xy += k * k * ((path + d) ** 2 - path * path)
        if s is self.s:
            self.coast_path_m += d
            if not self.heading_known:
                self.blind_path_m += d
        return predict_odometry(s, P, (dx, dy, dphi), v_end, (q_xy, q_phi, q_v),
                                heading_known=self.heading_known, blind_path_m=blind)

    def advance(self, t_us: int) -> None:
        """Predict the state forward to ``t_us`` in place (never backwards)."""
        if self.t_us is None or t_us <= self.t_us:
            return
        self._propagate(self.s, self.P, self.t_us, t_us)
        self.t_us = t_us
        if self.odometry is not None:
            self.odometry.prune(t_us)

    def predicted(self, t_us: int):
        """The state predicted to ``t_us`` without changing the filter: (s, P) copies."""
        s = list(self.s)
        P = [list(r) for r in self.P]
        if self.t_us is not None:
            self._propagate(s, P, self.t_us, t_us)
        return s, P

    def is_confirmed(self, count: int, span_us: int) -> bool:
        """A (re)start is trusted once observations involving two different known units agreed
        with it (an update after the start included), or ``count`` position fixes over at
        least ``span_us`` (a barcode mis-read can repeat for a few frames of one camera; two
        units rarely share it)."""
        if self.agreed >= 1 and len(self.sources) >= 2:
            return True
        return (self.confirmed >= count and self.t_update_us is not None
                and self.t_update_us - self.t_start_us >= span_us)

    def lost(self, t_us: int) -> bool:
        return self.t_update_us is None or t_us - self.t_update_us > self.loss_us

    # --- updates ------------------------------------------------------------------------------
    def fuse(self, t_us: int, nu: tuple[float, float], h, r_cov: tuple[float, float, float], *,
             fix: tuple[float, float, float] | None = None, source: int | None = None,
             ci: bool = False) -> bool:
        """Advance to ``t_us`` and apply one range/bearing update: innovation ``nu``, Jacobian
        ``h`` and measurement covariance ``r_cov = (r00, r01, r11)`` as in ``update_rb``.

        ``ci``: the measurement noise includes another estimated unit's covariance whose
        correlation with this track is unknown: fuse by covariance intersection instead.

        ``fix`` is the position this observation alone implies, (x, y, variance), used to
        detect a jump: ``jump_count`` consecutive gated-out observations whose fixes agree
        re-initialise the filter there. ``source`` names the known unit involved (for
        confirmation; None when the other side is itself estimated).
        Returns True when the update was accepted."""
        self.advance(t_us)
        if ci:
            d2 = _ci_update(self, nu, h, r_cov)
        else:
            d2 = update_rb(self.s, self.P, nu, h, r_cov, self.gate)
        if d2 <= self.gate:
            self.accepted += 1
            self.agreed += 1
            if source is not None:
                self.sources.add(source)
            if fix is not None:  # only direct position fixes count towards the span rule
                self.confirmed += 1
            self.blind_path_m = 0.0  # the fix bounds what the blind path had displaced
            self.coast_path_m = 0.0
            self.t_update_us = t_us
            if fix is not None:
                # a jump shows as a run of refused fixes: only an accepted fix breaks the run
                # (the unit's own observations of others can agree with a wrong position)
                self._rejected.clear()
            return True
        self.gated += 1
        if fix is not None:
            if self.confirmed == 0:
                # an unconfirmed start disagrees with the next fix: it was likely the outlier
                self.initialise(t_us, fix[0], fix[1], cov_xy=((fix[2], 0.0), (0.0, fix[2])),
                                source=source)
                return False
            self._note_rejected(t_us, fix)
        return False

    def _note_rejected(self, t_us: int, fix) -> None:
        rej = self._rejected
        rej.append((t_us, fix[0], fix[1], fix[2]))
        if len(rej) > self.jump_count:
            del rej[0]
        if len(rej) < self.jump_count:
            return
        # consistent if each fix is within 3 sigma (plus 1 m/s of travel) of the previous one
        for (ta, xa, ya, va), (tb, xb, yb, vb) in zip(rej, rej[1:], strict=False):
            allow = 3.0 * math.sqrt(va + vb) + 1.0 * (tb - ta) * 1e-6
            if math.hypot(xb - xa, yb - ya) > allow:
                return
        t, x, y, var = rej[-1]
        self.initialise(t, x, y, cov_xy=((var, 0.0), (0.0, var)))


_CI_OMEGAS = (0.2, 0.35, 0.5, 0.65, 0.8)


def _ci_update(trk: Track, nu, h, r_cov) -> float:
    """Covariance intersection of the track with one measurement of unknown correlation:
    P^-1 = w P^-1 + (1 - w) H^T R^-1 H, i.e. the Kalman update of the prior P / w with the
    noise R / (1 - w); w from a small grid (and w = 1, the prior itself), minimising the
    position determinant, so the track never ends up less certain than before. The gate is
    tested on the plain innovation. Returns d2 (state changed only when d2 <= gate)."""
    s0, p0 = trk.s, trk.P
    d2 = update_rb(list(s0), [list(r) for r in p0], nu, h, r_cov, -1.0)
    if d2 > trk.gate:
        return d2
    r00, r01, r11 = r_cov
    best = (p0[0][0] * p0[1][1] - p0[0][1] * p0[1][0], s0, p0)  # w = 1: keep the prior
    for w in _CI_OMEGAS:
        s = list(s0)
        P = [[v / w for v in row] for row in p0]
        f = 1.0 / (1.0 - w)
        update_rb(s, P, nu, h, (r00 * f, r01 * f, r11 * f), math.inf)
        det = P[0][0] * P[1][1] - P[0][1] * P[1][0]
        if det < best[0]:
            best = (det, s, P)
    P = best[2]
    if P[2][2] > HEADING_UNKNOWN_VAR:
        # CI inflates what the measurement does not see (P / w): repeated, it would blow the
        # heading variance up without bound; no heading is less known than "unknown"
        f = math.sqrt(HEADING_UNKNOWN_VAR / P[2][2])
        for i in range(5):
            P[2][i] *= f
            P[i][2] = P[2][i]
        P[2][2] = HEADING_UNKNOWN_VAR
    trk.s, trk.P = best[1], P
    return d2

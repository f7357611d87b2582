"""Tracking filter: the Kalman algebra against numpy, gating, resets, and consistency (NEES)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from colloc.fusion import track as tk


def _random_spd(rng, n=5):
    a = rng.normal(size=(n, n))
    return a @ a.T + n * np.eye(n) * 0.1


def _as_lists(P):
    return [list(map(float, row)) for row in P]


def test_wrap_matches_convention():
    for a in (-7.0, -math.pi, -1.0, 0.0, 1.0, math.pi, 3 * math.pi, 10.0):
        w = tk.wrap(a)
        assert -math.pi < w <= math.pi
        assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-12)
        assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-12)


def test_predict_cv_matches_numpy():
    rng = np.random.default_rng(1)
    P0 = _random_spd(rng)
    s0 = rng.normal(size=5)
    dt, q, qphi = 0.37, 0.2, 0.03
    s, P = tk.predict_cv(list(s0), _as_lists(P0), dt, q, qphi)
    F = np.eye(5)
    F[0, 3] = F[1, 4] = dt
    Q = np.zeros((5, 5))
    for p, v in ((0, 3), (1, 4)):
        Q[p, p] = q * dt**3 / 3
        Q[p, v] = Q[v, p] = q * dt**2 / 2
        Q[v, v] = q * dt
    Q[2, 2] = qphi * dt
    np.testing.assert_allclose(s, F @ s0, rtol=1e-13)
    np.testing.assert_allclose(np.array(P), F @ P0 @ F.T + Q, rtol=1e-12, atol=1e-14)


def _motion(state, d):
    """Reference unicycle step in the form predict_odometry implements (numeric Jacobian)."""
    x, y, phi = state
    dx, dy, dphi = d
    c, s = math.cos(phi), math.sin(phi)
    return np.array([x + c * dx - s * dy, y + s * dx + c * dy, phi + dphi])


def test_predict_odometry_matches_numeric_jacobian():
    rng = np.random.default_rng(2)
    P0 = _random_spd(rng)
    s0 = [1.0, -2.0, 0.7, 0.0, 0.0]
    d = (0.3, 0.05, 0.2)
    v_end, qxy, qphi, qv = 0.25, 1e-3, 2e-4, 1e-3
    s, P = tk.predict_odometry(list(s0), _as_lists(P0), d, v_end, (qxy, qphi, qv))
    # numeric Jacobian of (x, y, phi, vx, vy) over the state
    def f(st):
        xyphi = _motion(st[:3], d)
        return np.array([*xyphi, v_end * math.cos(xyphi[2]), v_end * math.sin(xyphi[2])])
    J = np.zeros((5, 5))
    eps = 1e-7
    for j in range(5):
        e = np.zeros(5)
        e[j] = eps
        J[:, j] = (f(np.array(s0) + e) - f(np.array(s0) - e)) / (2 * eps)
    # heading noise enters before the velocity is derived from the new heading, so it reaches
    # the velocity rows too: Q = diag(qxy, qxy, 0, qv, qv) + b qphi b^T, b = d state / d phi'
    phi1 = s0[2] + d[2]
    b = np.array([0.0, 0.0, 1.0, -v_end * math.sin(phi1), v_end * math.cos(phi1)])
    Q = np.diag([qxy, qxy, 0.0, qv, qv]) + qphi * np.outer(b, b)
    np.testing.assert_allclose(s, f(np.array(s0)), atol=1e-12)
    np.testing.assert_allclose(np.array(P), J @ P0 @ J.T + Q, rtol=1e-6, atol=1e-9)


def test_unknown_heading_grows_with_the_blind_path_not_as_a_walk():
    P = tk.zeros5()
    s = [0.0] * 5
    blind = 0.0
    for _ in range(10):  # ten 0.1 m steps of unknown direction: bound 1 m, variance 1 m^2
        tk.predict_odometry(s, P, (0.1, 0.0, 0.0), 0.1, (0.0, 0.0, 0.0), heading_known=False,
                            blind_path_m=blind)
        blind += 0.1
    assert P[0][0] == pytest.approx(1.0)
    assert P[1][1] == pytest.approx(1.0)


def test_update_rb_matches_kalman_formula():
    rng = np.random.default_rng(3)
    P0 = _random_spd(rng)
    s0 = rng.normal(size=5)
    H3 = rng.normal(size=(2, 3))
    H = np.zeros((2, 5))
    H[:, :3] = H3
    R = np.array([[0.02, 0.003], [0.003, 0.01]])
    nu = np.array([0.05, -0.02])
    s, P = list(s0), _as_lists(P0)
    d2 = tk.update_rb(s, P, (nu[0], nu[1]), H3.tolist(), (R[0, 0], R[0, 1], R[1, 1]), 1e9)
    S = H @ P0 @ H.T + R
    K = P0 @ H.T @ np.linalg.inv(S)
    expect_s = s0 + K @ nu
    expect_s[2] = tk.wrap(expect_s[2])
    np.testing.assert_allclose(s, expect_s, rtol=1e-10)
    np.testing.assert_allclose(np.array(P), (np.eye(5) - K @ H) @ P0, rtol=1e-9, atol=1e-12)
    assert d2 == pytest.approx(nu @ np.linalg.solve(S, nu))


def test_update_rb_gated_leaves_state_alone():
    P0 = _as_lists(np.eye(5) * 0.01)
    s0 = [1.0, 2.0, 0.0, 0.0, 0.0]
    s, P = list(s0), [list(r) for r in P0]
    d2 = tk.update_rb(s, P, (5.0, 0.0), ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)), (0.01, 0.0, 0.01),
                      tk.CHI2_2DOF_999)
    assert d2 > tk.CHI2_2DOF_999
    assert s == s0 and P == P0


# --- Track behaviour, fed by a known observer at the origin ------------------------------------
ANCHOR = (0.0, 0.0, 0.0)


def _fuse_xy(trk, t_us, x, y, var_r=1e-3, var_b=1e-4):
    """Observation of a target at (x, y) by the anchor at the origin (heading 0), exact."""
    rng, brg = math.hypot(x, y), math.atan2(y, x)
    trk.advance(t_us)
    r, direction, _, h_tgt = tk.rb_jacobian(0.0, 0.0, trk.s[0], trk.s[1])
    h = ((h_tgt[0][0], h_tgt[0][1], 0.0), (h_tgt[1][0], h_tgt[1][1], 0.0))
    var_fix = var_r + rng * rng * var_b
    return trk.fuse(t_us, (rng - r, tk.wrap(brg - direction)), h, (var_r, 0.0, var_b),
                    fix=(x, y, var_fix))


def test_outliers_are_gated_and_counted():
    trk = tk.Track()
    trk.initialise(0, 3.0, 1.0, cov_xy=((1e-3, 0.0), (0.0, 1e-3)))
    for k in range(1, 20):
        assert _fuse_xy(trk, k * 100_000, 3.0, 1.0)
    assert trk.gated == 0
    s_before = list(trk.s)
    assert not _fuse_xy(trk, 2_000_000, 6.0, 4.0)  # 4 m off: a mis-read
    assert trk.gated == 1
    assert math.hypot(trk.s[0] - s_before[0], trk.s[1] - s_before[1]) < 1e-3
    assert _fuse_xy(trk, 2_100_000, 3.0, 1.0)
    assert trk.reset_counter == 0


def test_jump_reinitialises_and_bumps_reset_counter():
    trk = tk.Track(jump_count=4)
    trk.initialise(0, 3.0, 1.0, cov_xy=((1e-3, 0.0), (0.0, 1e-3)))
    for k in range(1, 20):
        _fuse_xy(trk, k * 100_000, 3.0, 1.0)
    # the unit was picked up and put down 3 m away: consistent fixes that the gate refuses
    results = [_fuse_xy(trk, 2_000_000 + k * 100_000, 3.0, 4.0) for k in range(4)]
    assert results == [False] * 4
    assert trk.reset_counter == 1
    assert math.hypot(trk.s[0] - 3.0, trk.s[1] - 4.0) < 0.05
    assert _fuse_xy(trk, 2_500_000, 3.0, 4.0)


def test_inconsistent_outliers_do_not_reset():
    trk = tk.Track(jump_count=3)
    trk.initialise(0, 3.0, 1.0, cov_xy=((1e-3, 0.0), (0.0, 1e-3)))
    for k in range(1, 10):
        _fuse_xy(trk, k * 100_000, 3.0, 1.0)
    for k, (x, y) in enumerate([(6.0, 1.0), (3.0, 5.0), (0.5, -2.0), (7.0, 7.0)]):
        assert not _fuse_xy(trk, 1_000_000 + k * 100_000, x, y)
    assert trk.reset_counter == 0 and trk.gated == 4


def test_unconfirmed_start_is_replaced_by_the_next_fix():
    trk = tk.Track()
    trk.initialise(0, 9.0, 9.0, cov_xy=((1e-3, 0.0), (0.0, 1e-3)))  # started on a mis-read
    assert not _fuse_xy(trk, 100_000, 3.0, 1.0)
    assert trk.reset_counter == 1 and trk.confirmed == 0
    assert math.hypot(trk.s[0] - 3.0, trk.s[1] - 1.0) < 1e-9
    assert _fuse_xy(trk, 200_000, 3.0, 1.0) and trk.confirmed == 1


def test_lost_after_loss_time():
    trk = tk.Track(loss_s=2.0)
    trk.initialise(0, 1.0, 1.0, cov_xy=((1e-3, 0.0), (0.0, 1e-3)))
    assert not trk.lost(1_900_000)
    assert trk.lost(2_100_000)


def test_predicted_does_not_change_the_filter():
    trk = tk.Track()
    trk.initialise(0, 1.0, 1.0, cov_xy=((1e-3, 0.0), (0.0, 1e-3)))
    trk.s[3] = 0.5
    s, P = trk.predicted(2_000_000)
    assert s[0] == pytest.approx(2.0)
    assert trk.s[0] == 1.0 and trk.t_us == 0
    assert P[0][0] > trk.P[0][0]


def test_odometry_log_integrates_an_arc():
    log = tk.OdometryLog()
    for k in range(101):  # 10 s at v = 0.2 m/s, omega = pi/10: a half circle of radius 0.637
        log.append(k * 100_000, 0.2, math.pi / 10.0)
    dx, dy, dphi, v_end, q_xy, q_phi, q_v = log.increment(0, 10_000_000)
    radius = 0.2 / (math.pi / 10.0)
    assert dphi == pytest.approx(math.pi)
    assert dx == pytest.approx(0.0, abs=1e-3)
    assert dy == pytest.approx(2 * radius, rel=1e-3)
    assert v_end == 0.2 and q_xy > 0 and q_phi > 0 and q_v > 0


# --- consistency: NEES inside the 95% band on simulated trajectories ---------------------------
def _simulate_cv(rng, n_steps, dt, q_acc):
    """A constant-velocity trajectory driven by exactly the model's white acceleration."""
    Q1 = q_acc * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    L = np.linalg.cholesky(Q1)
    x = np.zeros((n_steps, 4))  # x, y, vx, vy
    x[0] = [4.0, 2.0, 0.1, -0.05]
    for k in range(1, n_steps):
        for p, v in ((0, 2), (1, 3)):
            w = L @ rng.normal(size=2)
            x[k, p] = x[k - 1, p] + dt * x[k - 1, v] + w[0]
            x[k, v] = x[k - 1, v] + w[1]
    return x


def test_nees_in_95_percent_band_cv():
    rng = np.random.default_rng(42)
    runs, n, dt, q_acc = 40, 60, 0.5, 0.02
    # observers well outside the area the target wanders in (an EKF needs range >> its error)
    anchors = [(-4.0, -4.0, 0.0), (12.0, -4.0, 1.0), (4.0, 10.0, -2.0)]
    var_r, var_b = 0.05**2, 0.01**2
    nees = np.zeros((runs, n))
    for m in range(runs):
        truth = _simulate_cv(rng, n, dt, q_acc)
        trk = tk.Track(q_acc=q_acc, gate=1e12)
        for k in range(n):
            t_us = int(round(k * dt * 1e6))
            ox, oy, ophi = anchors[k % len(anchors)]
            dx, dy = truth[k, 0] - ox, truth[k, 1] - oy
            rng_m = math.hypot(dx, dy) + rng.normal() * math.sqrt(var_r)
            brg = math.atan2(dy, dx) - ophi + rng.normal() * math.sqrt(var_b)
            if k == 0:
                # first fix from the observation itself (eq. 3-7 covariance)
                ang = ophi + brg
                c, s = math.cos(ang), math.sin(ang)
                vp = rng_m**2 * var_b
                cov = ((var_r * c * c + vp * s * s, (var_r - vp) * c * s),
                       ((var_r - vp) * c * s, var_r * s * s + vp * c * c))
                trk.initialise(t_us, ox + rng_m * c, oy + rng_m * s, cov_xy=cov)
            else:
                trk.advance(t_us)
                r, direction, _, h_tgt = tk.rb_jacobian(ox, oy, trk.s[0], trk.s[1])
                h = ((h_tgt[0][0], h_tgt[0][1], 0.0), (h_tgt[1][0], h_tgt[1][1], 0.0))
                trk.fuse(t_us, (rng_m - r, tk.wrap(brg - (direction - ophi))), h,
                         (var_r, 0.0, var_b))
            e = np.array([trk.s[0] - truth[k, 0], trk.s[1] - truth[k, 1]])
            P = np.array([trk.P[0][:2], trk.P[1][:2]])
            nees[m, k] = e @ np.linalg.solve(P, e)
    mean = nees[:, 5:].mean(axis=0)  # skip the start-up transient from the unknown velocity
    lo, hi = chi2.ppf([0.025, 0.975], 2 * runs) / runs
    inside = np.mean((mean >= lo) & (mean <= hi))
    assert inside >= 0.85, (inside, mean.min(), mean.max())
    assert lo < nees[:, 5:].mean() < hi


def test_covariance_intersection_never_makes_the_heading_less_known_than_unknown():
    # CI fuses P / w: whatever the measurement does not see (here the heading: a position fix)
    # is inflated by 1 / w each time; repeated, it must stop at "unknown", finite
    trk = tk.Track()
    trk.initialise(0, 3.0, 1.0, cov_xy=((1e-2, 0.0), (0.0, 1e-2)), phi=0.3, var_phi=0.5)
    for k in range(1, 200):
        trk.advance(k * 10_000)
        r, direction, _, h_tgt = tk.rb_jacobian(0.0, 0.0, trk.s[0], trk.s[1])
        h = ((h_tgt[0][0], h_tgt[0][1], 0.0), (h_tgt[1][0], h_tgt[1][1], 0.0))
        assert trk.fuse(k * 10_000, (math.hypot(3.0, 1.0) - r,
                                     tk.wrap(math.atan2(1.0, 3.0) - direction)), h,
                        (1e-3, 0.0, 1e-4), ci=True)
        assert trk.P[2][2] <= tk.HEADING_UNKNOWN_VAR
    P = np.array(trk.P)
    assert np.all(np.isfinite(P)) and np.all(np.linalg.eigvalsh(P) > -1e-12)

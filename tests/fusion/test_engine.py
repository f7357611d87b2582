"""FusionEngine: validation and counters, out-of-order handling, determinism, heading,
odometry-driven tracking and its consistency on a simulated unicycle."""

from __future__ import annotations

import dataclasses
import math
import random
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.stats import chi2

from colloc.base.errors import ConfigError
from colloc.base.types import Observation, Pose2, PoseEstimate, wrap_angle
from colloc.fusion.engine import FusionEngine

ANCHORS = {1: (-3.0, -3.0, 0.3), 2: (9.0, -3.0, 2.0), 3: (3.0, 8.0, -1.5)}
VAR_R, VAR_B = 0.03**2, 0.005**2


def _anchor_estimates():
    return {uid: PoseEstimate(uid, 0, Pose2(*p), np.diag([1e-6, 1e-6, 1e-6]))
            for uid, p in ANCHORS.items()}


def _unicycle(n, dt, seed=0):
    """A smooth unicycle path: poses (n, 3) and the true (v, omega) (n, 2)."""
    rng = np.random.default_rng(seed)
    pose = np.zeros((n, 3))
    vw = np.zeros((n, 2))
    pose[0] = [3.0, 2.0, 0.4]
    for k in range(n):
        t = k * dt
        vw[k] = [0.25 + 0.05 * math.sin(0.2 * t), 0.25 * math.sin(0.13 * t) + 0.02 * rng.normal()]
        if k + 1 < n:
            x, y, phi = pose[k]
            mid = phi + 0.5 * vw[k, 1] * dt
            pose[k + 1] = [x + vw[k, 0] * dt * math.cos(mid), y + vw[k, 0] * dt * math.sin(mid),
                           phi + vw[k, 1] * dt]
    return pose, vw


def _obs_of(pose, t_us, rng, observer, target=4, toward=False):
    """Noisy observation between anchor ``observer`` and the unit at ``pose``; ``toward``:
    the unit observes the anchor."""
    ax, ay, aphi = ANCHORS[observer]
    x, y, phi = pose
    if toward:
        dx, dy, ref, o, t = ax - x, ay - y, phi, target, observer
    else:
        dx, dy, ref, o, t = x - ax, y - ay, aphi, observer, target
    r = math.hypot(dx, dy) + rng.normal() * math.sqrt(VAR_R)
    b = wrap_angle(math.atan2(dy, dx) - ref + rng.normal() * math.sqrt(VAR_B))
    return Observation(o, t, int(t_us), r, b, VAR_R, VAR_B)


def _stream(n=300, dt=0.1, seed=1, with_odometry=False):
    """Time-ordered inputs: ('obs', Observation) / ('odo', (t, v, w)) and the truth."""
    rng = np.random.default_rng(seed)
    pose, vw = _unicycle(n, dt, seed)
    items = []
    for k in range(n):
        t_us = int(round(k * dt * 1e6))
        if with_odometry:
            noisy = vw[k] + rng.normal(size=2) * [0.01, 0.01]
            items.append(("odo", (t_us, float(noisy[0]), float(noisy[1]))))
        if k % 3 == 0:
            items.append(("obs", _obs_of(pose[k], t_us, rng, 1 + (k // 3) % 3)))
        if k % 3 == 1:
            items.append(("obs", _obs_of(pose[k], t_us, rng, 1 + (k // 3) % 3, toward=True)))
    return items, pose


def _feed(eng, items):
    for kind, item in items:
        if kind == "obs":
            eng.add_observation(item)
        else:
            eng.add_odometry(4, *item)


# --- validation ---------------------------------------------------------------------------------
def _raw(**kw):
    base = dict(observer_id=1, target_id=4, t_capture_us=1000, range_m=3.0, bearing_rad=0.1,
                var_range_m2=VAR_R, var_bearing_rad2=VAR_B)
    base.update(kw)
    return SimpleNamespace(**base)  # bypasses Observation's own checks, like a decoded packet


@pytest.mark.parametrize("bad, counter", [
    (dict(range_m=float("nan")), "rejected_nonfinite"),
    (dict(bearing_rad=float("inf")), "rejected_nonfinite"),
    (dict(var_range_m2=float("nan")), "rejected_nonfinite"),
    (dict(range_m=-0.5), "rejected_negative_range"),
    (dict(var_range_m2=0.0), "rejected_variance"),
    (dict(var_bearing_rad2=-1e-4), "rejected_variance"),
    (dict(target_id=99), "rejected_unknown_unit"),
    (dict(observer_id=77), "rejected_unknown_unit"),
    (dict(target_id=1), "rejected_self"),
    (dict(range_m="three"), "rejected_nonfinite"),
])
def test_bad_input_is_a_counted_rejection(bad, counter):
    eng = FusionEngine([1, 2, 3, 4], _anchor_estimates())
    assert eng.add_observation(_raw(**bad)) is False
    assert eng.counters[counter] == 1
    assert eng.estimate(4, 2000) is None  # nothing reached the filter


def test_anchor_pair_and_uninitialised_are_counted():
    eng = FusionEngine([1, 2, 3, 4], _anchor_estimates())
    assert not eng.add_observation(_raw(observer_id=1, target_id=2))
    assert eng.counters["rejected_anchor_pair"] == 1
    # the unit observing an anchor before anyone has placed it: a circle, not a fix
    assert not eng.add_observation(_raw(observer_id=4, target_id=1))
    assert eng.counters["uninitialised"] == 1


def test_unit_seeing_two_anchors_is_placed_by_resection():
    """A unit that nobody observes but that sees two known units is placed, heading included."""
    eng = FusionEngine([1, 2, 3, 4], _anchor_estimates())
    rng = np.random.default_rng(4)
    pose = (3.0, 2.0, 0.4)
    assert not eng.add_observation(_obs_of(pose, 0, rng, 1, toward=True))  # one: a circle
    assert eng.add_observation(_obs_of(pose, 50_000, rng, 2, toward=True))  # two: a pose
    est = eng.estimate(4, 50_000)
    assert math.hypot(est.pose.x_m - pose[0], est.pose.y_m - pose[1]) < 0.1
    assert abs(wrap_angle(est.pose.phi_rad - pose[2])) < 0.02
    assert eng.heading_known(4) and not est.valid  # placed, not yet confirmed
    assert eng.add_observation(_obs_of(pose, 100_000, rng, 3, toward=True))
    est = eng.estimate(4, 100_000)
    assert est.valid and eng.counters["initialised"] == 1
    e = np.array([est.pose.x_m - pose[0], est.pose.y_m - pose[1],
                  wrap_angle(est.pose.phi_rad - pose[2])])
    assert e @ np.linalg.solve(est.cov, e) < chi2.ppf(0.999, 3)  # its covariance covers it


def test_resection_refuses_disagreeing_sightings():
    eng = FusionEngine([1, 2, 3, 4], _anchor_estimates())
    rng = np.random.default_rng(4)
    pose = (3.0, 2.0, 0.4)
    eng.add_observation(_obs_of(pose, 0, rng, 1, toward=True))
    wrong = dataclasses.replace(_obs_of(pose, 50_000, rng, 2, toward=True), range_m=1.0)
    assert not eng.add_observation(wrong)  # anchors 1 and 2 cannot both fit these ranges
    assert eng.estimate(4, 50_000) is None and eng.counters["uninitialised"] == 2


def test_unknown_option_is_a_config_error():
    with pytest.raises(ConfigError):
        FusionEngine([1, 2], bogus=3)
    with pytest.raises(ConfigError):
        FusionEngine([1, 2], motion="teleport")
    with pytest.raises(ConfigError):
        FusionEngine([1, 2], gate=float("nan"))


def test_estimate_before_first_fix_and_for_anchors():
    eng = FusionEngine([1, 2, 3, 4], _anchor_estimates())
    assert eng.estimate(4, 0) is None
    a = eng.estimate(2, 5_000_000)
    assert (a.pose.x_m, a.pose.y_m) == ANCHORS[2][:2] and a.valid
    assert set(eng.estimates(0)) == {1, 2, 3}
    with pytest.raises(ConfigError):
        eng.estimate(42, 0)


# --- tracking quality ---------------------------------------------------------------------------
@pytest.mark.parametrize("motion", ["cv", "odometry"])
def test_tracks_position_and_heading(motion):
    items, pose = _stream(with_odometry=motion == "odometry")
    eng = FusionEngine([1, 2, 3, 4], _anchor_estimates(), motion=motion)
    errs, herrs = [], []
    for kind, item in items:
        _feed(eng, [(kind, item)])
        if kind == "obs" and item.t_capture_us > 5_000_000:
            est = eng.estimate(4, item.t_capture_us)
            k = int(round(item.t_capture_us / 1e5))
            errs.append(math.hypot(est.pose.x_m - pose[k, 0], est.pose.y_m - pose[k, 1]))
            herrs.append(abs(wrap_angle(est.pose.phi_rad - pose[k, 2])))
            assert est.valid and np.all(np.isfinite(est.cov))
    assert eng.heading_known(4)
    assert np.median(errs) < 0.05
    assert np.median(herrs) < 0.05
    assert eng.counters["resets"] == 0
    assert eng.counters["accepted"] > 150


def test_odometry_nees_in_band():
    """Pose NEES (x, y, phi; 3 dof) averaged over Monte Carlo runs stays in the 95% band."""
    runs = 25
    per_time = []
    for seed in range(runs):
        items, pose = _stream(n=200, seed=100 + seed, with_odometry=True)
        eng = FusionEngine([1, 2, 3, 4], _anchor_estimates(), motion="odometry",
                           odo_k_v=0.0, odo_v0_mps=0.01, odo_k_w=0.0, odo_w0_radps=0.01,
                           odo_tau_s=0.1)
        row = []
        for kind, item in items:
            _feed(eng, [(kind, item)])
            if kind == "odo" and item[0] % 1_000_000 == 0 and item[0] >= 4_000_000:
                est = eng.estimate(4, item[0])
                k = int(round(item[0] / 1e5))
                e = np.array([est.pose.x_m - pose[k, 0], est.pose.y_m - pose[k, 1],
                              wrap_angle(est.pose.phi_rad - pose[k, 2])])
                row.append(float(e @ np.linalg.solve(est.cov, e)))
        per_time.append(row)
    nees = np.array(per_time)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * runs) / runs
    mean = nees.mean(axis=0)
    assert np.mean((mean >= lo) & (mean <= hi)) >= 0.8, mean
    # a filter that ignored the odometry noise would sit far above the band
    assert mean.mean() < hi


def test_correlated_errors_deweight_a_burst():
    """Ten readings of one pair 0.1 s apart carry about one reading's worth of information when
    the errors are correlated; fused as independent they would shrink the variance ~10x."""
    covs = {}
    for corr in (0.0, 0.9):
        eng = FusionEngine([1, 2, 3, 4], _anchor_estimates(), range_corr=corr, range_corr_s=5.0,
                           bearing_corr=corr, bearing_corr_s=5.0)
        for k in range(10):
            eng.add_observation(Observation(1, 4, k * 100_000, 6.0, 0.7, VAR_R, VAR_B))
        covs[corr] = np.linalg.det(eng.estimate(4, 900_000).cov[:2, :2])
    assert covs[0.9] > 5.0 * covs[0.0]
    with pytest.raises(ConfigError):
        FusionEngine([1, 4], range_corr=1.0)


def test_outlier_is_gated_not_fused():
    items, pose = _stream(n=120)
    eng = FusionEngine([1, 2, 3, 4], _anchor_estimates())
    _feed(eng, items)
    before = eng.estimate(4, 12_000_000)
    bad = Observation(1, 4, 12_000_000, 25.0, 1.0, VAR_R, VAR_B)  # a mis-read barcode
    assert eng.add_observation(bad) is False
    assert eng.counters["gated"] == 1
    after = eng.estimate(4, 12_000_000)
    assert math.hypot(after.pose.x_m - before.pose.x_m, after.pose.y_m - before.pose.y_m) < 1e-9


def test_coasting_estimate_turns_invalid():
    items, _ = _stream(n=60)
    eng = FusionEngine([1, 2, 3, 4], _anchor_estimates(), max_coast_s=2.0)
    _feed(eng, items)
    t_last = items[-1][1].t_capture_us
    assert eng.estimate(4, t_last).valid
    late = eng.estimate(4, t_last + 3_000_000)
    assert not late.valid and late.t_us == t_last + 3_000_000
    assert late.cov[0, 0] > eng.estimate(4, t_last).cov[0, 0]


# --- order and determinism ----------------------------------------------------------------------
def test_out_of_order_without_buffer_is_rejected():
    items, _ = _stream(n=60)
    eng = FusionEngine([1, 2, 3, 4], _anchor_estimates())
    _feed(eng, items)
    late = Observation(2, 4, 1_000_000, 4.0, 0.5, VAR_R, VAR_B)
    assert eng.add_observation(late) is False
    assert eng.counters["rejected_out_of_order"] == 1


def _snapshot(eng, t_us):
    est = eng.estimate(4, t_us)
    return (est.pose.x_m, est.pose.y_m, est.pose.phi_rad, est.cov.tobytes(), est.valid)


def test_reorder_buffer_matches_sorted_input():
    items, _ = _stream(n=200, with_odometry=True)
    shuffled = list(items)
    rnd = random.Random(5)
    # swap disjoint pairs two apart: out of order by up to ~0.2 s, within the 0.5 s buffer
    for i in range(0, len(shuffled) - 2, 4):
        if rnd.random() < 0.5:
            shuffled[i], shuffled[i + 2] = shuffled[i + 2], shuffled[i]
    sorted_eng = FusionEngine([1, 2, 3, 4], _anchor_estimates(), motion="odometry")
    _feed(sorted_eng, items)
    buf_eng = FusionEngine([1, 2, 3, 4], _anchor_estimates(), motion="odometry",
                           reorder_lag_s=0.5)
    _feed(buf_eng, shuffled)
    buf_eng.flush()
    assert buf_eng.counters["rejected_out_of_order"] == 0
    assert buf_eng.counters["accepted"] == sorted_eng.counters["accepted"]
    assert _snapshot(buf_eng, 20_000_000) == _snapshot(sorted_eng, 20_000_000)


def test_deterministic_bit_identical():
    items, _ = _stream(n=150, with_odometry=True)
    snaps = []
    for _ in range(2):
        eng = FusionEngine([1, 2, 3, 4], _anchor_estimates(), motion="odometry")
        _feed(eng, items)
        snaps.append([_snapshot(eng, t) for t in (10_000_000, 15_000_000, 16_500_000)])
        snaps[-1].append(tuple(sorted(eng.counters.items())))
    assert snaps[0] == snaps[1]


# --- moving anchors and mutual observations between estimated units -----------------------------
def test_moving_anchor_is_interpolated_at_capture_time():
    eng = FusionEngine([1, 4], anchor_hold_s=0.5)
    for k in range(11):  # anchor 1 drives along +x at 1 m/s
        eng.set_anchor(PoseEstimate(1, k * 1_000_000, Pose2(float(k), 0.0, 0.0),
                                    np.eye(3) * 1e-6))
    a = eng.estimate(1, 2_500_000)
    assert a.pose.x_m == pytest.approx(2.5) and a.valid
    assert not eng.estimate(1, 12_000_000).valid  # beyond the hold: stale
    # target at (5, 3), seen from the anchor at t = 2.5 s when the anchor is at (2.5, 0)
    r, b = math.hypot(2.5, 3.0), math.atan2(3.0, 2.5)
    assert eng.add_observation(Observation(1, 4, 2_500_000, r, b, VAR_R, VAR_B))
    est = eng.estimate(4, 2_500_000)
    assert est.pose.x_m == pytest.approx(5.0, abs=1e-6)
    assert est.pose.y_m == pytest.approx(3.0, abs=1e-6)
    late = Observation(1, 4, 12_000_000, r, b, VAR_R, VAR_B)
    assert not eng.add_observation(late)
    assert eng.counters["rejected_anchor_stale"] == 1
    old = PoseEstimate(1, 5_000_000, Pose2(0.0, 0.0, 0.0), np.eye(3))
    assert not eng.set_anchor(old)


def test_mutual_observation_between_estimated_units():
    eng = FusionEngine([1, 2, 3, 4, 5], _anchor_estimates())
    rng = np.random.default_rng(9)
    p4, p5 = (3.0, 2.0, 0.4), (5.0, 4.0, -2.0)
    t = 0
    for k in range(40):  # unit 4 well placed (and its heading known) from all three anchors
        t = k * 100_000
        eng.add_observation(_obs_of(p4, t, rng, 1 + k % 3, target=4))
        eng.add_observation(_obs_of(p4, t + 10, rng, 1 + (k + 1) % 3, target=4, toward=True))
    for k in range(3):  # unit 5 only glimpsed by the far anchor 1, through a poor sensor
        glimpse = _obs_of(p5, t + 20 + k, rng, 1, target=5)
        eng.add_observation(dataclasses.replace(glimpse, var_range_m2=0.3**2,
                                                var_bearing_rad2=0.05**2))
    det = [np.linalg.det(eng.estimate(u, t + 100).cov[:2, :2]) for u in (4, 5)]
    dx, dy = p5[0] - p4[0], p5[1] - p4[1]
    obs = Observation(4, 5, t + 100, math.hypot(dx, dy),
                      wrap_angle(math.atan2(dy, dx) - p4[2]), VAR_R, VAR_B)
    acc = eng.counters["accepted"]
    assert eng.add_observation(obs)
    assert eng.counters["accepted"] == acc + 1  # the pair counts once
    after = [np.linalg.det(eng.estimate(u, t + 100).cov[:2, :2]) for u in (4, 5)]
    assert after[1] < 0.5 * det[1]  # the poorly placed unit gains from its well placed peer
    assert after[0] <= det[0] * (1 + 1e-12)  # covariance intersection never loses certainty
    for u, p in ((4, p4), (5, p5)):
        est = eng.estimate(u, t + 100)
        assert math.hypot(est.pose.x_m - p[0], est.pose.y_m - p[1]) < 0.1


def test_own_sightings_do_not_confirm_a_misread_start():
    # anchor 1 mis-reads a barcode: "unit 4 at (2, 0)"; unit 4 (really at (5, 3), heading 0)
    # then sees anchor 2 at (5, 0) at a range that (2, 0) also fits. Its heading is derived
    # from those sightings about the wrong start, so its bearings agree by construction: they
    # must not confirm the start (before the fix they did: a 3.6 m error was marked valid)
    anchors = {1: PoseEstimate(1, 0, Pose2(0.0, 0.0, 0.0), np.eye(3) * 1e-6),
               2: PoseEstimate(2, 0, Pose2(5.0, 0.0, 0.0), np.eye(3) * 1e-6)}
    eng = FusionEngine([1, 2, 4], anchors)
    assert eng.add_observation(Observation(1, 4, 0, 2.0, 0.0, 1e-4, 1e-5))
    for k in range(1, 4):
        assert eng.add_observation(Observation(4, 2, k * 50_000, 3.0, -math.pi / 2, 1e-4, 1e-5))
    est = eng.estimate(4, 150_000)
    assert math.hypot(est.pose.x_m - 2.0, est.pose.y_m) < 0.05  # still at the mis-read
    assert math.sqrt(est.cov[1, 1]) < 0.125  # precise enough to pass the std test ...
    assert not est.valid  # ... but not confirmed


def test_first_fix_uses_the_observers_full_pose_covariance():
    """A (re)start from one known unit's sighting is eq. 7 with that unit's full 3x3 pose
    covariance: a calibrated anchor's position-heading cross terms are kept."""
    from colloc.fusion.gaussian import ObserverPose, polar_to_position

    p_s = np.array([[1.0e-4, -1.1e-4, 5.4e-5], [-1.1e-4, 4.4e-4, -1.75e-4],
                    [5.4e-5, -1.75e-4, 7.4e-5]])  # as calibrate-pose gives (correlated)
    anchor = PoseEstimate(1, 0, Pose2(1.0, 2.0, 0.3), p_s)
    for bearing in (0.0, math.pi):  # ahead of the anchor and behind it
        eng = FusionEngine([1, 4], {1: anchor})
        obs = Observation(1, 4, 0, 4.0, bearing, VAR_R, VAR_B)
        assert eng.add_observation(obs)
        _, want = polar_to_position(4.0, bearing, var_range_m2=VAR_R, var_bearing_rad2=VAR_B,
                                    observer=ObserverPose([1.0, 2.0], 0.3, cov_pose=p_s))
        np.testing.assert_allclose(eng.estimate(4, 0).cov[:2, :2], want, rtol=1e-9)


def test_heading_from_own_sighting_is_correlated_with_position():
    """Heading = direction to a known unit - bearing: its error follows the unit's position
    error, so the two are correlated (cov = P grad); the 3x3 stays positive definite."""
    eng = FusionEngine([1, 2, 4], {1: PoseEstimate(1, 0, Pose2(0.0, 0.0, 0.0),
                                                   np.diag([1e-6, 1e-6, 1e-6]))})
    pose = (4.0, 1.0, 2.5)
    d = np.array([0.0 - pose[0], 0.0 - pose[1]])
    # anchor 1 sees unit 4 (placed, heading unknown), then unit 4 sees anchor 1 (heading)
    assert eng.add_observation(Observation(1, 4, 0, float(np.hypot(*pose[:2])),
                                           math.atan2(pose[1], pose[0]), VAR_R, VAR_B))
    assert not eng.heading_known(4)
    b = wrap_angle(math.atan2(d[1], d[0]) - pose[2])
    assert eng.add_observation(Observation(4, 1, 1_000, float(np.hypot(*d)), b, VAR_R, VAR_B))
    assert eng.heading_known(4)
    est = eng.estimate(4, 1_000)
    c = np.asarray(est.cov)
    r2 = float(d @ d)
    grad = np.array([d[1], -d[0]]) / r2
    np.testing.assert_allclose(c[2, :2], c[:2, :2] @ grad, rtol=1e-6)
    assert np.linalg.eigvalsh(c)[0] > 0.0
